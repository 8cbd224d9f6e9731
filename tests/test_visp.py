"""vservo's law against ViSP's vpServo (EYEINHAND_CAMERA, PSEUDO_INVERSE), the field's reference
implementation: a few lines of C++ (tests/visp/vpservo_reference.cpp) compiled against the
Debian package libvisp-dev, fed the same random point sets. Interaction matrices at the
current, desired and mean features; the 6-DOF camera and the paper's planar (vx, vz, ωy)
through ViSP's setCameraDoF; task sequencing through computeControlLaw(t); and the adaptive
gain against vpAdaptiveGain."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from vservo.shared.control.features import Interaction, PointFeatures
from vservo.shared.control.law import Ibvs, LawSettings, adaptive_gain, compute_command

SOURCE = Path(__file__).parent / "visp" / "vpservo_reference.cpp"
RELATIVE = 1e-9
Reference = Callable[[str], list[np.ndarray]]


def _visp_flags() -> list[str] | None:
    if shutil.which("g++") is None or shutil.which("pkg-config") is None:
        return None
    r = subprocess.run(["pkg-config", "--cflags", "--libs", "visp"], capture_output=True, text=True)
    return r.stdout.split() if r.returncode == 0 else None


# Its tests share a costly module fixture: one worker runs them all (`make test`, xdist).
pytestmark = pytest.mark.xdist_group("test_visp")


@pytest.fixture(scope="module")
def visp(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Reference]:
    flags = _visp_flags()
    if flags is None:
        pytest.skip("ViSP is not installed (Debian: libvisp-dev, which .ci/run installs)")
    exe = tmp_path_factory.mktemp("visp") / "vpservo_reference"
    build = subprocess.run(
        ["g++", "-O2", "-std=c++17", str(SOURCE), "-o", str(exe), *flags],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr

    def run(problems: str) -> list[np.ndarray]:
        r = subprocess.run([str(exe)], input=problems, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        return [np.array([float(v) for v in line.split()]) for line in r.stdout.splitlines()]

    yield run


def _points(rng: np.random.Generator, n: int, motion: float = 1.0) -> PointFeatures:
    """n points of a scene 0.5–1.5 m ahead of the desired camera, seen from a camera moved by
    up to 0.2·``motion`` m and 0.5·``motion`` rad (a rigid motion, so depths agree)."""
    xy_star = rng.uniform(-0.4, 0.4, (n, 2))
    z_star = rng.uniform(0.5, 1.5, n)
    X = np.column_stack([xy_star * z_star[:, None], z_star])
    R, _ = cv2.Rodrigues(rng.uniform(-0.5, 0.5, 3) * motion)
    Xc = X @ R.T + rng.uniform(-0.2, 0.2, 3) * motion
    return PointFeatures(Xc[:, :2] / Xc[:, 2:], xy_star, Xc[:, 2], z_star)


def _num(v: float) -> str:
    """A float as the shortest text that reads back to the same double."""
    return repr(float(v))


def _problem(
    kind: str, gain: float, mu: float, dof: str, frames: list[tuple[float, PointFeatures]]
) -> str:
    n = len(frames[0][1])
    lines = [f"{kind} {_num(gain)} {_num(mu)} {dof} {len(frames)} {n}"]
    for t, f in frames:
        lines.append(_num(t))
        rows = np.column_stack([f.s, f.z, f.s_star, f.z_star])
        lines.extend(" ".join(_num(v) for v in row) for row in rows)
    return "\n".join(lines) + "\n"


def _close(ours: np.ndarray, theirs: np.ndarray) -> float:
    return float(np.linalg.norm(ours - theirs) / np.linalg.norm(theirs))


@pytest.mark.parametrize("kind", ["current", "desired", "mean"])
@pytest.mark.slow
def test_the_6dof_law_is_vpservos_on_random_point_sets(visp: Reference, kind: Interaction) -> None:
    rng = np.random.default_rng(16)
    sets = [_points(rng, int(rng.integers(4, 40))) for _ in range(40)]
    gains = rng.uniform(0.1, 2.0, len(sets))
    theirs = visp(
        "".join(
            _problem(kind, g, -1.0, "1 1 1 1 1 1", [(0.0, f)])
            for f, g in zip(sets, gains, strict=True)
        )
    )
    worst = 0.0
    for f, g, v in zip(sets, gains, theirs, strict=True):
        settings = LawSettings(gain=g, interaction=kind, model="camera6", limits=(1e9,) * 6)
        ours = compute_command(f, settings)
        assert ours.condition < settings.max_condition  # ViSP does not damp: same inverse
        worst = max(worst, _close(ours.values, v))
    assert worst < RELATIVE, worst


@pytest.mark.parametrize("kind", ["current", "desired", "mean"])
def test_the_planar_law_is_vpservo_with_three_camera_dof(
    visp: Reference, kind: Interaction
) -> None:
    """The paper's law (vx, vz, ωy) is ViSP's with setCameraDoF(1 0 1 0 1 0), including the
    adaptive gain: ours evaluates λ at ‖e‖, which ViSP takes as its constant λ here."""
    rng = np.random.default_rng(3)
    sets = [_points(rng, int(rng.integers(4, 40)), motion=0.3) for _ in range(40)]
    settings = LawSettings(gain_mode="adaptive", interaction=kind, limits=(1e9,) * 3)
    ours = [compute_command(f, settings) for f in sets]
    theirs = visp(
        "".join(
            _problem(kind, c.gain, -1.0, "1 0 1 0 1 0", [(0.0, f)])
            for f, c in zip(sets, ours, strict=True)
        )
    )
    for c, v in zip(ours, theirs, strict=True):
        assert np.all(np.abs(v[[1, 3, 5]]) < 1e-12 * np.linalg.norm(v))  # ViSP's projection
        assert _close(c.values, v[[0, 2, 4]]) < RELATIVE


def test_task_sequencing_is_vpservos_computecontrollaw_of_t(visp: Reference) -> None:
    """Frames of a camera closing in on its goal, 0.1 s apart: V(0) = 0, then
    −λ·L̂⁺·e + λ·(L̂⁺·e)(0)·exp(−μt), as ViSP's computeControlLaw(t)."""
    rng = np.random.default_rng(1507)
    first = _points(rng, 12)
    frames = []
    for k in range(20):
        w = 0.9**k  # the current points move toward the desired ones
        f = PointFeatures(
            w * first.s + (1 - w) * first.s_star,
            first.s_star,
            w * first.z + (1 - w) * first.z_star,
            first.z_star,
        )
        frames.append((0.1 * k, f))
    settings = LawSettings(gain=0.8, model="camera6", limits=(1e9,) * 6, sequencing_mu=4.0)
    law = Ibvs(settings, period_s=0.1)
    ours = [law([f]).values for _, f in frames]
    theirs = visp(_problem(settings.interaction, 0.8, 4.0, "1 1 1 1 1 1", frames))
    assert np.linalg.norm(ours[0]) < 1e-12 and np.linalg.norm(theirs[0]) < 1e-12
    for k, (a, b) in enumerate(zip(ours[1:], theirs[1:], strict=True)):
        assert _close(a, b) < RELATIVE, k


def test_the_adaptive_gain_is_vpadaptivegain(visp: Reference) -> None:
    rng = np.random.default_rng(7)
    cases = [
        (rng.uniform(1, 4), rng.uniform(0.1, 1), rng.uniform(1, 50), rng.uniform(0, 0.5))
        for _ in range(50)
    ]
    theirs = visp("".join(f"gain {' '.join(_num(v) for v in case)}\n" for case in cases))
    for (l0, linf, slope, x), v in zip(cases, theirs, strict=True):
        assert abs(adaptive_gain(x, l0, linf, slope) - v[0]) <= RELATIVE * abs(v[0])
