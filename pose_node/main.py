"""Entry point of the ``pose_node`` executable (``ros2 run rgbd_pose pose_node``).

Starts :class:`pose_node.node.PoseNode`. Unless the ``managed`` parameter is true
it configures and activates itself, so ``ros2 run`` just works; a failed
configure (missing checkpoint, unknown object, ...) exits with status 1 and says
why. In managed mode it waits for lifecycle transitions
(``/<node>/change_state``).
"""

from __future__ import annotations

import sys

USAGE = """\
usage: ros2 run rgbd_pose pose_node [--help] [--version] [--ros-args ...]

rgbd_pose pose_node: 6D pose of known objects from RGB-D.

Subscribes (RealSense names by default; set rgb_topic/depth_topic/camera_info_topic or remap):
{inputs}
Publishes:
  ~/<object>/pose   geometry_msgs/PoseStamped   (stamp and frame of the input image)
  ~/<object>/poses  geometry_msgs/PoseArray     (all instances of one class)
  /diagnostics      diagnostic_msgs/DiagnosticArray
  ~/markers, ~/debug_image  (publish_markers / publish_debug)
Services:
  ~/estimate        std_srvs/Trigger   answers with the next synchronised frame (trigger_mode: only those run)

Parameters: --ros-args --params-file <share>/rgbd_pose/config/pose_node.yaml, or -p name:=value
(docs/node.md, "Parameters", lists every parameter with its default and range).
"""


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    own = args[: args.index("--ros-args")] if "--ros-args" in args else args
    if "-h" in own or "--help" in own:
        from .params import INPUTS, default_topics

        topics = default_topics()
        inputs = "\n".join(
            f"  {key:<12} {kind:<24} {topics[key]}" + ("  (only with use_external_mask:=true)" if key == "mask" else "")
            for key, _, kind, _ in INPUTS
        )
        print(USAGE.format(inputs=inputs), end="")
        return 0
    if "--version" in own:
        from model._version import __version__

        print(f"pose_node (rgbd_pose) {__version__}")
        return 0

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.impl.implementation_singleton import rclpy_implementation
    from rclpy.lifecycle import TransitionCallbackReturn

    from .executor import NodeExecutor
    from .node import PoseNode

    try:
        rclpy.init(args=[sys.argv[0], *args])
    except Exception as exc:  # rcl's own parsing: a params file it cannot read, a malformed --ros-args
        print(f"pose_node: cannot start: {exc}", file=sys.stderr)
        return 1
    node = None
    try:
        try:
            node = PoseNode()
        except ValueError as exc:  # a parameter of the wrong type or out of range
            print(f"pose_node: {exc}", file=sys.stderr)
            return 1
        if not node.p("managed"):
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                print(f"pose_node: configure failed: {node.config_error}", file=sys.stderr)
                return 1
            node.trigger_activate()
        # two threads: an ~/estimate call waits in its own callback group while the node's callbacks go on;
        # rclpy's MultiThreadedExecutor without its busy loop (executor.py)
        executor = NodeExecutor(num_threads=2)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except rclpy_implementation.RCLError:
        # SIGINT / SIGTERM shut the context down while the executor was building its wait set: rcl says the
        # context is invalid where rclpy would have said ExternalShutdownException a moment later
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
