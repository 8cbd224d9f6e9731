"""Devices the stack reads directly: cameras that are not ROS (``video``)."""
