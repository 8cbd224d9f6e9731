"""The simulator service: integrates the robot and publishes its state every tick."""
