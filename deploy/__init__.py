"""How vservo's processes are started together: the supervisor, the CLI, stack and scenario
files, Zenoh configurations."""
