"""The controller service: turns inlier matches into velocity commands."""
