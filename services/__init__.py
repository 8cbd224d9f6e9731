"""vservo's services, one process each: ``python -m vservo.services.<name>``."""
