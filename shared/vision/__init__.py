"""Vision: feature detection and description, matching, robust homography estimation."""
