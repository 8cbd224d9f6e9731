"""Two runs side by side, frame by frame: how far a replay's signals are from the recorded
ones (``vservo replay --check``), and the deviation curves ``vservo view BASE REPLAY`` draws.

A signal is a scalar series of the recording (``entities``): ``{frame: value}``. The checked
signals and their default tolerances (absolute; a lockstep replay of an unchanged pipeline
reproduces them exactly, so they sit far above floating-point noise, ~1e-15, and far below a
change of behaviour: commands are small near the goal, and 1.5 × the adaptive gain's
exponential term moved a run's commands by at most 0.96e-3 m/s, 1.01 × by 1.9e-5):

- every command component ``command/<axis>``: 1e-6 (m/s or rad/s);
- ``servo/mean_px``: 1e-4 px; ``servo/error_norm``: 1e-6 (normalised image units).

The pipeline's stages, in the order a frame goes through them (``STAGES``), name where two
runs part: the point features the law stacks, the matches kept by the estimator, the
homography's support, the feature error, the command.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from vservo.shared.recording import entities as E

Series = Mapping[str, Mapping[int, float]]  # signal → {frame: value}

COMMANDS = "command"  # a tolerance for every command component at once
TOLERANCES: dict[str, float] = {COMMANDS: 1e-6, E.MEAN_PX: 1e-4, E.ERROR_NORM: 1e-6}
STAGES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("features", (E.N_FEATURES,)),
    ("matches", (E.N_INLIERS, E.estimator("inliers"))),
    ("homography", (E.estimator("hypotheses"), E.estimator("models_verified"))),
    ("error", (E.MEAN_PX, E.ERROR_NORM)),
    ("command", tuple(E.command(n) for n in dict.fromkeys(sum(E.COMMAND_NAMES.values(), ())))),
)


def stage_of(signal: str) -> str | None:
    """The stage a signal belongs to (``STAGES``), or None."""
    return next((stage for stage, names in STAGES if signal in names), None)


def tolerance_of(signal: str, tolerances: Mapping[str, float]) -> float | None:
    """The tolerance of ``signal``: its own entry, else ``command``'s for a command
    component; None for a signal that is not checked."""
    if signal in tolerances:
        return tolerances[signal]
    if signal.startswith(E.command("")):
        return tolerances.get(COMMANDS)
    return None


def parse_tolerances(items: list[str]) -> dict[str, float]:
    """``["command=1e-2", "servo/mean_px=0.1"]`` over ``TOLERANCES``; ``ValueError`` names a
    malformed item or an unknown signal."""
    known = {COMMANDS, E.MEAN_PX, E.ERROR_NORM}
    known |= {E.command(n) for names in E.COMMAND_NAMES.values() for n in names}
    out = dict(TOLERANCES)
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in known:
            raise ValueError(
                f"--tolerance {item!r}: expected SIGNAL=VALUE, SIGNAL one of "
                f"{', '.join(sorted(known))}"
            )
        try:
            tol = float(value)
        except ValueError:
            raise ValueError(f"--tolerance {item!r}: {value!r} is not a number") from None
        if not tol >= 0:
            raise ValueError(f"--tolerance {item!r}: must be ≥ 0")
        out[name] = tol
    return out


@dataclass(frozen=True)
class SignalCheck:
    """One signal of a replay against its recording: over ``frames`` frames both hold, the
    largest absolute deviation ``max_abs_deviation`` (at ``at_frame``), the first frame out
    of ``tolerance`` (``first_out``, None if none) and whether it stayed within (``ok``)."""

    frames: int
    max_abs_deviation: float
    at_frame: int | None
    first_out: int | None
    tolerance: float
    ok: bool


def check_signals(
    recorded: Series, computed: Series, frames: list[int], tolerances: Mapping[str, float]
) -> dict[str, SignalCheck]:
    """Every checked signal of ``recorded`` against ``computed`` over ``frames`` (in order)."""
    out: dict[str, SignalCheck] = {}
    for name, rec in sorted(recorded.items()):
        tol = tolerance_of(name, tolerances)
        if tol is None:
            continue
        got = computed.get(name, {})
        common = [f for f in frames if f in rec and f in got]
        dev = {f: abs(got[f] - rec[f]) for f in common}
        worst = max(common, key=dev.__getitem__, default=None)
        first = next((f for f in common if not dev[f] <= tol), None)
        out[name] = SignalCheck(
            frames=len(common),
            max_abs_deviation=dev[worst] if worst is not None else 0.0,
            at_frame=worst,
            first_out=first,
            tolerance=tol,
            ok=first is None,
        )
    return out


@dataclass(frozen=True)
class Deviation:
    """Where a replay first leaves its recording: the ``frame`` and the ``signal`` (an
    entity path, or ``no command`` for a frame that got none)."""

    frame: int
    signal: str


NO_COMMAND = "no command"


def first_deviation(signals: Mapping[str, SignalCheck], missing: list[int]) -> Deviation | None:
    """The earliest frame out of tolerance over every signal, or the earliest frame without
    a command, whichever comes first (on one frame: the earliest stage)."""
    order = {name: k for k, (_, names) in enumerate(STAGES) for name in names}
    found = [
        (s.first_out, order.get(name, len(STAGES)), name)
        for name, s in signals.items()
        if s.first_out is not None
    ]
    if missing:
        found.append((min(missing), len(STAGES) + 1, NO_COMMAND))
    if not found:
        return None
    frame, _, signal = min(found)
    return Deviation(frame, signal)


def deviations(base: Series, other: Series) -> dict[str, dict[int, float]]:
    """|other − base| per frame of every signal both runs hold, on the frames both hold."""
    out: dict[str, dict[int, float]] = {}
    for name, a in base.items():
        b = other.get(name)
        if b is None:
            continue
        out[name] = {f: abs(b[f] - a[f]) for f in sorted(a.keys() & b.keys())}
    return out


def parting(base: Series, other: Series) -> dict[str, int]:
    """Per stage (``STAGES``), the first frame at which any of its signals differs at all
    between the two runs; stages that never part are left out."""
    dev = deviations(base, other)
    out: dict[str, int] = {}
    for stage, names in STAGES:
        frames = [f for n in names for f, d in dev.get(n, {}).items() if d > 0]
        if frames:
            out[stage] = min(frames)
    return out


__all__ = [
    "COMMANDS",
    "NO_COMMAND",
    "STAGES",
    "TOLERANCES",
    "Deviation",
    "SignalCheck",
    "check_signals",
    "deviations",
    "first_deviation",
    "parse_tolerances",
    "parting",
    "stage_of",
    "tolerance_of",
]
