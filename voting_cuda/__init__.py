"""3D RANSAC translation voting: a CUDA kernel and a torch fallback.

Never imports rclpy. Empty until the Geometry issue lands (see README, "Status").
"""
