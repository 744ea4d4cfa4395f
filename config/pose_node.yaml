# Parameters of rgbd_pose's pose_node:
#   ros2 run rgbd_pose pose_node --ros-args --params-file config/pose_node.yaml
# The node that reads them is built by the Node issue; until then this file fixes
# the topic names and input conventions the rest of the package already follows.
pose_node:
  ros__parameters:
    # Inputs, RealSense naming (remap with --ros-args -r rgb:=...).
    rgb_topic: /camera/color/image_raw
    depth_topic: /camera/aligned_depth_to_color/image_raw
    camera_info_topic: /camera/color/camera_info
    # Use CameraInfo.P (image_rect) instead of K/D (image_raw).
    rectified: false
    # Sensor-data QoS (best effort, keep last 5) unless overridden.
    qos_reliability: best_effort
    qos_depth: 5
