"""Scenario and stack files: every shipped file loads; every error names file, field, reason."""

from __future__ import annotations

import typing
from pathlib import Path

import pytest

from vservo.deploy.catalogue import load_scenario, load_stack, scenario_names
from vservo.shared.config import ConfigError, FeaturesConfig
from vservo.shared.runtime import parse_overrides
from vservo.shared.vision.features import DETECTORS
from vservo.shared.vision.robust import METHODS

PAPER = ("paper-exp1", "table1-brightness", "table1-rotation", "table1-scale")


def test_all_shipped_scenarios_load() -> None:
    names = scenario_names()
    for name in PAPER:
        assert name in names
    for name in names:
        sc = load_scenario(name)
        assert sc.name == name
        assert sc.texture_path().exists()


def test_paper_initial_errors() -> None:
    exp1 = load_scenario("paper-exp1")
    assert (exp1.start.x_m, exp1.start.z_m, exp1.start.theta_rad) == (0.11, 0.13, 0.12)
    assert exp1.perturbations.illumination == pytest.approx(0.6)
    assert load_scenario("table1-brightness").start.x_m == pytest.approx(0.23)
    assert abs(load_scenario("table1-rotation").start.theta_rad) == pytest.approx(0.3)
    assert load_scenario("table1-scale").start.z_m == pytest.approx(-0.5)


def test_config_choices_are_the_backends() -> None:
    hints = typing.get_type_hints(FeaturesConfig)
    assert set(typing.get_args(hints["detector"])) == set(DETECTORS)
    assert set(typing.get_args(hints["estimator"])) == set(METHODS)


def test_stack_file_loads() -> None:
    stack = load_stack()
    assert stack.order[-1] == "simulator"
    assert set(stack.order) == {"recorder", "camera", "features", "controller", "simulator"}


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "field", "reason"),
    [
        ('name = "x"\n[control]\ngain = -1.0\n', "control.gain", "must be in (0, 20]"),
        ('name = "x"\n[control]\ngain = "fast"\n', "control.gain", "expected a number"),
        ('name = "x"\n[control]\ngian = 1.0\n', "control.gian", "unknown field"),
        ('name = "x"\n[features]\ndetector = "surf2"\n', "features.detector", "is not one of"),
        ('name = "x"\n[camera]\nwidth = 10\n', "camera.width", "must be 32…4096"),
        ('name = "x"\n[camera]\nwidth = 640.5\n', "camera.width", "expected an integer"),
        ('name = "x"\n[run]\nmode = "fast"\n', "run.mode", "is not one of"),
        (
            'name = "x"\n[perturbations]\nocclusions = [[0.5, 0.1, 0.2, 0.3]]\n',
            "perturbations.occlusions[0]",
            "0 ≤ u0 < u1 ≤ 1",
        ),
        (
            'name = "x"\n[perturbations]\nocclusions = [[0.5, 0.1]]\n',
            "perturbations.occlusions[0]",
            "expected 4 values",
        ),
        ('name = "x"\n[start]\ntheta_rad = nan\n', "start.theta_rad", "not finite"),
        ('name = "x"\ncontrol = 3\n', "control", "expected a table"),
        ('description = "no name"\n', "name", "required field is missing"),
        ('name = "x"\n[target]\ntexture = "nope.png"\n', "target.texture", "no file"),
        ('name = "x"\n[camera]\ncalibration = "no.yaml"\n', "camera.calibration", "no file"),
    ],
)
def test_bad_scenario_names_file_field_and_reason(
    tmp_path: Path, text: str, field: str, reason: str
) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_scenario(str(path))
    message = str(info.value)
    assert message.startswith(f"{path}: {field}"), message
    assert reason in message, message


def test_a_missing_goal_image_is_refused_where_it_is_read_not_where_it_is_taken(
    tmp_path: Path,
) -> None:
    """``vservo capture`` takes the goal image a scenario names: loading the scenario must
    not need it. A stack that runs the features service refuses it before it starts."""
    from vservo.deploy.supervisor import Supervisor

    path = _write(tmp_path, 'name = "x"\n[features]\nreference_image = "goal.png"\n')
    sc = load_scenario(str(path))
    with pytest.raises(ConfigError, match=r"features.reference_image: no file .*goal.png"):
        sc.check_reference()
    with pytest.raises(ConfigError, match=r"bad.toml: features.reference_image: no file"):
        Supervisor(str(path))
    (tmp_path / "goal.png").write_bytes(b"")
    sc.check_reference()


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(str(_write(tmp_path, "name = \n")))
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(str(tmp_path / "missing.toml"))
    with pytest.raises(ConfigError, match="no such scenario .*known: .*paper-exp1"):
        load_scenario("no-such-scenario")
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(str(tmp_path / "bin.toml"))


def test_bad_stack_file(tmp_path: Path) -> None:
    path = tmp_path / "stack.toml"
    path.write_text('stages = [["camera", "warp"]]\n')
    with pytest.raises(ConfigError, match=r"stack.toml: stages: unknown service 'warp'"):
        load_stack(path)
    path.write_text('stages = [["camera"]]\n[services.camera]\nbackoff_s = -1.0\n')
    with pytest.raises(ConfigError, match="services.camera.backoff_s: must be"):
        load_stack(path)
    for bad, reason in (("-2", "must be 0…2000000000 µs, or -1"), ("0.5", "expected an integer")):
        path.write_text(f'stages = [["camera"]]\ncpu_latency_us = {bad}\n')
        with pytest.raises(ConfigError, match=f"stack.toml: cpu_latency_us: {reason}"):
            load_stack(path)
    path.write_text('stages = [["camera", "simulator"]]\ncpu_latency_us = -1\n')
    assert load_stack(path).cpu_latency_us == -1


def test_overrides_are_validated() -> None:
    sc = load_scenario("paper-exp1")
    changed = sc.with_overrides(**parse_overrides(['run.mode="realtime"', "control.gain=0.5"]))
    assert changed.run.mode == "realtime" and changed.control.gain == 0.5
    with pytest.raises(ConfigError, match="control.gain: must be"):
        sc.with_overrides(**parse_overrides(["control.gain=0"]))
    with pytest.raises(ConfigError, match="run.mode: 'fast' is not one of"):
        sc.with_overrides(**parse_overrides(['run.mode="fast"']))
    with pytest.raises(ConfigError, match="control.gian: unknown field"):
        sc.with_overrides(**parse_overrides(["control.gian=1.0"]))
    with pytest.raises(ConfigError, match="robots: unknown section"):
        sc.with_overrides(**parse_overrides(["robots.model=1"]))
    with pytest.raises(ConfigError, match="expected section.field=value"):
        parse_overrides(["gain=1"])
    with pytest.raises(ConfigError, match="not TOML"):
        parse_overrides(["control.gain=fast"])
