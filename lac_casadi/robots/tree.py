"""The kinematic tree of a Pinocchio model: what kind each joint is, and which parts each arm moves.

With mounted arms (one instance of the model file per arm) every name of the
loaded model carries the arm's prefix ``<arm>_``; :func:`model_name` applies it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from ..errors import SpecError, closest_names

if TYPE_CHECKING:
    from .spec import RobotSpec

__all__ = [
    "SUPPORTED_JOINTS",
    "JointKind",
    "arm_joint_ids",
    "joint_ancestors",
    "joint_kind",
    "model_name",
    "subtree_links",
]


@dataclass(frozen=True)
class JointKind:
    """The motion of one 1-DoF joint: ``kind`` is ``"revolute"`` or ``"prismatic"``.

    ``axis`` is the unit axis in the joint frame.
    """

    kind: str
    axis: tuple[float, float, float]


_ALIGNED = {
    "JointModelRX": ("revolute", (1.0, 0.0, 0.0)),
    "JointModelRY": ("revolute", (0.0, 1.0, 0.0)),
    "JointModelRZ": ("revolute", (0.0, 0.0, 1.0)),
    "JointModelPX": ("prismatic", (1.0, 0.0, 0.0)),
    "JointModelPY": ("prismatic", (0.0, 1.0, 0.0)),
    "JointModelPZ": ("prismatic", (0.0, 0.0, 1.0)),
}
_UNALIGNED = {"JointModelRevoluteUnaligned": "revolute", "JointModelPrismaticUnaligned": "prismatic"}
SUPPORTED_JOINTS = "revolute (aligned or unaligned axis), prismatic (aligned or unaligned axis) and fixed joints"


def joint_kind(model: pin.Model, joint_id: int) -> JointKind:
    """Classify a Pinocchio joint as revolute or prismatic.

    Raises:
        SpecError: for any other joint type (continuous, spherical, free-flyer,
            planar, mimic, ...), naming the joint and its type.
    """
    jm = model.joints[joint_id]
    short = jm.shortname()
    if short in _ALIGNED:
        kind, axis = _ALIGNED[short]
        return JointKind(kind, axis)
    if short in _UNALIGNED:
        axis = np.asarray(jm.extract().axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        return JointKind(_UNALIGNED[short], tuple(float(a) for a in axis))
    raise SpecError(
        f"joint '{model.names[joint_id]}' has type {short}, which lac_casadi does not support as an "
        f"arm joint; supported are {SUPPORTED_JOINTS}. Make it one of these in the model file "
        "(a continuous joint can be given limits and become revolute), or leave it out of the arm "
        "spec so that it is held fixed"
    )


def model_name(spec: RobotSpec, arm: str, name: str) -> str:
    """The name of ``arm``'s joint, link or frame ``name`` in the loaded model (prefixed when mounted)."""
    return f"{arm}_{name}" if spec.mounted else name


def joint_ancestors(pin_model: pin.Model, joint_id: int) -> set[int]:
    """Pinocchio joint ids from ``joint_id`` up to (not including) the universe."""
    out = set()
    while joint_id > 0:
        out.add(joint_id)
        joint_id = pin_model.parents[joint_id]
    return out


def arm_joint_ids(pin_model: pin.Model, spec: RobotSpec) -> list[set[int]]:
    """For each arm of the spec, the Pinocchio ids of its joints.

    Raises:
        SpecError: for a joint the model does not have, with the closest names.
    """
    names = list(pin_model.names)[1:]
    out = []
    for a in spec.arms:
        ids = set()
        for j in a.joints:
            full = model_name(spec, a.name, j)
            if full not in names:
                raise SpecError(f"{spec.path}: arm '{a.name}': unknown joint '{j}'; " + closest_names(full, names))
            ids.add(pin_model.getJointId(full))
        out.append(ids)
    return out


def subtree_links(pin_model: pin.Model, arm_joint_ids: list[set[int]]) -> dict[str, int]:
    """BODY frame name -> arm index, for the links moved by that arm's joints."""
    out: dict[str, int] = {}
    for f in pin_model.frames:
        if f.type != pin.FrameType.BODY:
            continue
        anc = joint_ancestors(pin_model, f.parentJoint)
        for k, ids in enumerate(arm_joint_ids):
            if anc & ids:
                out.setdefault(f.name, k)
    return out
