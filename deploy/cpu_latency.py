"""How quickly an idle CPU must wake: a Linux PM QoS request held while a stack runs.

A CPU with nothing to run enters an idle state, and the deeper the state the longer it takes
to leave. In a virtual machine an idle vCPU halts and the host deschedules it. A camera at
10 Hz leaves the pipeline idle for most of every period, so each frame wakes the CPUs it
needs: the frame waits for them to wake, and then runs on caches that other work filled
meanwhile (docs/operations.md has the figures).

The kernel's CPU latency QoS (its documentation: "PM Quality Of Service Interface") takes
requests from user space: while a process keeps ``/dev/cpu_dma_latency`` open with a 32-bit
latency in microseconds written to it, the idle governor avoids every state whose exit
latency is longer; with 0, idle CPUs poll. The effective value is the smallest request held
(reading the file returns it). The kernel drops a request when its file is closed, also
when the process holding it dies, so a killed supervisor cannot leave the CPUs awake.
Real-time Linux tools hold the same request (cyclictest; tuned's latency-performance
profile).

It costs power: idle CPUs stay busy polling. Writing the file needs root, or a udev rule
that gives a group write access; without it the stack runs as before and says why.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

from vservo.shared.config.stack import NO_CPU_LATENCY_REQUEST

PM_QOS_FILE = Path("/dev/cpu_dma_latency")
_VALUE = struct.Struct("=i")  # the kernel reads and returns a native s32


class CpuLatencyRequest:
    """A request that idle CPUs wake within ``latency_us`` µs (0: they poll), held from
    ``hold`` until ``release`` or the end of the process; ``NO_CPU_LATENCY_REQUEST`` holds
    nothing (the value comes from a validated stack file, ``StackConfig.cpu_latency_us``).
    ``status`` says what is in effect, for logs and benchmark results."""

    def __init__(self, latency_us: int, path: Path = PM_QOS_FILE) -> None:
        self.latency_us = latency_us
        self.path = path
        self._fd: int | None = None
        self.status = "not requested" if latency_us == NO_CPU_LATENCY_REQUEST else "not held"

    @property
    def held(self) -> bool:
        return self._fd is not None

    def hold(self) -> bool:
        """Open the QoS file and write the request; False (and ``status`` says why) when
        this machine or this user cannot. Holding twice keeps the first request."""
        if self.latency_us == NO_CPU_LATENCY_REQUEST or self._fd is not None:
            return self._fd is not None
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            self.status = f"not held ({self.path}: {exc.strerror or exc})"
            return False
        try:
            os.write(fd, _VALUE.pack(self.latency_us))
        except OSError as exc:
            os.close(fd)
            self.status = f"not held (writing {self.path}: {exc.strerror or exc})"
            return False
        self._fd = fd
        self.status = f"held at {self.latency_us} µs"
        return True

    def release(self, why: str = "") -> None:
        """Close the file, which ends the request; ``why`` (if given) becomes the status,
        also when nothing was held. Safe to call twice."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
            self.status = f"released (was {self.latency_us} µs)"
        if why:
            self.status = why


def effective_latency_us(path: Path = PM_QOS_FILE) -> int | None:
    """The smallest request any process holds (the kernel's default when none), or None
    when the file cannot be read (not Linux, or not permitted)."""
    try:
        with open(path, "rb", buffering=0) as f:
            data = f.read(_VALUE.size)
    except OSError:
        return None
    return _VALUE.unpack(data)[0] if len(data) == _VALUE.size else None
