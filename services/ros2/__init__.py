"""The ROS 2 bridge, out: commands as cmd_vel, the servo error as standard messages."""
