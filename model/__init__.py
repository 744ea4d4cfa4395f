"""Networks, rotation anchors, losses, data, training and metrics.

Never imports rclpy: everything here runs without ROS. Empty until the
Geometry and Networks issues land (see README, "Status").
"""
