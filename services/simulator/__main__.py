"""Simulator: the robot's kinematics, ticking in lockstep or in real time by the rules of
``shared.sim.ticking``; in lockstep it holds at the run's last frame (``run.max_iterations``),
so that the recording ends where the run does. ``--state-file``: survive a restart."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vservo.shared.keys import SERVICES
from vservo.shared.messages import Command, State
from vservo.shared.runtime import Service, service_main
from vservo.shared.sim.persist import Ticks
from vservo.shared.sim.robot import make_robot
from vservo.shared.sim.ticking import Lockstep, RealTime


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--state-file", default=None, help="resume from / persist the state")


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    ticks = Ticks(Path(svc.args.state_file) if svc.args.state_file else None)
    if ticks.resumed:
        svc.log.info("resumed at tick %d from %s", ticks.seq, ticks.path)
    robot, mode = make_robot(sc, ticks.resumed_state), sc.run.mode
    ticks.start(robot.state, len(robot.limits))
    dt = sc.run.period_s
    pub, commands = svc.bus.publisher(svc.bus.keys.state), svc.inbox(depth=16)
    svc.ready()
    svc.wait_for_consumers("state", SERVICES)

    def publish() -> None:
        seq = svc.seq = ticks.seq
        pub.put(State(seq=seq, stamp=seq * dt, mode=mode, twist=ticks.applied, **robot.reading()))
        svc.counters["published"] += 1

    def step(twist: np.ndarray) -> None:
        robot.step(twist, dt)
        ticks.advance(twist, robot.state)
        publish()

    def refuse(cmd: Command, why: object) -> None:
        svc.counters["refused"] += 1
        svc.log.warning("refused command %d: %s", cmd.seq, why)

    def twist_of(cmd: Command) -> np.ndarray | None:
        try:
            return robot.twist_for(cmd.model, cmd.values)
        except ValueError as exc:
            refuse(cmd, exc)
        return None

    publish()
    if mode == "lockstep":
        lockstep = Lockstep(sc.run.resend_s)
        last = sc.run.max_iterations - 1  # a run of N iterations is frames 0…N − 1
        for cmd in svc.each(commands, lockstep.timeout):
            if cmd is not None and cmd.seq == ticks.seq:
                if ticks.seq < last and (twist := twist_of(cmd)) is not None:
                    step(twist)
                    lockstep.sent_new()
                continue
            if cmd is not None:
                svc.counters["ignored_stale"] += 1
            if lockstep.resend_due():
                svc.counters["resent"] += 1
                publish()
                lockstep.sent_again()
        return
    ticker = RealTime(dt, sc.run.stale_command_s, np.zeros(len(robot.limits)))
    for cmd in svc.each(commands, ticker.timeout):
        if cmd is not None:
            if (age := ticker.age_s(cmd.seq, ticks.seq)) is None:
                refuse(cmd, f"from a frame not rendered yet ({ticks.seq})")
            elif ticker.is_stale(age):
                svc.counters["stale_commands"] += 1
            elif (twist := twist_of(cmd)) is not None:
                ticker.hold(twist, age)
        if (tick := ticker.tick()) is not None:
            if not tick[1]:
                svc.counters["stale_ticks"] += 1
            step(tick[0])


if __name__ == "__main__":
    service_main("simulator", loop, _arguments)
