"""The package version, read from the installed metadata (source: package.xml).

It lives at the bottom of the stack, beside the code that stamps it into checkpoints.
"""

import re
from importlib import metadata
from pathlib import Path


def _version() -> str:
    try:
        return metadata.version("rgbd_pose")
    except metadata.PackageNotFoundError:  # running from a bare source tree
        xml = Path(__file__).resolve().parents[1] / "package.xml"
        found = re.search(r"<version>([^<]+)</version>", xml.read_text()) if xml.exists() else None
        return found.group(1) if found else "0+unknown"


__version__ = _version()
