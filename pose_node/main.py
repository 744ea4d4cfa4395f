"""Entry point of the ``pose_node`` executable (``ros2 run rgbd_pose pose_node``).

The node itself is built by the Node issue. Until then this entry point answers
``--help`` and ``--version`` and refuses to start, saying so, rather than come up
as a node that publishes nothing.
"""

from __future__ import annotations

import sys

USAGE = """\
usage: ros2 run rgbd_pose pose_node [--help] [--version] [--ros-args ...]

rgbd_pose pose_node: 6D pose of known objects from RGB-D.

Subscribes (RealSense names by default, remap with --ros-args -r):
  rgb          sensor_msgs/Image        /camera/color/image_raw
  depth        sensor_msgs/Image        /camera/aligned_depth_to_color/image_raw
  camera_info  sensor_msgs/CameraInfo   /camera/color/camera_info
Publishes:
  ~/<object>/pose   geometry_msgs/PoseStamped   (stamp and frame of the input image)
  ~/<object>/poses  geometry_msgs/PoseArray     (all instances of one class)
  /diagnostics      diagnostic_msgs/DiagnosticArray

Parameters: --ros-args --params-file <share>/rgbd_pose/config/pose_node.yaml

status: the node is not implemented yet (see README, "Status").
"""


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    own = args[: args.index("--ros-args")] if "--ros-args" in args else args
    if "-h" in own or "--help" in own:
        print(USAGE, end="")
        return 0
    if "--version" in own:
        from rgbd_pose import __version__

        print(f"pose_node (rgbd_pose) {__version__}")
        return 0
    print(
        "pose_node: not implemented yet; this release has the message adapters, voting, the networks "
        "and their training, but no node and no trained checkpoint (see README, 'Status'). Refusing "
        "to start a node that would publish nothing.",
        file=sys.stderr,
    )
    return 1


if __name__ == "__main__":
    sys.exit(main())
