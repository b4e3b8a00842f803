"""The bundled dual-arm description (``models/dual_iiwa14.toml``), parsed and checked.

:class:`DualArmDescription` is the single source of truth from which the
bundled URDF and MJCF are generated (:mod:`lac_casadi.robots.bundled`) and from
which the arm specs are derived.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import SpecError
from ..paths import data_dir
from ..toml_io import read_toml
from .arms import ArmSpec, Capsule, Vec3

__all__ = [
    "ArmDescription",
    "DualArmDescription",
    "LinkDescription",
    "Mount",
    "bundled_spec_path",
    "load_description",
]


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
        SpecError: if the package was installed without its ``models/`` folder.
    """
    path = data_dir("models") / "dual_iiwa14.toml"
    if not path.is_file():
        raise SpecError(
            f"bundled robot description not found at {path}; the package "
            "data is missing: reinstall lac_casadi (pip install --force-reinstall lac_casadi)"
        )
    return path


# --- TOML parsing ----------------------------------------------------------


class _Reader:
    """Typed access to a TOML table that names the file and key on error."""

    def __init__(self, path: Path, table: dict[str, Any], where: str):
        self.path, self.table, self.where = path, table, where

    def _err(self, key: str, msg: str) -> SpecError:
        loc = f"{self.where}.{key}" if self.where else key
        return SpecError(f"{self.path}: '{loc}' {msg}")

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


def _radians(values: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(math.radians(v) for v in values)


def _read_link(path: Path, raw: Any, i: int) -> LinkDescription:
    """``arm.links[i]``: a physical inertia and an optional capsule."""
    lr = _Reader(path, raw, f"arm.links[{i}]")
    name = lr.string("name")
    if name != f"link_{i}":
        raise SpecError(f"{path}: 'arm.links[{i}].name' must be 'link_{i}', got {name!r}")
    inertia = lr.vector("inertia", 3)
    a, b, r = None, None, None
    if "capsule" in raw:
        cap = lr.sub("capsule")
        a, b, r = cap.vector("a", 3), cap.vector("b", 3), cap.number("radius", positive=True)
    link = LinkDescription(
        name=name,
        mass=lr.number("mass", positive=True),
        com=lr.vector("com", 3),
        inertia=inertia,
        capsule_a=a,
        capsule_b=b,
        capsule_radius=r,
    )
    i1, i2, i3 = inertia
    if min(inertia) <= 0 or i1 + i2 < i3 or i2 + i3 < i1 or i1 + i3 < i2:
        raise SpecError(
            f"{path}: 'arm.links[{i}].inertia' {inertia} is not a physical inertia "
            "(moments must be positive and satisfy the triangle inequality)"
        )
    return link


def _read_limits(path: Path, arm: _Reader, n: int) -> dict[str, tuple[float, ...]]:
    """The joint limits and dynamics of ``[arm]`` in SI units, checked."""
    lower, upper = _radians(arm.vector("lower_deg", n)), _radians(arm.vector("upper_deg", n))
    for i, (lo, hi) in enumerate(zip(lower, upper)):
        if not lo < hi:
            raise SpecError(
                f"{path}: joint {i + 1} has lower limit {math.degrees(lo)} deg >= upper "
                f"limit {math.degrees(hi)} deg; swap or correct them"
            )
    out = {
        "lower": lower,
        "upper": upper,
        "velocity": _radians(arm.vector("velocity_deg_s", n)),
        "effort": arm.vector("effort_nm", n),
        "damping": arm.vector("damping", n),
        "armature": arm.vector("armature", n),
    }
    for key, name in (("velocity_deg_s", "velocity"), ("effort_nm", "effort")):
        if any(v <= 0 for v in out[name]):
            raise SpecError(f"{path}: every entry of 'arm.{key}' must be positive, got {out[name]}")
    return out


def _read_arm(path: Path, arm: _Reader) -> ArmDescription:
    """The ``[arm]`` table: joint origins, limits, dynamics and one entry per link."""
    n = len(arm.get("joint_xyz")) if isinstance(arm.get("joint_xyz"), list) else 0
    if n < 1:
        raise SpecError(f"{path}: 'arm.joint_xyz' must list one origin per joint")
    joint_xyz = arm.vectors("joint_xyz", n, 3)
    joint_rpy = tuple(_radians(rpy) for rpy in arm.vectors("joint_rpy_deg", n, 3))
    limits = _read_limits(path, arm, n)
    raw_links = arm.get("links")
    if not isinstance(raw_links, list) or len(raw_links) != n + 1:
        raise SpecError(
            f"{path}: 'arm.links' must have {n + 1} entries (link_0 .. link_{n}), "
            f"got {len(raw_links) if isinstance(raw_links, list) else raw_links!r}"
        )
    links = tuple(_read_link(path, raw, i) for i, raw in enumerate(raw_links))
    return ArmDescription(
        model=arm.string("model", ""),
        joint_xyz=joint_xyz,
        joint_rpy=joint_rpy,
        flange_xyz=arm.vector("flange_xyz", 3),
        links=links,
        **limits,
    )


def _read_mounts(path: Path, top: _Reader, n: int) -> tuple[Mount, ...]:
    """The two ``[[mounts]]``: where each arm's link_0 sits, and its home pose."""
    raw_mounts = top.get("mounts")
    if not isinstance(raw_mounts, list) or len(raw_mounts) != 2:
        raise SpecError(f"{path}: 'mounts' must list exactly two arms, got {raw_mounts!r}")
    mounts = []
    for i, raw in enumerate(raw_mounts):
        mr = _Reader(path, raw, f"mounts[{i}]")
        mounts.append(
            Mount(
                arm=mr.string("arm"),
                xyz=mr.vector("xyz", 3),
                rpy=_radians(mr.vector("rpy_deg", 3)),
                home_deg=mr.vector("home_deg", n) if "home_deg" in raw else None,
            )
        )
    if mounts[0].arm == mounts[1].arm:
        raise SpecError(f"{path}: the two mounts must name different arms, both are {mounts[0].arm!r}")
    return tuple(mounts)


def _read_exclude(path: Path, top: _Reader) -> tuple[tuple[str, str], ...]:
    exclude_raw = top.sub("collision").get("exclude", [])
    if not isinstance(exclude_raw, list) or not all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(s, str) for s in p) for p in exclude_raw
    ):
        raise SpecError(
            f"{path}: 'collision.exclude' must be a list of [capsule, capsule] name pairs, got {exclude_raw!r}"
        )
    return tuple((p[0], p[1]) for p in exclude_raw)


def load_description(path: str | os.PathLike[str] | None = None) -> DualArmDescription:
    """Parse a dual-arm description TOML (by default the bundled dual iiwa 14).

    Args:
        path: The TOML file; ``None`` for ``models/dual_iiwa14.toml``.

    Returns:
        The parsed, validated description.

    Raises:
        SpecError: if the file is missing, is not valid TOML, or a value is
            missing or has the wrong type or size. The message names the file
            and the key.
    """
    path = Path(path) if path is not None else bundled_spec_path()
    data = read_toml(path, "robot description file")
    top = _Reader(path, data, "")
    robot = top.sub("robot")
    arm = _read_arm(path, top.sub("arm"))
    mounts = _read_mounts(path, top, arm.n_joints)
    torso, bar = top.sub("torso"), top.sub("bar")
    exclude = _read_exclude(path, top)
    return DualArmDescription(
        path=path,
        name=robot.string("name"),
        urdf=path.parent / robot.string("urdf"),
        mjcf=path.parent / robot.string("mjcf"),
        spec=(path.parent / robot.string("spec")) if "spec" in data.get("robot", {}) else None,
        arm=arm,
        mounts=mounts,
        torso_size=torso.vector("size", 3),
        torso_position=torso.vector("position", 3),
        bar_size=bar.vector("size", 3),
        bar_mass=bar.number("mass", positive=True),
        bar_position=bar.vector("position", 3),
        bar_grasp_offset=bar.number("grasp_offset"),
        exclude=exclude,
    )
