"""The unicycle law: a differential-drive robot, its camera ``l`` ahead of the wheel axis on
the robot's forward axis, driven to the desired pose (x, z, θ) from the camera's planar pose
(``shared.control.features.PlanarPose``), with the target's bearing held inside the image.

No smooth time-invariant feedback stabilises a unicycle (Brockett, "Asymptotic stability and
feedback stabilization", 1983): a law through the robot Jacobian, V = −λ·(L̂·J)⁺·e, stalls
with the lateral offset left. This law is discontinuous and sequenced instead, in the
target-centred polar coordinates of the wheel axis's centre A, the point that moves only
along the heading (T is the target centre, d* ahead of the desired camera; Aicardi,
Casalino, Bicchi and Balestrino, "Closed loop steering of unicycle-like vehicles via Lyapunov
techniques", IEEE RAM 1995, steer in polar coordinates of the goal):

    r  distance from A to T (m); goal d* + l; L = ln(r/(d* + l))
    φ  A's position angle about T, positive right of the target's normal; goal 0
    ψ  the bearing of T from A, positive right of the heading; goal 0
    θ = −φ − ψ

At the goal A, the camera and T lie on the heading, so r = d* + l, φ = ψ = 0 is the desired
pose. With v the forward speed (m/s) and ω the turn rate about the camera's y axis (rad/s,
positive turns the optical axis toward +x) — the camera's twist is (vx, vz, ωy) =
(l·ω, v, ω) —

    ṙ = −v·cos ψ,   φ̇ = −v·sin ψ/r,   ψ̇ = −ω − φ̇.

The camera, l ahead of A, sees T at a wider bearing ψ_c than A does (narrower for l < 0):
r·sin(ψ_c − ψ) = l·sin ψ_c, so ψ ≤ ψ_max − asin(l·sin ψ_max/r) keeps ψ_c ≤ ψ_max.

Holding ψ, the camera moves on a logarithmic spiral about T, dφ/dL = tan ψ: the curves along
which the field of view binds in the shortest paths under a field-of-view constraint
(Bhattacharya, Murrieta-Cid and Hutchinson, "Optimal paths for landmark-based navigation by
differential-drive vehicles with field-of-view constraints", IEEE T-RO 2007; Salaris,
Fontanelli, Pallottino and Bicchi, "Shortest paths for a robot with nonholonomic and
field-of-view constraints", IEEE T-RO 2010). The law sequences such paths, as López-Nicolás,
Guerrero and Sagüés sequence homography-based steps ("Homography-based control scheme for
mobile robots with nonholonomic and field-of-view constraints", IEEE T-SMC-B 2010):

- **approach**: ψ_ref = atan(κ·φ/L) and v = k·(r − d* − l), scaled down while ψ is still far
  from ψ_ref (turn first, then drive). Along the way dφ/dL = κ·φ/L, so φ
  shrinks as |L|^κ and reaches 0 with L (κ > 1), while ψ_ref ∝ |L|^(κ−1) reaches 0 too: the
  robot arrives at r = d* + l, φ = 0, ψ = 0, the desired pose. It applies while the target's
  bearing it asks for stays inside the bound, κ·|φ| ≤ tan(ψ_max)·|L|; ψ_ref is clipped to
  ±ψ_max, and the leg ends only when it would need ``LEAVE`` times the bound.
- **back off**: otherwise (too far to the side for the distance left) the robot backs away at
  full speed with ψ_ref = −ψ_max·sign φ, which already shrinks |φ| on the way out, until
  κ·|φ| ≤ ``ROOM``·tan(ψ_max)·L. The gap between ``ROOM`` and ``LEAVE`` keeps the legs
  from chattering on the noise of a pose estimated from few matches.
- **final**: once |φ| < φ_tol (and |ψ| < ``FINAL_PSI``) the lateral offset is below what
  the image error can tell from a turn; ψ_ref = 0 and v = k·(r − d* − l) finish depth and heading.

ψ follows ψ_ref through ψ̇ = −k_ψ·(ψ − ψ_ref), exactly: ω = k_ψ·(ψ − ψ_ref) + v·sin ψ/r.
The command is saturated in the camera-twist space as the IBVS law's is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vservo.shared.control.features import Feature, PlanarPose, PointFeatures
from vservo.shared.control.law import CommandResult
from vservo.shared.geometry.kinematics import saturate, unicycle_jacobian

KAPPA = 1.5  # φ ∝ |L|^κ on the approach
ROOM = 0.5  # the back-off ends with this margin inside the approach's bound
LEAVE = 1.5  # the approach ends when it needs this much more than the bound
PSI_GAIN = 3.0  # k_ψ = PSI_GAIN·k
FOV_FRACTION = 0.8  # ψ_max puts the target centre within this fraction of the half-width
# φ_tol = FINAL_PX·convergence_px/fx. At 10 the final leg let a robot settle 0.95 cm to the
# side with its heading compensating (0.4 px of image error: "converged"); at 4, on the same
# 40 random starts, all converge within 0.29 cm and 0.003 rad, in as many iterations.
FINAL_PX = 4.0
FINAL_PSI = 0.05  # rad: the final leg starts with the target this close to the centre


@dataclass(frozen=True)
class UnicycleSettings:
    """``gain`` k (1/s); ``distance_m`` d* (m); ``camera_offset_m`` l (m); ``psi_max_rad``
    the bound on the target's bearing in the camera; ``phi_tol_rad`` where the final leg
    starts;
    ``limits`` |vx|, |vz| (m/s), |ωy| (rad/s) of the camera twist."""

    gain: float
    distance_m: float
    camera_offset_m: float
    psi_max_rad: float
    phi_tol_rad: float
    limits: tuple[float, float, float]

    @staticmethod
    def field_of_view(width: int, cx: float, fx: float) -> float:
        """ψ_max (rad): the target centre stays within ``FOV_FRACTION`` of the image's
        half-width on its nearer side."""
        return math.atan(FOV_FRACTION * min(cx, width - 1 - cx) / fx)


def polar(pose: np.ndarray, distance_m: float, offset_m: float = 0.0) -> tuple[float, float, float]:
    """(r, φ, ψ) about the target centre — ``distance_m`` ahead of the desired camera — of
    the point ``offset_m`` behind the camera pose (x_m, z_m, theta_rad) on the robot's
    forward axis: the camera itself for 0, the wheel axis for the camera offset l."""
    x, z, theta = (float(v) for v in pose)
    x, z = x - offset_m * math.sin(theta), z - offset_m * math.cos(theta)
    r = math.hypot(x, distance_m - z)
    phi = math.atan2(x, distance_m - z)
    return r, phi, -phi - theta


class UnicycleLaw:
    """The law of the module's docstring; its state is the leg it is on."""

    def __init__(self, settings: UnicycleSettings) -> None:
        self.settings = settings
        self.leg = "approach"
        self._J = unicycle_jacobian(settings.camera_offset_m)

    def _choose_leg(self, L: float, phi: float, psi: float, psi_max: float) -> None:
        st = self.settings
        need, bound = KAPPA * abs(phi), math.tan(psi_max)
        if self.leg == "final" and abs(phi) > 3.0 * st.phi_tol_rad:
            self.leg = "approach"
        if self.leg != "final" and abs(phi) < st.phi_tol_rad and abs(psi) < FINAL_PSI:
            self.leg = "final"
        if self.leg == "approach" and need > LEAVE * bound * abs(L):
            self.leg = "back off"
        if self.leg == "back off" and L > 0 and need <= ROOM * bound * L:
            self.leg = "approach"

    def __call__(self, features: Sequence[Feature]) -> CommandResult:
        """(v, ω) for the ``PlanarPose`` among ``features``; the point features' errors are
        the reported error e."""
        poses = [f for f in features if isinstance(f, PlanarPose)]
        if len(poses) != 1:
            raise TypeError("the unicycle law needs exactly one PlanarPose feature")
        st = self.settings
        offset = st.camera_offset_m
        goal = st.distance_m + offset  # the wheel axis's distance from T at the goal
        r, phi, psi = polar(poses[0].pose, st.distance_m, offset)
        # The camera, l ahead, sees T at a wider bearing than the axis does: bound the
        # axis's bearing so that the camera's stays within ψ_max.
        wider = offset * math.sin(st.psi_max_rad) / r
        psi_max = st.psi_max_rad - math.asin(max(-1.0, min(1.0, wider)))
        L = math.log(r / goal)
        self._choose_leg(L, phi, psi, psi_max)
        v_max = st.limits[1]
        if self.leg == "back off":
            psi_ref, v = -math.copysign(psi_max, phi), -v_max
        elif self.leg == "final" or L == 0.0:
            psi_ref, v = 0.0, st.gain * (r - goal)
        else:
            psi_ref = min(max(math.atan(KAPPA * phi / L), -psi_max), psi_max)
            # Turn to the bearing first: move only as the target's bearing nears its reference.
            aligned = max(0.0, 1.0 - abs(psi - psi_ref) / psi_max)
            v = st.gain * (r - goal) * aligned
        v = min(max(v, -v_max), v_max)
        w = PSI_GAIN * st.gain * (psi - psi_ref) + v * math.sin(psi) / r
        values = np.array([v, w])
        _, scale = saturate(self._J @ values, np.asarray(st.limits))
        values = values * scale if scale > 0 else np.zeros(2)
        points = [f for f in features if isinstance(f, PointFeatures)]
        e = np.concatenate([f.error() for f in points]) if points else np.zeros(0)
        return CommandResult(values, self._J @ values, e, st.gain, 1.0, scale, [self.leg])
