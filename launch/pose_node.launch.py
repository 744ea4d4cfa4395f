"""pose_node with a params file, a namespace, the camera's topics, and managed or unmanaged lifecycle.

    ros2 launch rgbd_pose pose_node.launch.py                          # RealSense names, unmanaged
    ros2 launch rgbd_pose pose_node.launch.py namespace:=left managed:=true \
        rgb_topic:=/left/color/image_raw depth_topic:=/left/aligned_depth_to_color/image_raw \
        camera_info_topic:=/left/color/camera_info params_file:=/path/to/my_params.yaml

The topic arguments set the node's ``*_topic`` parameters. They default to a RealSense driver's
names (pose_node.params.REALSENSE_TOPICS); the node's own defaults are depth_image_proc's relative
names (rgb/image_rect_color, ...), which ``ros2 run`` moves with ``__ns`` or ``-r``.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

# (name, default, description); the topics' defaults are pose_node.params.REALSENSE_TOPICS (a test keeps them equal)
ARGUMENTS = (
    ("params_file", None, "parameters file (default: the installed config/pose_node.yaml)"),
    ("namespace", "", "namespace of the node (its outputs: <namespace>/pose_node/<object>/pose)"),
    ("node_name", "pose_node", "name of the node"),
    ("managed", "false", "true: wait for lifecycle transitions; false: configure and activate at start"),
    ("checkpoint", "", "checkpoint directory; empty = the shipped checkpoints/demo"),
    ("rgb_topic", "/camera/color/image_raw", "colour image"),
    ("depth_topic", "/camera/aligned_depth_to_color/image_raw", "depth registered to the colour image"),
    ("camera_info_topic", "/camera/color/camera_info", "CameraInfo of the colour image"),
    ("use_sim_time", "false", "use /clock (bag replay)"),
)


def generate_launch_description() -> LaunchDescription:
    shipped = PathJoinSubstitution([FindPackageShare("rgbd_pose"), "config", "pose_node.yaml"])
    args = [
        DeclareLaunchArgument(name, default_value=shipped if default is None else default, description=text)
        for name, default, text in ARGUMENTS
    ]
    overrides = {
        "managed": ParameterValue(LaunchConfiguration("managed"), value_type=bool),
        "use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool),
        "checkpoint": ParameterValue(LaunchConfiguration("checkpoint"), value_type=str),
        **{
            t: ParameterValue(LaunchConfiguration(t), value_type=str)
            for t in ("rgb_topic", "depth_topic", "camera_info_topic")
        },
    }
    node = LifecycleNode(
        package="rgbd_pose",
        executable="pose_node",
        name=LaunchConfiguration("node_name"),
        namespace=LaunchConfiguration("namespace"),
        parameters=[LaunchConfiguration("params_file"), overrides],
        output="screen",
    )
    return LaunchDescription([*args, node])
