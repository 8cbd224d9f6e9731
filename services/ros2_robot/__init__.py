"""A simulated robot that speaks only ROS 2: cmd_vel in; image_raw, camera_info, odom out."""
