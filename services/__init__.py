"""vservo's services, one process each: ``python -m services.<name>``."""
