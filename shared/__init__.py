"""vservo's library: pure algorithms (vision, control, simulation) and the plumbing
(key expressions, messages, bus, configuration) that every service imports."""
