"""Image-based visual servoing: interaction matrices, the control law, gains, depth."""
