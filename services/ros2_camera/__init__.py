"""The ROS 2 bridge, in: a ROS 2 camera's images in place of the simulated camera."""
