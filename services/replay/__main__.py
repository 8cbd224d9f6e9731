"""Replay: feed a recorded run back through today's features and controller services, in
place of the simulator and the camera.

Serves the recorded reference image on the reference queryable, then for each recorded frame
publishes its state and camera image. Lockstep (default): the next frame goes out once the
command for this one has arrived, re-sent meanwhile (``shared.sim.ticking.Lockstep``). Real
time: frames go out at ``rate_hz`` whatever the pipeline keeps up with (latest wins).
"""

from __future__ import annotations

import argparse

import numpy as np

from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import Image
from vservo.shared.recording import RecordingError, entities, read_run
from vservo.shared.runtime import Service, service_main
from vservo.shared.sim.ticking import Lockstep, RealTime

FRAME_TIMEOUT_S = 60.0  # lockstep: give up on a frame that gets no command for this long


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", required=True, help="the recording (.rrd) to replay")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")


def loop(svc: Service) -> None:
    sc, keys, mode = svc.require_scenario(), svc.bus.keys, svc.args.mode
    try:
        run = read_run(svc.args.input)
    except RecordingError as exc:
        raise RuntimeError(str(exc)) from None
    if run.reference is None:
        raise RuntimeError(f"{svc.args.input}: the recording holds no reference image")
    lens = (run.lens or Lens.of_config(sc.camera)).fields()  # the camera that took them
    encoded = Image(seq=0, stamp=0.0, pose=np.zeros(3), pixels=run.reference, **lens).encode()
    svc.bus.queryable(keys.reference, lambda: encoded)
    state_pub, image_pub = svc.bus.publisher(keys.state), svc.bus.publisher(keys.image)
    commands = svc.inbox(depth=64)
    svc.ready()
    svc.wait_for_consumers("image", ("features",))
    svc.wait_for_consumers("matches", ("controller",))
    svc.log.info(
        "replaying %d frames (%s) from %s", len(run.replay_frames(mode)), mode, svc.args.input
    )

    def publish(frame: int) -> None:
        state = run.state(frame, mode, sc.run.dt_s)
        pixels, ms = run.images[frame], run.value(entities.timing("render"), frame)
        state_pub.put(state)
        image_pub.put(
            Image(
                seq=frame, stamp=state.stamp, pose=state.pose, pixels=pixels, render_ms=ms, **lens
            )
        )
        svc.seq = frame
        svc.counters["published"] += 1

    frames, k = run.replay_frames(mode), 0  # frames[k] is out, waiting for its command
    if frames:
        publish(frames[0])
    lockstep = Lockstep(sc.run.resend_s)
    ticker = RealTime(1.0 / sc.run.rate_hz, 0.0, np.zeros(0))  # its clock only: no commands
    timeout = lockstep.timeout if mode == "lockstep" else ticker.timeout
    for cmd in svc.each(commands, timeout) if frames else ():
        if mode == "realtime" and ticker.tick() is None:
            continue
        if mode == "lockstep" and (cmd is None or cmd.seq != frames[k]):
            if lockstep.waiting_s() > FRAME_TIMEOUT_S:
                raise RuntimeError(f"no command for frame {frames[k]} in {FRAME_TIMEOUT_S:.0f} s")
            if lockstep.resend_due():  # lost on the way, or a restarted service: send it again
                publish(frames[k])
                lockstep.sent_again()
            continue
        k += 1
        if k == len(frames):
            break
        publish(frames[k])
        lockstep.sent_new()
    if k == len(frames):
        svc.counters["done"] = 1
        svc.log.info("replay done: %d frames", len(frames))
        svc.wait_for_loop_end()  # stay up until the supervisor stops the stack


if __name__ == "__main__":
    service_main("replay", loop, _arguments)
