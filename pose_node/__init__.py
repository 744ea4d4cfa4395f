"""The rgbd_pose ROS 2 node: wiring of msg_adapters, model and voting_cuda."""
