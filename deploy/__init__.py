"""How vservo's processes are started together: the supervisor, the CLI, stack and scenario
files, Zenoh configurations.

Every vservo process runs BLAS and OpenCV on one thread (unless its environment says
otherwise; set here, before NumPy or OpenCV load): a stack's parallelism is its processes and
the stacks beside them, and the libraries' idle pool threads spin while they wait — a
campaign's services took a fifth more CPU time with them. The supervisor passes the same to
every service (``deploy.supervisor.SERVICE_ENV``)."""

import os

THREADS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENCV_FOR_THREADS_NUM": "1"}
for _name, _value in THREADS.items():
    os.environ.setdefault(_name, _value)
