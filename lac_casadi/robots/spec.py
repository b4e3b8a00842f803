"""Robot spec files (``specs/*.toml``): which model file, which arms, capsules, dynamics and home.

A robot spec names a model file (URDF or MJCF, a path relative to the spec or a
``package://`` URI resolved against example-robot-data and the spec's
``package_dirs``), each arm's joints, base and flange frames, the collision
capsules (explicit, or ``auto``: fitted from the links' collision geometry),
excluded pairs, the joint dynamics the URDF cannot carry (armature, damping,
effort), the home configuration and default controller gains. Two single-arm
models placed side by side are one model file with a ``mount`` per arm: the
file is instantiated once per arm, its names prefixed with ``<arm>_``.

:func:`read_robot_spec` only parses and checks the file; nothing is loaded.

The arm specs (:class:`ArmSpec`, :class:`Capsule`), the bundled description
(:func:`load_description`) and the rotation helpers were defined here before;
they are re-exported so that their old import path keeps working.
"""

from __future__ import annotations

import importlib.metadata as md
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SpecError, closest_names
from ..geometry import matrix_to_quat, rpy_to_matrix
from ..toml_io import is_toml_table, read_toml
from .arms import ArmSpec, Capsule
from .description import DualArmDescription, bundled_spec_path, load_description

__all__ = [
    "SPEC_KEYS",
    "ArmEntry",
    "ArmSpec",
    "Capsule",
    "DualArmDescription",
    "RobotSpec",
    "bundled_spec_path",
    "example_robot_data_dir",
    "is_robot_spec",
    "load_description",
    "matrix_to_quat",
    "read_robot_spec",
    "resolve_uri",
    "rpy_to_matrix",
]

# The tables a robot spec may have; any other is a typo.
SPEC_KEYS = {"robot", "arms", "capsules", "collision", "dynamics", "home", "gains", "reference"}


@dataclass(frozen=True)
class ArmEntry:
    """One ``[[arms]]`` table of a spec, names as written (not yet prefixed)."""

    name: str
    joints: tuple[str, ...]
    base_frame: str
    flange_frame: str
    mount: tuple[tuple[float, ...], tuple[float, ...]] | None  # (xyz [m], rpy [rad]) or None


@dataclass(frozen=True)
class RobotSpec:
    """A parsed robot spec file."""

    path: Path
    name: str
    model: Path
    package_dirs: tuple[Path, ...]
    arms: tuple[ArmEntry, ...]
    capsule_mode: str  # "auto" or "explicit"
    explicit: tuple[Capsule, ...]
    explicit_arms: tuple[str | None, ...]  # the arm each explicit capsule belongs to (None: found from its link)
    skip_links: tuple[str, ...]
    min_radius: float  # [m]
    exclude: tuple[tuple[str, str], ...]
    armature: dict[str, float]  # joint -> reflected rotor inertia [kg m^2]
    damping: dict[str, float]  # joint -> viscous damping [N m s/rad]
    effort: dict[str, float]  # joint -> torque limit [N m] replacing the model file's (empty: keep them)
    home: dict[str, np.ndarray]  # arm name -> angles [rad]
    gains: dict[str, Any]
    reference: dict[str, float]  # non-arm joint name -> value
    mjcf: Path | None = None  # an existing MuJoCo scene to simulate instead of a built one

    @property
    def mounted(self) -> bool:
        """True when each arm is its own instance of the model file (names prefixed ``<arm>_``)."""
        return self.arms[0].mount is not None


def is_robot_spec(path: str | os.PathLike[str]) -> bool:
    """True when ``path`` is a robot spec (it has a ``[robot]`` table with a ``model``), not a description."""
    return is_toml_table(path, "robot", "model")


def example_robot_data_dir() -> Path | None:
    """The folder that holds ``example-robot-data/robots`` (for ``package://`` URIs), if installed."""
    try:
        share = Path(md.distribution("example-robot-data").locate_file("cmeel.prefix/share"))
    except md.PackageNotFoundError:
        return None
    return share if (share / "example-robot-data").is_dir() else None


def resolve_uri(uri: str, base: Path, package_dirs: Iterable[str | os.PathLike[str]]) -> Path:
    """A ``package://pkg/rest``, ``file://`` or relative path as an existing file path.

    Raises:
        SpecError: naming the URI and the folders searched.
    """
    if uri.startswith("package://"):
        rest = uri[len("package://") :]
        dirs = [Path(d) for d in package_dirs]
        for d in dirs:
            if (d / rest).is_file():
                return (d / rest).resolve()
        raise SpecError(
            f"cannot resolve {uri}: not found under the package folders "
            + (", ".join(map(str, dirs)) or "(none)")
            + "; add its folder to [robot] package_dirs"
        )
    if uri.startswith("file://"):
        uri = uri[len("file://") :]
    p = Path(uri)
    p = p if p.is_absolute() else (base / p)
    if not p.is_file():
        raise SpecError(f"file not found: {p}")
    return p.resolve()


class _Table:
    """Typed access to one table of a spec; every error names the file and the key."""

    def __init__(self, path: Path, table: Any, where: str):
        self.path, self.where = path, where
        if not isinstance(table, dict):
            raise SpecError(f"{path}: '{where}' must be a table")
        self.t = table

    def err(self, key: str, msg: str) -> SpecError:
        return SpecError(f"{self.path}: {self.where}.{key}: {msg}")

    def get(self, key: str, default: Any = ...) -> Any:
        if key not in self.t:
            if default is ...:
                raise SpecError(f"{self.path}: {self.where} needs '{key}'")
            return default
        return self.t[key]

    def string(self, key: str, default: Any = ...) -> Any:
        v = self.get(key, default)
        if v is not default and not isinstance(v, str):
            raise self.err(key, f"must be a string, got {v!r}")
        return v

    def strings(self, key: str, default: Any = ...) -> Any:
        v = self.get(key, default)
        if v is default:
            return v
        if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
            raise self.err(key, f"must be a list of strings, got {v!r}")
        return tuple(v)

    def vector(self, key: str, n: int | None = None, default: Any = ...) -> Any:
        v = self.get(key, default)
        if v is default:
            return v
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise self.err(key, f"must be a list of numbers, got {v!r}") from None
        if arr.ndim != 1 or (n is not None and arr.size != n) or not np.all(np.isfinite(arr)):
            raise self.err(key, f"must be {n or 'a list of'} finite numbers, got {v!r}")
        return tuple(float(x) for x in arr)

    def number(self, key: str, default: Any = ..., minimum: float | None = None) -> Any:
        v = self.get(key, default)
        if v is default:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.err(key, f"must be a finite number, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.err(key, f"must be >= {minimum}, got {v!r}")
        return float(v)


def _read_arms(path: Path, data: dict[str, Any]) -> tuple[ArmEntry, ...]:
    """The ``[[arms]]`` tables: all mounted or none, unique names, no joint in two arms."""
    arms_raw = data.get("arms")
    if not isinstance(arms_raw, list) or not arms_raw:
        raise SpecError(f"{path}: give one [[arms]] table per arm (name, joints, base_frame, flange_frame)")
    arms = []
    for i, raw in enumerate(arms_raw):
        t = _Table(path, raw, f"arms[{i}]")
        mount = None
        if "mount" in t.t:
            m = _Table(path, t.t["mount"], f"arms[{i}].mount")
            mount = (m.vector("xyz", 3, (0.0, 0.0, 0.0)), m.vector("rpy", 3, (0.0, 0.0, 0.0)))
        joints = t.strings("joints")
        if not joints:
            raise t.err("joints", "must list the arm's joints, base to flange")
        arms.append(ArmEntry(t.string("name"), joints, t.string("base_frame"), t.string("flange_frame"), mount))
    if len({a.mount is None for a in arms}) > 1:
        raise SpecError(f"{path}: give a mount to every arm (one model per arm) or to none (one model for all)")
    names = [a.name for a in arms]
    if len(set(names)) != len(names):
        raise SpecError(f"{path}: arm names must be unique, got {names}")
    return tuple(arms)


def _read_explicit(caps: _Table, arms: tuple[ArmEntry, ...]) -> tuple[list[Capsule], list[str | None]]:
    """``[[capsules.explicit]]``: the capsules and the arm each names (None: found from its link)."""
    explicit, explicit_arms = [], []
    for i, raw in enumerate(caps.get("explicit", [])):
        c = _Table(caps.path, raw, f"capsules.explicit[{i}]")
        link = c.string("link")
        arm_name = c.string("arm", None)
        if arm_name is not None and arm_name not in [a.name for a in arms]:
            raise c.err("arm", f"unknown arm {arm_name!r}; valid arms are: {', '.join(a.name for a in arms)}")
        explicit_arms.append(arm_name)
        radius = c.number("radius", minimum=0.0)
        if radius <= 0:
            raise c.err("radius", "must be > 0 [m]")
        explicit.append(Capsule(c.string("name", link), link, c.vector("a", 3), c.vector("b", 3), radius))
    return explicit, explicit_arms


def _read_exclude(path: Path, data: dict[str, Any]) -> tuple[tuple[str, str], ...]:
    coll = _Table(path, data.get("collision", {}), "collision")
    exclude = []
    for pair in coll.get("exclude", []):
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(s, str) for s in pair)):
            raise coll.err("exclude", f"each entry must be two capsule names, got {pair!r}")
        exclude.append((pair[0], pair[1]))
    return tuple(exclude)


def _per_arm(tbl: _Table, key: str, joints: list[str], n_total: int, k: int, arms: tuple[ArmEntry, ...]) -> dict:
    """One arm's values of a [dynamics] entry: a number for every joint, a list for one arm
    (applied to each), or a list for all joints in arm order."""
    v = tbl.get(key, 0.0)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return dict.fromkeys(joints, tbl.number(key, 0.0, minimum=0.0))
    vals = tbl.vector(key)
    if min(vals, default=0.0) < 0:
        raise tbl.err(key, "must be >= 0")
    if len(vals) == len(joints) and all(len(a.joints) == len(joints) for a in arms):
        return dict(zip(joints, vals))
    if len(vals) == n_total:
        start = sum(len(a.joints) for a in arms[:k])
        return dict(zip(joints, vals[start : start + len(joints)]))
    raise tbl.err(key, f"give a number, one value per joint of an arm, or {n_total} values; got {len(vals)}")


def _read_dynamics(path: Path, data: dict[str, Any], arms: tuple[ArmEntry, ...]) -> tuple[dict, dict, dict]:
    """``[dynamics]``: (armature, damping, effort), each keyed by the joint's name in the loaded model."""
    all_joints = [j for a in arms for j in a.joints]
    shared = sorted({j for j in all_joints if all_joints.count(j) > 1})
    if shared and arms[0].mount is None:
        raise SpecError(f"{path}: arms share joints {shared}; each joint belongs to one arm")
    dyn = _Table(path, data.get("dynamics", {}), "dynamics")
    armature, damping, effort = {}, {}, {}
    n_total = len(all_joints)
    for k, a in enumerate(arms):
        full = [f"{a.name}_{j}" for j in a.joints] if arms[0].mount else list(a.joints)
        for key, out in (("armature", armature), ("damping", damping)):
            out.update(_per_arm(dyn, key, full, n_total, k, arms))
        if "effort" in dyn.t:
            effort.update(_per_arm(dyn, "effort", full, n_total, k, arms))
    return armature, damping, effort


def _read_home(path: Path, data: dict[str, Any], arms: tuple[ArmEntry, ...]) -> dict[str, np.ndarray]:
    home_t = _Table(path, data.get("home", {}), "home")
    home = {}
    for a in arms:
        deg = home_t.vector(f"{a.name}_deg", len(a.joints), None)
        if deg is not None:
            home[a.name] = np.radians(deg)
    return home


def _model_paths(path: Path, robot: _Table) -> tuple[list[Path], Path, str | None]:
    """(package folders, the model file, the ``mjcf`` entry as written) of ``[robot]``."""
    base = path.parent
    pkg = [base / d for d in robot.strings("package_dirs", ())]
    erd = example_robot_data_dir()
    if erd is not None:
        pkg.append(erd)
    return pkg, resolve_uri(robot.string("model"), base, pkg), robot.string("mjcf", None)


def read_robot_spec(path: str | os.PathLike[str]) -> RobotSpec:
    """Parse and check a robot spec file (nothing is loaded yet).

    Raises:
        SpecError: a missing file, malformed TOML (with its line), unknown keys, or bad values, naming the key.
    """
    path = Path(path).resolve()
    data = read_toml(path, "robot spec")
    for key in data:
        if key not in SPEC_KEYS:
            raise SpecError(f"{path}: unknown table '{key}'; " + closest_names(key, sorted(SPEC_KEYS)))
    robot = _Table(path, data.get("robot", {}), "robot")
    pkg, model, mjcf = _model_paths(path, robot)
    arms = _read_arms(path, data)
    caps = _Table(path, data.get("capsules", {}), "capsules")
    mode = caps.string("mode", "auto")
    if mode not in ("auto", "explicit"):
        raise caps.err("mode", f"must be 'auto' or 'explicit', got {mode!r}")
    explicit, explicit_arms = _read_explicit(caps, arms)
    exclude = _read_exclude(path, data)
    armature, damping, effort = _read_dynamics(path, data, arms)
    home = _read_home(path, data, arms)
    gains = dict(_Table(path, data.get("gains", {}), "gains").t)
    reference = _Table(path, data.get("reference", {}), "reference")
    return RobotSpec(
        path=path,
        name=robot.string("name", path.stem),
        model=model,
        package_dirs=tuple(pkg),
        arms=arms,
        capsule_mode=mode,
        explicit=tuple(explicit),
        explicit_arms=tuple(explicit_arms),
        skip_links=caps.strings("skip", ()),
        min_radius=caps.number("min_radius", 0.005, minimum=0.0),
        exclude=exclude,
        armature=armature,
        damping=damping,
        effort=effort,
        home=home,
        gains=gains,
        reference={k: reference.number(k) for k in reference.t},
        mjcf=resolve_uri(mjcf, path.parent, pkg) if mjcf else None,
    )
