"""Simulator: the robot's kinematics, ticking in lockstep or in real time.

Lockstep: publish state(k), wait for command(k), apply it for ``dt_s`` and publish state(k+1);
while waiting, re-send state(k) every ``resend_s`` so that a restarted downstream service picks
the run up again, and the robot holds still. Real time: tick at ``rate_hz`` with the latest
command, zero velocity once it is older than ``stale_command_s`` — its age counted from the
tick of the frame it was computed from, so a command delayed on the network never drives the
robot late; a command for a frame not yet rendered is refused. With ``--state-file`` the
state survives a restart of this process (written atomically every tick).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import msgpack
import numpy as np

from shared.keys import SERVICES
from shared.messages import Command, State
from shared.runtime import POLL_S, Service, service_main
from shared.sim.robot import Robot


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--state-file", default=None, help="resume from / persist the robot state in this file"
    )


def _load_state(path: Path | None) -> tuple[int, np.ndarray] | None:
    if path is None or not path.exists():
        return None
    data = msgpack.unpackb(path.read_bytes())
    return int(data["seq"]), np.array(data["pose"], dtype=np.float64)


def _save_state(path: Path | None, seq: int, pose: np.ndarray) -> None:
    if path is None:
        return
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(msgpack.packb({"seq": seq, "pose": [float(v) for v in pose]}))
    os.replace(tmp, path)


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    keys = svc.bus.keys
    state_file = Path(svc.args.state_file) if svc.args.state_file else None
    start = np.array([sc.start.x_m, sc.start.z_m, sc.start.theta_rad])
    resumed = _load_state(state_file)
    seq, pose = resumed if resumed else (0, start)
    if resumed:
        svc.log.info("resumed at tick %d from %s", seq, state_file)
    robot = Robot(sc.robot, pose)
    mode = sc.run.mode
    dt = sc.run.dt_s if mode == "lockstep" else 1.0 / sc.run.rate_hz
    state_pub = svc.bus.publisher(keys.state)
    commands = svc.bus.subscribe({keys.command: Command}, depth=16)
    svc.ready()
    # Do not tick into the void: wait (stoppably) until the services that consume the state
    # are up. A state lost while this session links up with them is re-sent (resend_s).
    consumers = [n for n in SERVICES if keys.state in keys.subscribed_by(n)]
    missing = svc.bus.wait_alive(consumers, timeout=30.0, stop=lambda: svc.stopping)
    if svc.stopping:
        return
    if missing:
        svc.log.warning("%s not up yet; publishing anyway", ", ".join(sorted(missing)))
    applied = np.zeros(3)

    def publish() -> None:
        state_pub.put(State(seq=seq, stamp=seq * dt, pose=robot.pose, twist=applied, mode=mode))
        svc.seq = seq
        svc.counters["published"] += 1

    def twist_of(cmd: Command) -> np.ndarray | None:
        try:
            return robot.twist_for(cmd.model, cmd.values)
        except ValueError as exc:
            svc.counters["refused"] += 1
            svc.log.warning("refused command %d: %s", cmd.seq, exc)
            return None

    _save_state(state_file, seq, robot.pose)
    publish()
    if mode == "lockstep":
        last_sent = time.monotonic()
        while not svc.stopping:
            cmd = commands.get(timeout=POLL_S)
            if cmd is None or cmd.seq != seq:
                if cmd is not None:
                    svc.counters["ignored_stale"] += 1
                if time.monotonic() - last_sent >= sc.run.resend_s:
                    svc.counters["resent"] += 1
                    publish()
                    last_sent = time.monotonic()
                continue
            twist = twist_of(cmd)
            if twist is None:
                continue
            applied = twist
            robot.step(applied, dt)
            seq += 1
            _save_state(state_file, seq, robot.pose)
            publish()
            last_sent = time.monotonic()
        return
    # Real time: fixed-rate ticks with the latest command, zero once it is stale. A command's
    # age counts from the tick of the frame it was computed from, not from its arrival: after
    # a network outage, commands queued on the way arrive late and must not drive the robot.
    latest: tuple[float, np.ndarray] | None = None
    next_tick = time.monotonic() + dt
    while not svc.stopping:
        cmd = commands.get(timeout=max(0.0, min(POLL_S, next_tick - time.monotonic())))
        if cmd is not None and cmd.seq > seq:
            svc.counters["refused"] += 1
            svc.log.warning("refused command %d: from a frame not rendered yet (%d)", cmd.seq, seq)
        elif cmd is not None:
            age = (seq - cmd.seq) * dt
            twist = twist_of(cmd) if age <= sc.run.stale_command_s else None
            if age > sc.run.stale_command_s:
                svc.counters["stale_commands"] += 1
            if twist is not None:
                latest = (time.monotonic() - age, twist)
        if time.monotonic() < next_tick:
            continue
        next_tick += dt
        fresh = latest is not None and time.monotonic() - latest[0] <= sc.run.stale_command_s
        applied = latest[1] if fresh and latest is not None else np.zeros(3)
        if not fresh:
            svc.counters["stale_ticks"] += 1
        robot.step(applied, dt)
        seq += 1
        _save_state(state_file, seq, robot.pose)
        publish()


if __name__ == "__main__":
    service_main("simulator", loop, _arguments)
