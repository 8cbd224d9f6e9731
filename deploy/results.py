"""The results vservo's commands hand on, defined once: a run's summary (``vservo run
--json``), the row a bench or a campaign keeps of one run, and the pre-flight check's verdict.
A campaign's own statistics are in ``deploy.bench.campaign.results``.

Every one is a frozen dataclass; ``to_json`` is the one way to JSON (nested results, lists and
dicts of them), and ``from_json`` of each the way back, told which pose error the run has
(a planar robot's or an arm's: ``vservo.shared.geometry.kinematics``), never guessing it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Self

from vservo.shared.geometry.kinematics import ArmPoseError, PlanarPoseError, PoseError
from vservo.shared.messages import PreflightReport

PoseErrorType = type[PlanarPoseError] | type[ArmPoseError]


def to_json(value: Any) -> Any:
    """``value`` as JSON-ready data: a dataclass as the dict of its fields (in their order),
    recursively through dataclasses, dicts, lists and tuples; anything else as it is."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_json(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    return value


def _pose(data: Any, pose_type: PoseErrorType) -> PoseError | None:
    return None if data is None else pose_type(**data)


@dataclass(frozen=True)
class PreflightSummary:
    """The pre-flight check's outcome: ``passed``, the ``failure`` (None if it passed) and each
    probed axis's verdict (right, inverted, ignored, mis-mounted, unclear)."""

    passed: bool
    failure: str | None
    axes: dict[str, str]

    @classmethod
    def of(cls, report: PreflightReport) -> Self:
        return cls(report.passed, report.failure or None, dict(report.verdicts))


@dataclass(frozen=True)
class RunSummary:
    """A run's summary: exactly the fields of the summary JSON the README documents, in its
    order. Errors in px (feature), m and rad (pose); ``stage_ms`` medians per stage;
    ``restarts`` per service; None where a real robot does not tell (its pose, its path)."""

    scenario: str
    converged: bool
    stopped: str | None  # why a bound stopped servoing ("wandering: …"), or None
    iterations: int
    final_feature_error_px: float | None  # None: the target was lost on the last frame
    final_pose_error: PoseError | None
    lost_frames: int
    path_length_m: float | None
    straight_line_m: float | None
    min_target_in_view: float | None
    inlier_ratio: float | None
    inlier_ratio_min: float | None
    joint_limit_margin_rad: float | None
    recording: str
    detector: str
    estimator: str
    restarts: dict[str, int]
    stage_ms: dict[str, float]
    wall_s: float
    preflight: PreflightSummary | None

    @property
    def cause(self) -> str | None:
        """Why the run did not converge, as one word (None if it did): the bound that stopped
        it (``wandering``, ``diverging``, ``no-progress``, ``pre-flight``), ``lost`` (the
        target was lost on the last frame) or ``not-converged`` (the iteration limit came
        first)."""
        if self.stopped:  # "wandering: the camera has …" → "wandering"
            return self.stopped.split(":", 1)[0].replace(" ", "-")
        if not self.converged:
            return "lost" if self.final_feature_error_px is None else "not-converged"
        return None

    @classmethod
    def from_json(cls, data: dict[str, Any], pose_type: PoseErrorType) -> Self:
        pre = data["preflight"]
        return cls(
            **{
                **data,
                "final_pose_error": _pose(data["final_pose_error"], pose_type),
                "preflight": None if pre is None else PreflightSummary(**pre),
            }
        )


@dataclass(frozen=True, kw_only=True)
class RunRow:
    """What a bench or a campaign keeps of one run: its outcome (the summary's fields of that
    name, ``cause`` as ``RunSummary.cause``, ``mismatches`` the kept inliers off the true
    homography), or — its stack failed or stalled — ``cause`` "stack" and the ``error``."""

    converged: bool
    cause: str | None
    iterations: int | None
    final_feature_error_px: float | None = None
    final_pose_error: PoseError | None = None
    lost_frames: int | None = None
    path_length_m: float | None = None
    straight_line_m: float | None = None
    min_target_in_view: float | None = None
    inlier_ratio: float | None = None
    inlier_ratio_min: float | None = None
    joint_limit_margin_rad: float | None = None
    mismatches: int | None = None
    error: str | None = None

    @staticmethod
    def outcome(summary: RunSummary, mismatches: int) -> dict[str, Any]:
        """The fields of a row of a run that ran, from its summary."""
        names = {f.name for f in dataclasses.fields(RunRow)} - {"cause", "mismatches", "error"}
        return {
            **{n: getattr(summary, n) for n in names},
            "cause": summary.cause,
            "mismatches": mismatches,
        }

    @staticmethod
    def stack_failure(error: str) -> dict[str, Any]:
        """The fields of a row of a run whose stack did not run to its end."""
        return {"converged": False, "cause": "stack", "iterations": None, "error": error}

    @property
    def ran(self) -> bool:
        """The run ran to its end and its pose is known (a simulated robot)."""
        return self.final_pose_error is not None

    @classmethod
    def from_json(cls, data: dict[str, Any], pose_type: PoseErrorType) -> Self:
        return cls(**{**data, "final_pose_error": _pose(data["final_pose_error"], pose_type)})
