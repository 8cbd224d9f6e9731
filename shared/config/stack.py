"""The stack: which services run, in which stages, and how the supervisor restarts and
watches each of them."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from vservo.shared.config.scenario import Scenario
from vservo.shared.config.toml import load_toml, require
from vservo.shared.keys import ALL_SERVICES

NO_CPU_LATENCY_REQUEST = -1  # leave the CPUs' idle states to the kernel
MAX_CPU_LATENCY_US = 2_000_000_000  # the kernel's own default: no constraint


@dataclass(frozen=True)
class ServiceConfig:
    """How the supervisor runs one service: ``restart`` policy (``on-failure`` restarts after
    a non-zero exit or a signal, ``always`` after any exit, ``never``), at most
    ``max_restarts`` times, waiting ``backoff_s`` doubled per restart up to ``backoff_max_s``;
    ``ready_timeout_s`` to show its liveliness token. ``nice``: scheduling niceness (0…19);
    services off the critical path (the recorder) run nicer so they use idle CPU only.
    ``watchdog_s``: a ready service whose loop has not come back for input for this long, or
    whose heartbeat has stopped for this long, is hung: killed and restarted like one that
    died (0: never)."""

    restart: Literal["on-failure", "always", "never"] = "on-failure"
    max_restarts: int = 5
    backoff_s: float = 0.5
    backoff_max_s: float = 5.0
    ready_timeout_s: float = 60.0
    nice: int = 0
    watchdog_s: float = 5.0

    def __post_init__(self) -> None:
        require(0 <= self.nice <= 19, "nice", "must be 0…19")
        require(0 <= self.max_restarts <= 1000, "max_restarts", "must be 0…1000")
        require(0 <= self.backoff_s <= self.backoff_max_s, "backoff_s", "must be 0…backoff_max_s")
        require(self.ready_timeout_s > 0, "ready_timeout_s", "must be > 0")
        require(
            self.watchdog_s == 0 or 2.0 <= self.watchdog_s <= 3600,
            "watchdog_s",
            "must be 0 (off) or 2…3600 s (the heartbeat comes every second)",
        )


@dataclass(frozen=True)
class StackConfig:
    """The services to start, in stages: the services of one stage start together, the next
    stage once all of them are ready (the simulator last, so no tick is lost); each service
    with its restart policy. ``cpu_latency_us``: while the stack runs an episode in one of
    ``cpu_latency_modes`` (the scenario's ``run.mode``: by default only ``realtime``, where a
    camera's idle gap is followed by a frame that must not wait), its supervisor asks the
    kernel that idle CPUs wake within this many µs (0: they poll; −1: no request;
    ``deploy.cpu_latency``). Lockstep runs (campaigns, replays, most tests) pace themselves
    and leave every core's idle states alone unless the file lists ``lockstep``."""

    stages: tuple[tuple[str, ...], ...] = (
        ("recorder", "camera", "features", "controller"),
        ("simulator",),
    )
    services: dict[str, ServiceConfig] = field(default_factory=dict)
    cpu_latency_us: int = 0
    cpu_latency_modes: tuple[Literal["lockstep", "realtime"], ...] = ("realtime",)
    path: str = ""

    def __post_init__(self) -> None:
        require(
            self.cpu_latency_us == NO_CPU_LATENCY_REQUEST
            or 0 <= self.cpu_latency_us <= MAX_CPU_LATENCY_US,
            "cpu_latency_us",
            f"must be 0…{MAX_CPU_LATENCY_US} µs, or {NO_CPU_LATENCY_REQUEST} for no request",
        )
        names = self.order
        for name in names:
            require(name in ALL_SERVICES, "stages", f"unknown service {name!r}")
        require(len(set(names)) == len(names), "stages", "lists a service twice")
        for name in self.services:
            require(name in names, f"vservo.services.{name}", "is not in any stage")

    @property
    def order(self) -> tuple[str, ...]:
        return tuple(name for stage in self.stages for name in stage)

    def for_scenario(self, scenario: Scenario) -> StackConfig:
        """The stack as ``scenario`` runs it. With a real camera there is no simulator and no
        camera of ours: ``ros2_camera`` brings a ROS 2 camera's images (``camera.source =
        "ros2"``), ``opencv_camera`` any other camera's (``"opencv"``).
        With ``[ros2] enabled`` the bridge (``ros2``) starts beside the controller, whose
        commands it sends; the simulated ROS 2 robot (``ros2_robot``) starts last, as the
        simulator does, once everything that hears it is up. A stack without the controller
        gets none of them."""
        if "controller" not in self.order:
            return self
        source = scenario.camera.source
        drop = {"simulator", "camera"} if source != "sim" else set()
        stages = [[n for n in stage if n not in drop] for stage in self.stages]
        bridge = {"ros2": "ros2_camera", "opencv": "opencv_camera"}.get(source)
        if bridge and bridge not in self.order:
            stages[0].append(bridge)
        if scenario.ros2.enabled and "ros2" not in self.order:
            next(stage for stage in stages if "controller" in stage).append("ros2")
        if scenario.ros2.simulate_robot and "ros2_robot" not in self.order:
            stages.append(["ros2_robot"])
        kept = tuple(tuple(stage) for stage in stages if stage)
        services = {n: c for n, c in self.services.items() if n not in drop}
        return dataclasses.replace(self, stages=kept, services=services)

    def wants_cpu_latency(self, mode: str) -> bool:
        """Whether an episode in run ``mode`` asks for the CPU wake-up latency request."""
        return self.cpu_latency_us != NO_CPU_LATENCY_REQUEST and mode in self.cpu_latency_modes

    def policy(self, name: str) -> ServiceConfig:
        return self.services.get(name, ServiceConfig())


def load_stack(path: str | Path) -> StackConfig:
    """Load and validate a stack file; raise ``ConfigError``. (The packaged one:
    ``deploy.catalogue``.)"""
    return load_toml(StackConfig, Path(path))
