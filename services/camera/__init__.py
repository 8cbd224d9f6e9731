"""The camera service: renders the robot camera's view of each state."""
