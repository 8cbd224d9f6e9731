"""Controller: V = −λ·L̂⁺·e from each frame's inlier matches (``shared.control.servo``);
publishes the command, then the servo error. Too few inliers: zero velocity and ``lost``."""

from __future__ import annotations

from shared.control.servo import ServoController
from shared.messages import Command, ServoError
from shared.runtime import Service, service_main


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    keys = svc.bus.keys
    servo = ServoController(sc)
    frames = svc.inbox(depth=8)
    error_pub = svc.bus.publisher(keys.servo_error)
    command_pub = svc.bus.publisher(keys.command)
    svc.ready()
    for m in svc.each(frames):
        out = servo.step(m.desired_xy, m.current_xy, m.inlier, m.homography)
        if out.status == "lost":
            svc.counters["lost"] += 1
        model = servo.settings.model  # the command first: the robot waits for it
        command_pub.put(Command(seq=m.seq, stamp=m.stamp, model=model, values=out.values))
        error_pub.put(
            ServoError(
                seq=m.seq,
                stamp=m.stamp,
                error=out.error,
                error_norm=float((out.error**2).sum() ** 0.5),
                mean_px=out.mean_px if out.mean_px is not None else 0.0,
                n_features=out.n_features,
                converged=out.converged,
                status=out.status,
                gain=out.gain,
                control_ms=out.control_ms,
            )
        )
        svc.seq = m.seq
        svc.counters["published"] += 1


if __name__ == "__main__":
    service_main("controller", loop)
