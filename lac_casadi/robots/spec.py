"""Robot specifications: what the arms are, and the bundled dual iiwa 14 description.

Two kinds of data live here, both plain frozen dataclasses:

* :class:`ArmSpec` and :class:`Capsule` say which joints, frames and collision
  capsules make up one arm of any loaded model. The model layer
  (:mod:`lac_casadi.robots.model`) checks them against the Pinocchio model.
* :class:`DualArmDescription` is the parsed ``models/dual_iiwa14.toml``: the
  single source of truth from which the bundled URDF and MJCF are generated
  (:mod:`lac_casadi.robots.bundled`) and from which the arm specs are derived.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import LacError
from ..paths import data_dir

__all__ = [
    "ArmSpec",
    "Capsule",
    "DualArmDescription",
    "bundled_spec_path",
    "load_description",
]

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


@dataclass(frozen=True)
class LinkDescription:
    """Inertial data and capsule of one link of the generated arm (link frame)."""

    name: str
    mass: float  # [kg]
    com: Vec3  # [m]
    inertia: Vec3  # principal moments about the CoM, link-frame axes [kg*m^2]
    capsule_a: Vec3 | None  # [m]
    capsule_b: Vec3 | None  # [m]
    capsule_radius: float | None  # [m]


@dataclass(frozen=True)
class ArmDescription:
    """The kinematic and dynamic description shared by both generated arms."""

    model: str
    joint_xyz: tuple[Vec3, ...]  # joint origin in the parent link frame [m]
    joint_rpy: tuple[Vec3, ...]  # URDF roll-pitch-yaw of the joint origin [rad]
    flange_xyz: Vec3  # [m]
    lower: tuple[float, ...]  # [rad]
    upper: tuple[float, ...]  # [rad]
    velocity: tuple[float, ...]  # [rad/s]
    effort: tuple[float, ...]  # [N*m]
    damping: tuple[float, ...]  # [N*m*s/rad]
    armature: tuple[float, ...]  # [kg*m^2]
    links: tuple[LinkDescription, ...]  # link_0 .. link_n

    @property
    def n_joints(self) -> int:
        """Number of joints of one arm."""
        return len(self.joint_xyz)


@dataclass(frozen=True)
class Mount:
    """Pose of an arm's link_0 in the torso (world) frame."""

    arm: str
    xyz: Vec3  # [m]
    rpy: Vec3  # [rad]
    home_deg: tuple[float, ...] | None = None  # the arm's home configuration [deg]


@dataclass(frozen=True)
class DualArmDescription:
    """The parsed bundled robot description (``models/dual_iiwa14.toml``)."""

    path: Path
    name: str
    urdf: Path
    mjcf: Path
    arm: ArmDescription
    mounts: tuple[Mount, ...]
    torso_size: Vec3  # [m]
    torso_position: Vec3  # [m]
    bar_size: Vec3  # [m]
    bar_mass: float  # [kg]
    bar_position: Vec3  # [m]
    bar_grasp_offset: float  # [m]
    exclude: tuple[tuple[str, str], ...]
    spec: Path | None = None  # the robot spec build-model writes (None: none)

    def joint_name(self, arm: str, i: int) -> str:
        """Name of joint ``i`` (1-based) of ``arm``."""
        return f"{arm}_joint_{i}"

    def link_name(self, arm: str, i: int) -> str:
        """Name of link ``i`` (0-based, link_0 is the base) of ``arm``."""
        return f"{arm}_link_{i}"

    def flange_name(self, arm: str) -> str:
        """Name of the flange frame of ``arm``."""
        return f"{arm}_flange"

    def arm_specs(self) -> tuple[ArmSpec, ...]:
        """The :class:`ArmSpec` of each arm, in mount order (left first)."""
        specs = []
        for mount in self.mounts:
            caps = tuple(
                Capsule(
                    name=self.link_name(mount.arm, i),
                    link=self.link_name(mount.arm, i),
                    a=link.capsule_a,
                    b=link.capsule_b,
                    radius=link.capsule_radius,
                )
                for i, link in enumerate(self.arm.links)
                if link.capsule_radius is not None
            )
            specs.append(
                ArmSpec(
                    name=mount.arm,
                    joints=tuple(self.joint_name(mount.arm, i + 1) for i in range(self.arm.n_joints)),
                    base_frame=self.link_name(mount.arm, 0),
                    flange_frame=self.flange_name(mount.arm),
                    capsules=caps,
                )
            )
        return tuple(specs)


def bundled_spec_path() -> Path:
    """Path of the bundled ``models/dual_iiwa14.toml``.

    Raises:
        LacError: if the package was installed without its ``models/`` folder.
    """
    path = data_dir("models") / "dual_iiwa14.toml"
    if not path.is_file():
        raise LacError(
            f"bundled robot description not found at {path}; the package "
            "data is missing: reinstall lac_casadi (pip install --force-reinstall lac_casadi)"
        )
    return path


# --- TOML parsing ----------------------------------------------------------


class _Reader:
    """Typed access to a TOML table that names the file and key on error."""

    def __init__(self, path: Path, table: dict[str, Any], where: str):
        self.path, self.table, self.where = path, table, where

    def _err(self, key: str, msg: str) -> LacError:
        loc = f"{self.where}.{key}" if self.where else key
        return LacError(f"{self.path}: '{loc}' {msg}")

    def get(self, key: str, default: Any = ...) -> Any:
        if key not in self.table:
            if default is ...:
                raise self._err(key, "is missing; add it to the file")
            return default
        return self.table[key]

    def sub(self, key: str) -> _Reader:
        value = self.get(key)
        if not isinstance(value, dict):
            raise self._err(key, f"must be a table, got {type(value).__name__}")
        return _Reader(self.path, value, f"{self.where}.{key}" if self.where else key)

    def string(self, key: str, default: Any = ...) -> str:
        value = self.get(key, default)
        if not isinstance(value, str):
            raise self._err(key, f"must be a string, got {value!r}")
        return value

    def number(self, key: str, default: Any = ..., positive: bool = False) -> float:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self._err(key, f"must be a number, got {value!r}")
        if not math.isfinite(value) or (positive and value <= 0):
            raise self._err(key, f"must be a finite{' positive' if positive else ''} number, got {value!r}")
        return float(value)

    def vector(self, key: str, n: int | None = None, value: Any = ..., default: Any = ...) -> tuple[float, ...]:
        if value is ...:
            value = self.get(key, default)
        if not isinstance(value, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value
        ):
            raise self._err(key, f"must be a list of finite numbers, got {value!r}")
        if n is not None and len(value) != n:
            raise self._err(key, f"must have {n} entries, got {len(value)}")
        return tuple(float(v) for v in value)

    def vectors(self, key: str, count: int, n: int) -> tuple[tuple[float, ...], ...]:
        value = self.get(key)
        if not isinstance(value, list) or len(value) != count:
            raise self._err(key, f"must be a list of {count} vectors of {n} numbers")
        return tuple(self.vector(f"{key}[{i}]", n, value=v) for i, v in enumerate(value))


def load_description(path: str | Path | None = None) -> DualArmDescription:
    """Parse a dual-arm description TOML (by default the bundled dual iiwa 14).

    Args:
        path: The TOML file; ``None`` for ``models/dual_iiwa14.toml``.

    Returns:
        The parsed, validated description.

    Raises:
        LacError: if the file is missing, is not valid TOML, or a value is
            missing or has the wrong type or size. The message names the file
            and the key.
    """
    path = Path(path) if path is not None else bundled_spec_path()
    if not path.is_file():
        raise LacError(f"robot description file not found: {path}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise LacError(f"{path}: not valid TOML ({exc}); fix the syntax at the position shown") from exc
    top = _Reader(path, data, "")
    robot = top.sub("robot")
    arm = top.sub("arm")

    n = len(arm.get("joint_xyz")) if isinstance(arm.get("joint_xyz"), list) else 0
    if n < 1:
        raise LacError(f"{path}: 'arm.joint_xyz' must list one origin per joint")
    joint_xyz = arm.vectors("joint_xyz", n, 3)
    joint_rpy = tuple(tuple(math.radians(v) for v in rpy) for rpy in arm.vectors("joint_rpy_deg", n, 3))
    lower = tuple(math.radians(v) for v in arm.vector("lower_deg", n))
    upper = tuple(math.radians(v) for v in arm.vector("upper_deg", n))
    for i, (lo, hi) in enumerate(zip(lower, upper)):
        if not lo < hi:
            raise LacError(
                f"{path}: joint {i + 1} has lower limit {math.degrees(lo)} deg >= upper "
                f"limit {math.degrees(hi)} deg; swap or correct them"
            )
    velocity = tuple(math.radians(v) for v in arm.vector("velocity_deg_s", n))
    effort = arm.vector("effort_nm", n)
    damping = arm.vector("damping", n)
    armature = arm.vector("armature", n)
    for key, values in (("velocity_deg_s", velocity), ("effort_nm", effort)):
        if any(v <= 0 for v in values):
            raise LacError(f"{path}: every entry of 'arm.{key}' must be positive, got {values}")

    raw_links = arm.get("links")
    if not isinstance(raw_links, list) or len(raw_links) != n + 1:
        raise LacError(
            f"{path}: 'arm.links' must have {n + 1} entries (link_0 .. link_{n}), "
            f"got {len(raw_links) if isinstance(raw_links, list) else raw_links!r}"
        )
    links = []
    for i, raw in enumerate(raw_links):
        lr = _Reader(path, raw, f"arm.links[{i}]")
        name = lr.string("name")
        if name != f"link_{i}":
            raise LacError(f"{path}: 'arm.links[{i}].name' must be 'link_{i}', got {name!r}")
        inertia = lr.vector("inertia", 3)
        a, b, r = None, None, None
        if "capsule" in raw:
            cap = lr.sub("capsule")
            a, b, r = cap.vector("a", 3), cap.vector("b", 3), cap.number("radius", positive=True)
        links.append(
            LinkDescription(
                name=name,
                mass=lr.number("mass", positive=True),
                com=lr.vector("com", 3),
                inertia=inertia,
                capsule_a=a,
                capsule_b=b,
                capsule_radius=r,
            )
        )
        i1, i2, i3 = inertia
        if min(inertia) <= 0 or i1 + i2 < i3 or i2 + i3 < i1 or i1 + i3 < i2:
            raise LacError(
                f"{path}: 'arm.links[{i}].inertia' {inertia} is not a physical inertia "
                "(moments must be positive and satisfy the triangle inequality)"
            )

    arm_desc = ArmDescription(
        model=arm.string("model", ""),
        joint_xyz=joint_xyz,
        joint_rpy=joint_rpy,
        flange_xyz=arm.vector("flange_xyz", 3),
        lower=lower,
        upper=upper,
        velocity=velocity,
        effort=effort,
        damping=damping,
        armature=armature,
        links=tuple(links),
    )

    raw_mounts = top.get("mounts")
    if not isinstance(raw_mounts, list) or len(raw_mounts) != 2:
        raise LacError(f"{path}: 'mounts' must list exactly two arms, got {raw_mounts!r}")
    mounts = []
    for i, raw in enumerate(raw_mounts):
        mr = _Reader(path, raw, f"mounts[{i}]")
        mounts.append(
            Mount(
                arm=mr.string("arm"),
                xyz=mr.vector("xyz", 3),
                rpy=tuple(math.radians(v) for v in mr.vector("rpy_deg", 3)),
                home_deg=mr.vector("home_deg", n) if "home_deg" in raw else None,
            )
        )
    if mounts[0].arm == mounts[1].arm:
        raise LacError(f"{path}: the two mounts must name different arms, both are {mounts[0].arm!r}")

    torso, bar = top.sub("torso"), top.sub("bar")
    exclude_raw = top.sub("collision").get("exclude", [])
    if not isinstance(exclude_raw, list) or not all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(s, str) for s in p) for p in exclude_raw
    ):
        raise LacError(
            f"{path}: 'collision.exclude' must be a list of [capsule, capsule] name pairs, got {exclude_raw!r}"
        )
    return DualArmDescription(
        path=path,
        name=robot.string("name"),
        urdf=path.parent / robot.string("urdf"),
        mjcf=path.parent / robot.string("mjcf"),
        spec=(path.parent / robot.string("spec")) if "spec" in data.get("robot", {}) else None,
        arm=arm_desc,
        mounts=tuple(mounts),
        torso_size=torso.vector("size", 3),
        torso_position=torso.vector("position", 3),
        bar_size=bar.vector("size", 3),
        bar_mass=bar.number("mass", positive=True),
        bar_position=bar.vector("position", 3),
        bar_grasp_offset=bar.number("grasp_offset"),
        exclude=tuple((p[0], p[1]) for p in exclude_raw),
    )


# --- small rotation helpers shared by the file writers and the tests -------


def rpy_to_matrix(rpy: Vec3) -> np.ndarray:
    """URDF roll-pitch-yaw [rad] to a rotation matrix, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion (w, x, y, z) with w >= 0."""
    m = np.asarray(rot, dtype=float)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q
