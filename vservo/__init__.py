"""vservo: robust image-based visual servoing.

The installed package holds the repository's three folders as its parts: ``vservo.shared`` (the
library: algorithms, messages, the bus), ``vservo.services`` (one process each, ``python -m
vservo.services.<name>``) and ``vservo.deploy`` (the supervisor, the ``vservo`` command and the
benches)."""
