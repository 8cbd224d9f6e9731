"""Controller: each frame's matches through the servo session (``shared.control.session``):
V = −λ·L̂⁺·e within the robot's bounds, or held still while paused or stopped, or the
pre-flight probes; publishes the command (when there is one), then the servo error. Requests
(pause, resume, check) come from ``vservo servo`` and the ROS 2 bridge."""

from __future__ import annotations

from vservo.shared.control.servo import Frame
from vservo.shared.control.session import ServoSession
from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import Command, Matches, PreflightReport, ServoError, ServoRequest
from vservo.shared.runtime import Service, service_main


def _note(state: str, reason: str) -> str:
    """The status note ``servo``: the servo state, and why (``vservo servo`` reads the state
    before the colon)."""
    return f"{state}: {reason}" if reason else state


def loop(svc: Service) -> None:
    sc, keys = svc.require_scenario(), svc.bus.keys
    session, model = ServoSession(sc), sc.robot.command_model
    inbox = svc.inbox(depth=8)
    error_pub, command_pub = svc.bus.publisher(keys.servo_error), svc.bus.publisher(keys.command)
    report_pub, reported = svc.bus.publisher(keys.preflight), None
    last: Matches | None = None
    svc.ready()
    for m in svc.each(inbox):
        if isinstance(m, ServoRequest):
            zero = session.request(m.action, m.by)
            if zero is not None and last is not None:  # a pause holds the robot at once
                command_pub.put(Command(seq=last.seq, stamp=last.stamp, model=model, values=zero))
            svc.notes["servo"] = _note(session.state, session.reason)
            svc.report()  # `vservo servo` waits for the controller to say so
            continue
        last, lens = m, Lens(m.camera_matrix, m.width, m.height)
        d = session.step(
            Frame(m.seq, m.stamp, m.desired_xy, m.current_xy, m.inlier, m.homography, lens)
        )
        out = d.output
        svc.counters["lost"] += out.status == "lost"
        if d.command is not None:  # the command first: the robot waits for it
            command_pub.put(Command(seq=m.seq, stamp=m.stamp, model=model, values=d.command))
        if (result := session.checked) is not None and result is not reported:
            reported = result
            report_pub.put(
                PreflightReport(
                    seq=m.seq,
                    stamp=m.stamp,
                    passed=result.passed,
                    failure=result.failure,
                    verdicts={a: r.verdict for a, r in result.axes.items()},
                    details={a: r.text() for a, r in result.axes.items()},
                )
            )
        norm = float((out.error**2).sum() ** 0.5)
        error_pub.put(
            ServoError(
                seq=m.seq,
                stamp=m.stamp,
                error=out.error,
                error_norm=norm,
                mean_px=out.mean_px or 0.0,
                n_features=out.n_features,
                converged=out.converged,
                status=out.status,
                servo=d.servo,
                reason=d.reason,
                gain=out.gain,
                control_ms=out.control_ms,
            )
        )
        svc.notes["servo"] = _note(d.servo, d.reason)
        svc.seq = m.seq
        svc.counters["published"] += 1


if __name__ == "__main__":
    service_main("controller", loop)
