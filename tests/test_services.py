"""Each service as a real process, driven over a loopback Zenoh session by the test."""

from __future__ import annotations

import os
import shlex
import signal
import time
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest

from tests.conftest import PINHOLE, resend_until_answered, wait_for
from vservo.deploy.catalogue import load_scenario, scenario_file
from vservo.shared.bus import Bus
from vservo.shared.geometry.camera import intrinsic_matrix, project
from vservo.shared.geometry.kinematics import ground_to_camera, integrate_planar
from vservo.shared.messages import Command, Image, Matches, ServoError, State, Status
from vservo.shared.sim.camera import perturb, sensor_noise
from vservo.shared.sim.scene import Scene

GRID = np.array([[x, y, 1.0] for x in np.linspace(-0.3, 0.3, 5) for y in np.linspace(-0.2, 0.2, 4)])


def _get(inbox, timeout: float = 20.0):
    msg = inbox.get(timeout=timeout)
    assert msg is not None, "nothing arrived in time"
    return msg


def _status_of(hub: Bus, name: str, predicate, timeout: float = 10.0) -> Status:
    inbox = hub.subscribe({hub.keys.status(name): Status}, depth=64)
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        st = inbox.get(timeout=0.5)
        if st is not None:
            last = st
            if predicate(st):
                return st
    raise AssertionError(f"no matching status from {name}; last: {last}")


@pytest.mark.slow
def test_camera_renders_each_state_and_serves_the_reference(hub: Bus, start_service) -> None:
    images = hub.subscribe({hub.keys.image: Image}, depth=8)
    cam = start_service("camera")
    pub = hub.publisher(hub.keys.state)
    assert pub.wait_for_subscribers(10.0)
    pose = np.array([0.05, 0.02, -0.03])
    state = State(seq=5, stamp=0.5, pose=pose, twist=np.zeros(3), mode="lockstep")
    got = resend_until_answered(lambda: pub.put(state), images, 30.0)
    assert got, "no image came"
    img = got[0]
    assert img.seq == 5 and img.stamp == 0.5 and img.pixels.shape == (480, 640, 3)
    np.testing.assert_array_equal(img.pose, pose)
    sc = load_scenario("paper-exp1")
    with Scene(sc) as scene:
        rendered, _ = scene.render(pose)
    pert = sc.perturbations
    expected = perturb(
        rendered, pert, sensor_noise(pert, rendered.shape, np.random.default_rng([sc.seed, 5]))
    )
    np.testing.assert_array_equal(img.pixels, expected)
    answer = hub.query(hub.keys.reference, timeout=10.0)
    assert answer is not None, "the camera did not answer for the reference"
    ref = Image.decode(answer)
    assert ref.seq == 0 and ref.pixels.mean() > img.pixels.mean()  # not darkened
    pub.put_bytes(b"\x93garbage")
    st = _status_of(hub, "camera", lambda s: sum(s.rejected.values()) >= 1)
    assert st.rejected == {hub.keys.state: 1}
    assert cam.stop() == 0
    assert "dropped malformed message on" in cam.output()


@pytest.mark.slow
def test_features_matches_a_rendered_view(hub: Bus, start_service, tmp_path: Path) -> None:
    sc = load_scenario("paper-exp1")
    with Scene(sc) as scene:
        ref, _ = scene.render(np.zeros(3))
        cur, _ = scene.render(np.array([0.05, 0.05, 0.05]))
    cur = perturb(
        cur, sc.perturbations, sensor_noise(sc.perturbations, cur.shape, np.random.default_rng(0))
    )
    ref_file = tmp_path / "ref.png"
    cv2.imwrite(str(ref_file), cv2.cvtColor(ref, cv2.COLOR_RGB2BGR))
    out = hub.subscribe({hub.keys.matches: Matches}, depth=8)
    start_service("features", "--set", f'features.reference_image="{ref_file}"')
    pub = hub.publisher(hub.keys.image, latest=True)
    assert pub.wait_for_subscribers(10.0)
    image = Image(seq=3, stamp=0.3, pose=np.zeros(3), pixels=cur, render_ms=1.0, **PINHOLE)
    got = resend_until_answered(lambda: pub.put(image), out, 30.0)
    assert got, "no matches came"
    m = got[0]
    assert m.seq == 3 and m.detector == "surf" and m.estimator == "prosac"
    assert m.stop_reason == "maximality" and m.estimator_stats["inliers"] == int(m.inlier.sum())
    assert m.estimator_stats["hypotheses"] >= 1
    assert m.homography is not None and int(m.inlier.sum()) > 100
    assert np.all(np.diff(m.score) >= 0)
    assert {"render", "detect", "match", "estimate"} <= set(m.timings_ms)
    # The homography maps the desired inliers onto the current ones.
    d = m.desired_xy[m.inlier].astype(np.float64)
    c = m.current_xy[m.inlier].astype(np.float64)
    err = np.linalg.norm(cv2.perspectiveTransform(d[None], m.homography)[0] - c, axis=1)
    assert np.median(err) < 1.0
    # The file is the reference: the service serves it (the recorder asks for it).
    served = hub.query(hub.keys.reference, timeout=5.0)
    assert served is not None
    np.testing.assert_array_equal(Image.decode(served).pixels, ref)


def _geometric_matches(seq: int, pose: np.ndarray, n_inliers: int | None = None) -> Matches:
    K = intrinsic_matrix(load_scenario("paper-exp1").camera)
    des = project(ground_to_camera(GRID, np.zeros(3)), K).astype(np.float32)
    cur = project(ground_to_camera(GRID, pose), K).astype(np.float32)
    inl = np.ones(len(GRID), bool)
    if n_inliers is not None:
        inl[n_inliers:] = False
    H, _ = cv2.findHomography(des, cur)
    return Matches(
        seq=seq,
        stamp=seq * 0.1,
        desired_xy=des,
        current_xy=cur,
        score=np.linspace(0.1, 0.5, len(GRID), dtype=np.float32),
        inlier=inl,
        homography=H,
        keypoints_xy=cur,
        camera_matrix=K,
        width=640,
        height=480,
        n_reference=len(GRID),
    )


@pytest.mark.slow
def test_controller_commands_toward_the_goal(hub: Bus, start_service) -> None:
    commands = hub.subscribe({hub.keys.command: Command}, depth=8)
    errors = hub.subscribe({hub.keys.servo_error: ServoError}, depth=8)
    ctl = start_service("controller", "--set", 'control.features="inliers"')  # these matches
    pub = hub.publisher(hub.keys.matches)
    assert pub.wait_for_subscribers(10.0)
    pub.put(_geometric_matches(1, np.array([0.05, 0.0, 0.0])))  # 5 cm right of the goal
    cmd, err = _get(commands), _get(errors)
    assert cmd.seq == 1 and err.seq == 1 and err.status == "ok" and cmd.model == "planar3"
    assert cmd.values[0] < 0, "must move left"
    assert err.n_features == len(GRID) and err.mean_px > 10
    pub.put(_geometric_matches(2, np.array([0.0, -0.1, 0.0])))  # 10 cm too far back
    cmd, err = _get(commands), _get(errors)
    assert cmd.values[1] > 0 and err.seq == 2, "must move forward"
    pub.put(_geometric_matches(3, np.array([0.05, 0.0, 0.0]), n_inliers=3))
    cmd, err = _get(commands), _get(errors)
    assert err.status == "lost" and not cmd.values.any()
    # A NaN payload never reaches the law.
    bad = msgpack.unpackb(_geometric_matches(4, np.zeros(3)).encode())
    bad["current_xy"]["data"] = np.full((len(GRID), 2), np.nan, np.float32).tobytes()
    pub.put_bytes(msgpack.packb(bad))
    st = _status_of(hub, "controller", lambda s: s.rejected.get(hub.keys.matches, 0) >= 1)
    assert st.counters["published"] == 3
    assert commands.get(timeout=0.5) is None
    assert ctl.stop() == 0


def _stand_in_for_consumers(hub: Bus) -> None:
    """The simulator waits for the services that consume its state: the test is them."""
    for name in ("camera", "recorder"):
        hub.declare_alive(name)


def test_simulator_lockstep(hub: Bus, start_service) -> None:
    sc = load_scenario("paper-exp1")
    states = hub.subscribe({hub.keys.state: State}, depth=32)
    _stand_in_for_consumers(hub)
    sim = start_service("simulator", "--set", "run.resend_s=0.3")
    s0 = _get(states)
    start = np.array([sc.start.x_m, sc.start.z_m, sc.start.theta_rad])
    assert s0.seq == 0 and s0.mode == "lockstep"
    np.testing.assert_array_equal(s0.pose, start)
    pub = hub.publisher(hub.keys.command)
    assert pub.wait_for_subscribers(10.0)
    pub.put(Command(seq=7, stamp=0.0, model="planar3", values=np.array([0.1, 0.0, 0.0])))
    again = _get(states)  # a command for another tick is ignored; the state is re-sent
    assert again.seq == 0
    np.testing.assert_array_equal(again.pose, start)
    # Too fast: saturated to the limits with its direction kept.
    pub.put(Command(seq=0, stamp=0.0, model="planar3", values=np.array([1.0, 0.0, 0.6])))
    s1 = wait_for(lambda: next((s for s in states.drain() if s.seq == 1), None), 10.0)
    assert s1 is not None
    expected_twist = np.array([0.25, 0.0, 0.15])
    np.testing.assert_allclose(s1.twist, expected_twist)
    np.testing.assert_allclose(s1.pose, integrate_planar(start, expected_twist, sc.run.dt_s))
    # A command for another robot model is refused; NaN never decodes.
    pub.put(Command(seq=1, stamp=0.1, model="unicycle", values=np.array([0.1, 0.0])))
    bad = msgpack.unpackb(Command(seq=1, stamp=0.1, model="planar3", values=np.zeros(3)).encode())
    bad["values"]["data"] = np.array([np.nan, 0, 0]).tobytes()
    pub.put_bytes(msgpack.packb(bad))
    st = _status_of(
        hub,
        "simulator",
        lambda s: s.counters.get("refused", 0) >= 1 and s.rejected.get(hub.keys.command, 0) >= 1,
    )
    assert st.seq == 1, "the robot must not have moved on"
    sim.proc.send_signal(signal.SIGINT)
    assert sim.wait(timeout=10) == 0


@pytest.mark.slow
def test_simulator_realtime_holds_still_without_commands(hub: Bus, start_service) -> None:
    states = hub.subscribe({hub.keys.state: State}, depth=64)
    _stand_in_for_consumers(hub)
    start_service("simulator", "--set", 'run.mode="realtime"', "--set", "run.rate_hz=50.0")
    first = _get(states)
    # 60 ticks: a command 50 ticks old then still has a valid (non-negative) frame number.
    seen = wait_for(lambda: [s for s in states.drain() if s.seq >= first.seq + 60], 10.0)
    assert seen and all(s.mode == "realtime" for s in seen)
    np.testing.assert_array_equal(seen[-1].pose, first.pose)
    pub = hub.publisher(hub.keys.command)
    assert pub.wait_for_subscribers(10.0)
    # A command computed from a frame 1 s back (50 ticks) is stale on arrival: refused.
    now = max(s.seq for s in seen + states.drain())
    pub.put(Command(seq=now - 50, stamp=0.0, model="planar3", values=np.array([0.0, 0.1, 0.0])))
    # The simulator has judged it (counted it stale), and ten ticks later nothing moved.
    judged = _status_of(hub, "simulator", lambda s: s.counters.get("stale_commands", 0) >= 1)
    assert not judged.rejected, "the command was refused as malformed, not judged stale"
    after = wait_for(lambda: [s for s in states.drain() if s.seq >= judged.seq + 10], 10.0)
    assert after, "the simulator stopped ticking"
    assert not [s for s in after if s.twist.any()], "a stale command was applied"
    now = wait_for(lambda: states.drain() or None, 5.0)[-1].seq  # the newest tick
    pub.put(Command(seq=now, stamp=0.0, model="planar3", values=np.array([0.0, 0.1, 0.0])))
    moved = wait_for(lambda: [s for s in states.drain() if s.twist[1] > 0], 5.0)
    assert moved, "a fresh command is applied"
    # …and once it is older than stale_command_s (0.5 s, 25 ticks) the robot stops, by itself.
    last_moving = moved[-1].seq
    rest = wait_for(lambda: [s for s in states.drain() if not s.twist.any()], 10.0)
    assert rest and rest[0].seq > last_moving, "the robot never stopped"
    assert not [s for s in states.drain() if s.twist.any()], "it moved again with no command"


@pytest.mark.slow
def test_recorder_writes_a_readable_recording(hub: Bus, start_service, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    out = tmp_path / "run.rrd"
    rec = start_service("recorder", "--output", str(out))
    pubs = {
        k: hub.publisher(getattr(hub.keys, k)) for k in ("state", "image", "servo_error", "command")
    }
    for p in pubs.values():
        assert p.wait_for_subscribers(10.0)
    rng = np.random.default_rng(0)
    for k in range(5):
        pubs["state"].put(
            State(
                seq=k,
                stamp=k * 0.1,
                pose=np.array([0.1 / (k + 1), 0, 0]),
                twist=np.zeros(3),
                mode="lockstep",
            )
        )
        pubs["image"].put(
            Image(
                seq=k,
                stamp=k * 0.1,
                pose=np.zeros(3),
                pixels=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                **PINHOLE,
            )
        )
        pubs["servo_error"].put(
            ServoError(
                seq=k, stamp=k * 0.1, error=np.ones(4), error_norm=2.0, mean_px=1.0, n_features=2
            )
        )
        pubs["command"].put(
            Command(seq=k, stamp=k * 0.1, model="planar3", values=np.array([0.1, 0.0, 0.0]))
        )
    _status_of(hub, "recorder", lambda s: s.counters.get("recorded", 0) >= 20)
    assert rec.stop() == 0
    chunks = RrdReader(out).stream().to_chunks()
    rows: dict[str, int] = {}
    for c in chunks:
        rows[str(c.entity_path)] = rows.get(str(c.entity_path), 0) + c.num_rows
    for entity in ("/camera/image", "/servo/error_norm", "/command/vx_mps", "/pose/x_m"):
        assert rows.get(entity) == 5, (entity, rows)


def test_a_bad_scenario_fails_fast_with_the_field(tmp_path: Path) -> None:
    import subprocess
    import sys

    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[control]\ngain = 0.0\n')
    proc = subprocess.run(
        [sys.executable, "-m", "services.controller", "--scenario", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert f"{bad}: control.gain: must be in (0, 20]" in proc.stderr


@pytest.mark.parametrize(
    ("name", "ready"),
    [("simulator", True), ("camera", True), ("features", False), ("controller", True)],
    ids=[
        "simulator-waiting-for-subscribers",
        "camera",
        "features-waiting-for-reference",
        "controller",
    ],
)
def test_every_service_stops_on_sigterm(hub: Bus, start_service, name: str, ready: bool) -> None:
    svc = start_service(name, wait_ready=ready)
    if not ready:
        assert wait_for(lambda: any("waiting for the reference" in x for x in svc.lines), 30.0)
    assert svc.stop(timeout=10.0) == 0  # raises if it has not stopped within 10 s
    assert "stopped" in svc.output()


@pytest.mark.parametrize("name", ["controller", "camera"])
def test_a_burst_of_signals_still_stops_a_service_cleanly(
    hub: Bus, start_service, name: str
) -> None:
    """Signals arriving inside the handling of an earlier one (the supervisor's SIGTERM, the
    parent-death SIGTERM, a Ctrl-C) once deadlocked a service on a lock taken in the
    handler; the handler now takes none."""
    svc = start_service(name)
    end = time.monotonic() + 1.0
    k = 0
    while time.monotonic() < end and svc.proc.poll() is None:
        k += 1
        try:
            os.kill(svc.proc.pid, signal.SIGTERM if k % 2 else signal.SIGINT)
        except ProcessLookupError:
            break
    # It must end, not hang; the exit code is the last signal's when one lands after the
    # interpreter has begun shutting down (default handlers are back by then).
    svc.wait(timeout=15.0)
    assert "stopped" in svc.output(), svc.output()


@pytest.mark.slow
def test_features_waiting_for_the_reference_does_not_flood_the_hub(hub: Bus, start_service) -> None:
    """Nobody serves the reference yet: each query is answered at once with nothing. The
    service used to ask again at once, 5000 times a second, which kept the hub from
    admitting the camera and the recorder of a campaign's first stacks. It asks at most
    once every ``QUERY_RETRY_S`` now; the window is three of its heartbeats."""
    import zenoh

    from vservo.shared.runtime import QUERY_RETRY_S

    asked: list[float] = []

    def count(_query: zenoh.Query) -> None:  # never answers: as if nobody served it
        asked.append(time.monotonic())

    quiet = hub.session.declare_queryable(hub.keys.reference, zenoh.handlers.Callback(count))
    try:
        svc = start_service("features", wait_ready=False)
        assert wait_for(lambda: any("waiting for the reference" in x for x in svc.lines), 60.0)
        beats = hub.subscribe({hub.keys.status("features"): Status}, depth=64)
        first = _get(beats)
        before = len(asked)
        for _ in range(3):
            last = _get(beats)
        queries = len(asked) - before
        span = last.stamp - first.stamp  # on the service's own clock
        assert queries <= span / QUERY_RETRY_S + 3, f"{queries} queries in {span:.1f} s"
        assert svc.stop(timeout=10.0) == 0
    finally:
        quiet.undeclare()


@pytest.mark.slow
def test_an_episode_ends_the_loop_and_runs_it_again_on_its_own_keys(
    hub: Bus, start_service, endpoint: str, robot: str
) -> None:
    """A service told of an episode (``shared.messages.Episode``) ends its loop, forgets what
    it declared on the bus, and runs the loop again with the episode's command line on the
    episode's keys: its old keys no longer reach it; an idle episode ends the loop and the
    process waits, its token gone, until a stop (exit code 0)."""
    from vservo.shared.keys import Keys
    from vservo.shared.messages import Episode

    ctl = start_service("controller", "--set", 'control.features="inliers"')
    e1 = Keys(robot, 1)
    line = shlex.join(
        [
            "--scenario",
            str(scenario_file("unicycle-exp1")),
            "--robot",
            robot,
            "--connect",
            endpoint,
            "--set",
            'control.gain_mode="constant"',
        ]
    )
    base_errors = hub.subscribe({hub.keys.servo_error: ServoError}, depth=8)
    errors = hub.subscribe({e1.servo_error: ServoError}, depth=8)
    commands = hub.subscribe({e1.command: Command}, depth=8)
    announce = hub.publisher(hub.keys.episodes)
    announce.put(Episode(seq=1, stamp=0.0, args={"controller": line, "camera": ""}))
    st = _status_of(hub, "controller", lambda s: s.episode == 1 and s.state == "ready")
    assert st.counters == {"inbox_queued": 0, "inbox_dropped": 0}  # counted afresh
    assert hub.tokens(e1.alive_all, 2.0) == [e1.alive("controller")]
    assert hub.tokens(hub.keys.alive_all, 2.0) == []  # episode 0's token is gone
    hub.publisher(hub.keys.matches).put(_geometric_matches(1, np.array([0.05, 0.0, 0.0])))
    pub = hub.publisher(e1.matches)
    pub.put(_geometric_matches(2, np.array([0.05, 0.0, 0.0])))
    err, cmd = _get(errors), _get(commands)
    assert err.seq == 2 and cmd.seq == 2 and cmd.model == "unicycle"  # the episode's scenario
    assert base_errors.get(timeout=0.5) is None  # the old keys reach nothing
    # An older or repeated announcement changes nothing; an idle one ends the loop.
    announce.put(Episode(seq=1, stamp=0.0, args={"controller": line}))
    announce.put(Episode(seq=1, stamp=0.0, args={"controller": ""}))
    _status_of(hub, "controller", lambda s: s.episode == 1 and s.state == "idle")
    assert wait_for(lambda: hub.tokens(e1.alive_all, 1.0) == [], 10.0)
    pub.put(_geometric_matches(3, np.array([0.05, 0.0, 0.0])))
    assert errors.get(timeout=0.5) is None
    assert ctl.stop() == 0 and "episode 1: " in ctl.output()
