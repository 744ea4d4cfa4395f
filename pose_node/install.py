"""Where the package's shipped files are: the source tree (an editable install, a checkout) or the
ROS install's ``share/rgbd_pose`` (found through the ament index). The one place that reads the
install layout; the node, the tools and the tests ask here."""

from __future__ import annotations

from pathlib import Path

PACKAGE = "rgbd_pose"
DEMO_CHECKPOINT = "demo"
_SOURCE_ROOT = Path(__file__).resolve().parents[1]  # the source tree, in an editable install


def share_dir() -> Path:
    """The folder that holds config/ and checkpoints/: the source tree's root or share/rgbd_pose."""
    if (_SOURCE_ROOT / "config").is_dir():
        return _SOURCE_ROOT
    from ament_index_python.packages import get_package_share_directory  # a ROS install only

    return Path(get_package_share_directory(PACKAGE))


def checkpoints_dir() -> Path:
    """The shipped checkpoints/ folder."""
    return share_dir() / "checkpoints"


def resolve_checkpoint(path: str | Path | None = None) -> Path:
    """A checkpoint directory: ``path``, or the shipped checkpoints/demo when empty. A relative ``path`` that is
    not there from the working directory is looked up among the shipped files too, so ``checkpoints/ycbv``
    works from anywhere.

    FileNotFoundError names the directory and what a checkpoint directory holds.
    """
    directory = Path(path) if path else checkpoints_dir() / DEMO_CHECKPOINT
    if path and not directory.is_absolute() and not directory.exists() and (share_dir() / directory).is_dir():
        directory = share_dir() / directory
    if not (directory / "pose.pt").is_file():
        hint = "" if path else " (the shipped demo checkpoint is missing: train one, docs/training.md)"
        raise FileNotFoundError(f"checkpoint directory {directory} has no pose.pt{hint}")
    return directory
