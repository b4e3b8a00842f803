"""What makes up one arm of a loaded robot: its joints, frames and collision capsules.

These are plain frozen dataclasses; the model layer (:mod:`lac_casadi.robots.model`)
checks them against the Pinocchio model.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ArmSpec", "Capsule", "Vec3"]

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Capsule:
    """A capsule fixed to a link: the set of points within ``radius`` of segment ``a``-``b``.

    Attributes:
        name: Unique capsule name (by default the link name).
        link: Name of the Pinocchio frame the capsule is attached to.
        a: First segment endpoint in the link frame [m].
        b: Second segment endpoint in the link frame [m]. ``a == b`` gives a sphere.
        radius: Capsule radius [m], > 0.
    """

    name: str
    link: str
    a: Vec3
    b: Vec3
    radius: float


@dataclass(frozen=True)
class ArmSpec:
    """One arm of a loaded robot model.

    Attributes:
        name: Arm name, for example ``"left"``.
        joints: The arm's joint names in chain order (base to flange).
        base_frame: Frame the arm is mounted by (its link 0).
        flange_frame: Frame whose pose the Cartesian task controls.
        capsules: Collision capsules on the arm's links.
    """

    name: str
    joints: tuple[str, ...]
    base_frame: str
    flange_frame: str
    capsules: tuple[Capsule, ...] = ()
