"""Simulation: robot kinematics, the camera model and the pybullet scene."""
