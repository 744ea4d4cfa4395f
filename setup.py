"""ament_python build of rgbd_pose; also what `pip install -e .` uses."""

import re
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "rgbd_pose"
HERE = Path(__file__).resolve().parent
# package.xml is the single source of the version: ROS tooling reads it there.
VERSION = re.search(r"<version>([^<]+)</version>", (HERE / "package.xml").read_text()).group(1)

setup(
    name=PACKAGE,
    version=VERSION,
    packages=find_packages(include=["rgbd_pose*", "pose_node*", "msg_adapters*", "model*", "voting_cuda*"]),
    package_data={"voting_cuda": ["*.cu"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),
        (f"share/{PACKAGE}/config/objects", sorted(glob("config/objects/*.yaml"))),
        (f"share/{PACKAGE}/config/objects/meshes", sorted(glob("config/objects/meshes/*"))),
        # the default checkpoint of pose_node, evaluate and the demo (pose_node.install.resolve_checkpoint), and
        # the YCB-Video objects' (checkpoint:=checkpoints/ycbv)
        *[(f"share/{PACKAGE}/{d}", sorted(glob(f"{d}/*"))) for d in sorted(glob("checkpoints/*")) if glob(f"{d}/*")],
    ],
    install_requires=["setuptools"],
    extras_require={"test": ["pytest", "hypothesis"]},
    zip_safe=True,
    maintainer="rgbd_pose maintainers",
    maintainer_email="maintainers@rgbd-pose.invalid",
    description="Robust 6D object pose estimation from RGB-D for ROS 2 Jazzy",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "pose_node = pose_node.main:main",
            "rgbd-pose = rgbd_pose.cli:main",
        ],
    },
)
