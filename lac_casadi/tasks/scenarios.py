"""Scenarios: a start configuration, a flange trajectory, gains, weights and a duration, in one TOML file.

The bundled ones live in ``scenarios/`` beside the package (``collision`` is
the default). A scenario file::

    [scenario]   name, description, duration [s], bar (true: the flanges hold the bar),
                 robot (optional: the robot it is written for)
    [initial]    <arm>_deg per arm: joint angles [deg] (or q_deg: all of them),
                 or from = "home": the robot spec's home configuration
    [trajectory] type = "min-jerk" with [[trajectory.waypoints]] t, <arm> per arm
                 (x, y, z [m], qw, qx, qy, qz), type = "relative" with waypoints
                 t, <arm> = [dx, dy, dz] [m]: world-frame offsets of each flange from
                 its start pose, orientation held (robot-agnostic), or type = "csv"
                 with file = "path"
    [controller] overrides of ControllerGains fields (optional)
    [weights]    overrides of Weights fields (optional)
    [planner]    lac_rate [Hz], horizon (optional)
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..control.impedance import ControllerGains
from ..errors import LacError, closest_names
from ..nlp import Weights
from ..paths import data_dir
from .trajectory import MAX_POSITION, PoseTrajectory, load_csv, min_jerk

__all__ = ["Scenario", "list_scenarios", "load_scenario", "load_weights", "scenario_dir"]


def scenario_dir() -> Path:
    """The folder of the bundled scenarios."""
    return data_dir("scenarios")


def list_scenarios() -> list[str]:
    """Names of the bundled scenarios."""
    return sorted(p.stem for p in scenario_dir().glob("*.toml"))


@dataclass(frozen=True)
class Scenario:
    """A loaded scenario."""

    name: str
    description: str
    duration: float  # [s]
    q_init: np.ndarray  # (nq,) [rad]
    trajectory: PoseTrajectory
    gains: ControllerGains
    weights: Weights
    lac_rate: float  # [Hz]
    horizon: int
    path: Path
    bar: bool = False  # both flanges hold the bar (grasp welds active)


def _override(cls, defaults, table: dict, where: str):
    names = {f.name for f in dataclasses.fields(cls)}
    for key in table:
        if key not in names:
            raise LacError(f"{where}: unknown key '{key}'; " + closest_names(key, sorted(names)))
    return dataclasses.replace(defaults, **table)


def _waypoints(path: Path, wps, arm_names: list[str], width: int, what: str) -> tuple[list[float], np.ndarray]:
    """``[[trajectory.waypoints]]`` as times and an (K, n_arms, width) array of finite numbers."""
    if not isinstance(wps, list) or not wps:
        raise LacError(f"{path}: 'trajectory.waypoints' must list at least one waypoint")
    times, rows = [], []
    for i, wp in enumerate(wps):
        try:
            t = float(wp["t"])
            arms = [np.asarray(wp[a], dtype=float) for a in arm_names]
        except (KeyError, TypeError, ValueError) as exc:
            raise LacError(f"{path}: waypoint {i + 1} needs t and {', '.join(arm_names)} ({what}): {exc}") from None
        if any(a.shape != (width,) for a in arms):
            raise LacError(f"{path}: waypoint {i + 1}: {', '.join(arm_names)} take {width} numbers ({what})")
        if not math.isfinite(t) or not all(np.all(np.isfinite(a)) for a in arms):
            raise LacError(f"{path}: waypoint {i + 1}: t and the values must be finite numbers")
        times.append(t)
        rows.append(arms)
    return times, np.array(rows)


def _robot_gains(robot) -> ControllerGains:
    """The controller gains a robot spec sets (its [gains] table), else the defaults."""
    if robot is None or not robot.default_gains:
        return ControllerGains()
    where = f"{robot.spec.path if robot.spec is not None else robot.name} [gains]"
    return _override(ControllerGains, ControllerGains(), robot.default_gains, where)


def _read_toml(path: Path, what: str) -> dict:
    """The parsed TOML file, or a LacError naming the file (missing, not text, or invalid TOML)."""
    if not path.is_file():
        raise LacError(f"{what} not found: {path}")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise LacError(f"{path}: not valid TOML ({exc})") from None


def load_weights(path: str | Path, base: Weights | None = None) -> Weights:
    """Objective weights from a TOML file: a ``[weights]`` table (or top-level keys) of :class:`Weights` fields.

    Keys not given keep their value in ``base`` (default: :class:`Weights`'s defaults).
    """
    path = Path(path)
    data = _read_toml(path, "weights file")
    table = data.get("weights", data)
    if not isinstance(table, dict):
        raise LacError(f"{path}: 'weights' must be a table")
    return _override(Weights, base or Weights(), table, f"{path} [weights]")


def load_scenario(name_or_path: str | Path = "collision", nq: int | None = None, robot=None) -> Scenario:
    """Load a bundled scenario by name, or a scenario TOML by path.

    Args:
        nq: Number of arm joints expected (default: the robot's, else 14).
        robot: The robot it runs on (default: the bundled dual iiwa 14 where
            one is needed); gives the arm names, the home configuration, the
            start flange poses of ``relative`` trajectories and the default gains.

    Raises:
        LacError: for an unknown name (listing the valid ones), a missing file,
            invalid TOML, a scenario written for another robot, or a missing or
            malformed value (naming file and key).
    """
    path = Path(name_or_path)
    if path.suffix != ".toml":
        valid = list_scenarios()
        if str(name_or_path) not in valid:
            raise LacError(
                f"unknown scenario '{name_or_path}'; "
                + closest_names(str(name_or_path), valid)
                + " Or give the path of a scenario .toml file"
            )
        path = scenario_dir() / f"{name_or_path}.toml"
    data = _read_toml(path, "scenario file")

    def table(key):
        value = data.get(key, {})
        if not isinstance(value, dict):
            raise LacError(f"{path}: '{key}' must be a table")
        return value

    sc, init, traj = table("scenario"), table("initial"), table("trajectory")
    needs_robot = robot is None and (init.get("from") == "home" or traj.get("type") == "relative")
    if needs_robot:
        from ..robots.model import load_robot

        robot = load_robot()
    if robot is not None:
        nq = robot.nq
    nq = 14 if nq is None else nq
    arm_names = [a.name for a in robot.arms] if robot is not None else ["left", "right"]
    written_for = sc.get("robot")
    if written_for is not None and robot is not None and written_for != robot.name:
        raise LacError(
            f"{path}: scenario written for robot '{written_for}', not '{robot.name}'; its joint angles and "
            "poses do not carry over. Use the robot-agnostic scenario 'generic' (or write one for this robot)"
        )
    duration = sc.get("duration")
    if not isinstance(duration, (int, float)) or not math.isfinite(duration) or duration <= 0:
        raise LacError(f"{path}: 'scenario.duration' must be a positive number of seconds, got {duration!r}")
    if init.get("from") is not None:
        if init["from"] != "home":
            raise LacError(f"{path}: 'initial.from' can only be \"home\", got {init['from']!r}")
        if robot is None or robot.home is None:
            raise LacError(f"{path}: 'initial.from = \"home\"' needs a robot spec with a [home] table")
        q = np.degrees(robot.home)
    elif "q_deg" in init:
        q = np.asarray(init["q_deg"], dtype=float)
    else:
        try:
            q = np.concatenate([np.asarray(init[f"{a}_deg"], dtype=float) for a in arm_names])
        except KeyError as exc:
            raise LacError(
                f"{path}: 'initial' needs {' and '.join(a + '_deg' for a in arm_names)} (or q_deg, or "
                f'from = "home"); {exc.args[0]} is missing'
            ) from None
        except (TypeError, ValueError):
            raise LacError(f"{path}: 'initial' angles must be lists of numbers [deg]") from None
    if q.shape != (nq,) or not np.all(np.isfinite(q)):
        raise LacError(f"{path}: the initial configuration has {q.size} finite angles, expected {nq}")
    if robot is not None:
        out = np.flatnonzero((np.radians(q) < robot.lower) | (np.radians(q) > robot.upper))
        if out.size:
            raise LacError(
                f"{path}: the initial configuration is outside the joint limits at "
                + ", ".join(f"{robot.joint_names[i]} = {q[i]:g} deg" for i in out[:4])
                + " (angles are in degrees)"
            )
    kind = traj.get("type")
    if kind == "csv":
        f = traj.get("file")
        if not isinstance(f, str):
            raise LacError(f"{path}: 'trajectory.file' must name the CSV file")
        trajectory = load_csv((path.parent / f) if not Path(f).is_absolute() else Path(f))
    elif kind == "relative":
        from ..control.impedance import ImpedanceController

        times, offs = _waypoints(path, traj.get("waypoints"), arm_names, 3, "dx, dy, dz [m]")
        p0, R0 = ImpedanceController(robot).flange_poses(np.radians(q))
        trajectory = min_jerk(times, p0 + offs, rotations=[R0] * len(times))
    elif kind == "min-jerk":
        times, poses = _waypoints(path, traj.get("waypoints"), arm_names, 7, "x, y, z, qw, qx, qy, qz")
        if np.abs(poses[..., :3]).max() > MAX_POSITION:
            k = int(np.argmax(np.abs(poses[..., :3]).max(axis=(1, 2))))
            raise LacError(
                f"{path}: waypoint {k + 1}: a position farther than {MAX_POSITION:g} m from the world origin; "
                "positions are in metres (millimetres given?)"
            )
        pos, quat = poses[..., :3], poses[..., 3:]
        trajectory = min_jerk(times, pos, quats=np.array(quat))
    else:
        raise LacError(f"{path}: 'trajectory.type' must be 'min-jerk', 'relative' or 'csv', got {kind!r}")
    planner = table("planner")
    return Scenario(
        name=str(sc.get("name", path.stem)),
        description=str(sc.get("description", "")),
        duration=float(duration),
        q_init=np.radians(q),
        trajectory=trajectory,
        gains=_override(ControllerGains, _robot_gains(robot), table("controller"), f"{path} [controller]"),
        weights=_override(Weights, Weights(), table("weights"), f"{path} [weights]"),
        lac_rate=float(planner.get("lac_rate", 100.0)),
        horizon=int(planner.get("horizon", 10)),
        path=path,
        bar=bool(sc.get("bar", False)),
    )
