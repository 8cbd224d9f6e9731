"""Geometry every other part shares: the pinhole camera, homographies applied to points, and
the planar robot's kinematics. Pure functions of arrays; nothing here knows a message, a
service or a renderer."""
