"""Replay: feed a recorded run back through today's features and controller services, in
place of the simulator and the camera.

Serves the recorded reference image on the reference queryable, then for each recorded frame
publishes its state and camera image. Lockstep (default): the next frame goes out once the
command for this one has arrived; meanwhile the frame is re-sent every ``resend_s``. Real
time: frames go out at ``rate_hz`` whatever the pipeline keeps up with (latest wins).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from shared.messages import Command, Image, State
from shared.recording import POSE_NAMES, TWIST_NAMES, RecordingError, read_run
from shared.runtime import POLL_S, Service, service_main

FRAME_TIMEOUT_S = 60.0  # lockstep: give up on a frame that gets no command for this long


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", required=True, help="the recording (.rrd) to replay")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")


def _value(series: dict[str, dict[int, float]], name: str, frame: int) -> float:
    return series.get(name, {}).get(frame, 0.0)


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    keys = svc.bus.keys
    try:
        run = read_run(svc.args.input)
    except RecordingError as exc:
        raise RuntimeError(str(exc)) from None
    if run.reference is None:
        raise RuntimeError(f"{svc.args.input}: the recording holds no reference image")
    reference = Image(
        seq=0, stamp=0.0, pose=np.zeros(3), pixels=run.reference, render_ms=0.0
    ).encode()
    svc.bus.queryable(keys.reference, lambda: reference)
    state_pub = svc.bus.publisher(keys.state)
    image_pub = svc.bus.publisher(keys.image)
    commands = svc.bus.subscribe({keys.command: Command}, depth=64)
    svc.ready()
    missing = svc.bus.wait_alive(
        ["features", "controller"], timeout=30.0, stop=lambda: svc.stopping
    )
    if missing and not svc.stopping:
        svc.log.warning("%s not up yet; replaying anyway", ", ".join(sorted(missing)))
    mode = svc.args.mode
    period = 1.0 / sc.run.rate_hz
    svc.log.info("replaying %d frames (%s) from %s", len(run.frames), mode, svc.args.input)

    def publish(frame: int) -> None:
        stamp = run.stamps.get(frame, frame * sc.run.dt_s)
        pose = np.array([_value(run.series, f"pose/{n}", frame) for n in POSE_NAMES])
        twist = np.array([_value(run.series, f"twist/{n}", frame) for n in TWIST_NAMES])
        state_pub.put(State(seq=frame, stamp=stamp, pose=pose, twist=twist, mode=mode))
        image_pub.put(
            Image(
                seq=frame,
                stamp=stamp,
                pose=pose,
                pixels=run.images[frame],
                render_ms=_value(run.series, "timing/render_ms", frame),
            )
        )
        svc.seq = frame
        svc.counters["published"] += 1

    for frame in run.frames:
        if svc.stopping:
            return
        publish(frame)
        if mode == "realtime":
            deadline = time.monotonic() + period
            while not svc.stopping and time.monotonic() < deadline:
                commands.get(timeout=max(0.0, min(POLL_S, deadline - time.monotonic())))
            continue
        sent = started = time.monotonic()
        while not svc.stopping:
            cmd = commands.get(timeout=POLL_S)
            if cmd is not None and cmd.seq == frame:
                break
            now = time.monotonic()
            if now - started > FRAME_TIMEOUT_S:
                raise RuntimeError(f"no command for frame {frame} within {FRAME_TIMEOUT_S:.0f} s")
            if now - sent >= sc.run.resend_s:
                publish(frame)  # lost on the way, or a restarted service: send it again
                sent = now
    svc.counters["done"] = 1
    svc.log.info("replay done: %d frames", len(run.frames))
    while not svc.stopping:  # stay up until the supervisor stops the stack
        time.sleep(POLL_S)


if __name__ == "__main__":
    service_main("replay", loop, _arguments)
