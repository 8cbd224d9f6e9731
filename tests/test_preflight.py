"""The pre-flight check on real renders: a robot that does what it is told passes on every
axis; one that turns the wrong way, ignores an axis or carries its camera elsewhere than the
scenario says is caught before it servoes, with the field to change."""

from __future__ import annotations

import numpy as np
import pytest

from tests.closed_loop import drive
from vservo.deploy.catalogue import load_scenario
from vservo.shared.control.preflight import PROBE_M, PROBE_RAD


def _check(name: str, **perturbations: object) -> tuple[object, list[np.ndarray]]:
    sc = load_scenario(name).with_overrides(
        run={"preflight": True}, perturbations=dict(perturbations)
    )
    loop = drive(sc, 200, until=lambda d: d.servo != "checking")
    return loop, loop.poses


@pytest.mark.parametrize("name", ["paper-exp1", "unicycle-exp1", "arm-visp-tutorial"])
@pytest.mark.slow
def test_a_robot_that_does_what_it_is_told_passes_and_ends_where_it_began(name: str) -> None:
    loop, poses = _check(name)
    result = loop.session.checked  # type: ignore[attr-defined]
    assert result is not None and result.passed, result
    assert loop.last.servo == "running"  # on to servo  # type: ignore[attr-defined]
    moves = np.abs(np.array(poses) - poses[0]).max(axis=0)
    # small probes only: millimetres and a fraction of a degree, each undone
    linear = moves[:3] if len(moves) == 6 else moves[:2]
    angular = moves[3:] if len(moves) == 6 else moves[2:]
    # (an arm's joints follow the camera twist to within a percent)
    assert linear.max() <= 1.01 * PROBE_M and angular.max() <= 1.01 * PROBE_RAD, moves
    # back where it began (an arm's joint steps, damped near its limits, undo to 0.5 mm)
    np.testing.assert_allclose(poses[-1], poses[0], atol=5e-4 if len(moves) == 6 else 1e-9)


@pytest.mark.parametrize(
    ("name", "fault", "axis", "verdict", "fix"),
    [
        ("unicycle-exp1", {"command_scale": [1.0, -1.0]}, "turn", "inverted", "other way"),
        ("unicycle-exp1", {"command_scale": [-1.0, 1.0]}, "forward", "inverted", "other way"),
        (
            "paper-exp1",
            {"command_scale": [0.0, 1.0, 1.0]},
            "lateral",
            "ignored",
            "robot.model = 'unicycle'",
        ),
        (
            "unicycle-exp1",
            {"camera_yaw_error_rad": 0.35},
            "forward",
            "mis-mounted",
            "° off its optical axis: it looks right",
        ),
        (
            "arm-visp-tutorial",
            {"command_scale": [1, 1, 1, 1, -1, 1]},
            "ωy",
            "inverted",
            "other way",
        ),
    ],
)
@pytest.mark.slow
def test_a_robot_that_does_otherwise_is_caught_before_it_servoes(
    name: str, fault: dict[str, object], axis: str, verdict: str, fix: str
) -> None:
    loop, poses = _check(name, **fault)
    result = loop.session.checked  # type: ignore[attr-defined]
    assert result is not None and not result.passed
    assert result.axes[axis].verdict == verdict, result.axes
    assert fix in result.axes[axis].fix, result.axes[axis].fix
    others = {a: r.verdict for a, r in result.axes.items() if a != axis}
    assert set(others.values()) == {"right"}, others
    assert loop.last.servo == "stopped"  # type: ignore[attr-defined]
    assert loop.last.reason.startswith("pre-flight check failed")  # type: ignore[attr-defined]
