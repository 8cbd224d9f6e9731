"""The simulated arm's joints as its URDF gives them, read without pybullet (which prints a
banner on import, into the output of every command that would import it): the names and
the position and velocity limits of the Panda's seven revolute joints
(pybullet_data's ``franka_panda/panda.urdf``)."""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import pybullet_data

URDF = "franka_panda/panda.urdf"
ARM_JOINTS = 7


@dataclass(frozen=True)
class JointLimits:
    """Position limits ``lower``, ``upper`` (7,) rad and velocity limits ``velocity`` (7,)
    rad/s, as the URDF gives them."""

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray


def urdf_path() -> str:
    return f"{pybullet_data.getDataPath()}/{URDF}"


@functools.cache
def arm_joints() -> tuple[tuple[str, ...], JointLimits]:
    """The names and limits of the arm's joints: its first ``ARM_JOINTS`` revolute joints, in
    the URDF's order (which is pybullet's joint order)."""
    joints = [
        j for j in ET.parse(urdf_path()).getroot().iter("joint") if j.get("type") == "revolute"
    ][:ARM_JOINTS]
    limits = [j.find("limit") for j in joints]
    if len(joints) != ARM_JOINTS or any(lim is None for lim in limits):
        raise RuntimeError(f"{urdf_path()}: expected {ARM_JOINTS} revolute joints with limits")

    def column(name: str) -> np.ndarray:
        return np.array([float(lim.get(name, "nan")) for lim in limits if lim is not None])

    names = tuple(str(j.get("name")) for j in joints)
    return names, JointLimits(column("lower"), column("upper"), column("velocity"))


def limit_margin(joints: np.ndarray) -> float:
    """How close (rad) joint positions (N, 7) came to the limits: the least distance of any
    joint, at any of the N, to its lower or upper limit (negative: past it)."""
    q, lim = np.atleast_2d(np.asarray(joints, dtype=np.float64)), arm_joints()[1]
    if q.shape[1:] != (ARM_JOINTS,):
        raise ValueError(f"joint positions must be (N, {ARM_JOINTS}), got {q.shape}")
    return float(np.min(np.minimum(q - lim.lower, lim.upper - q)))
