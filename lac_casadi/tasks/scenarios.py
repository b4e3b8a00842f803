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
    [controller] overrides of ControllerGains fields (optional), e.g. projector,
                 k_null, and the task-decoupling weights feedforward (of dq_d in
                 eq. 4), bias_compensation (F -= c Lambda Jdot dq) and
                 damping_compensation (tau += c b dq), each in [0, 1] by intent
    [weights]    overrides of Weights fields (optional)
    [planner]    lac_rate [Hz], horizon (optional)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from ..control.impedance import ControllerGains
from ..errors import InputError, LacError, SpecError, closest_names
from ..nlp import Weights
from ..paths import data_dir
from ..toml_io import read_toml
from .trajectory import MAX_POSITION, PoseTrajectory, load_csv, min_jerk

if TYPE_CHECKING:
    from ..robots.model import RobotModel

__all__ = ["Scenario", "list_scenarios", "load_scenario", "load_weights", "scenario_dir"]

_Options = TypeVar("_Options", ControllerGains, Weights)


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


def _override(cls: type[_Options], defaults: _Options, table: dict[str, Any], where: str) -> _Options:
    """``defaults`` with the fields a file's table sets; an unknown key is a SpecError naming the file."""
    names = {f.name for f in dataclasses.fields(cls)}
    for key in table:
        if key not in names:
            raise SpecError(f"{where}: unknown key '{key}'; " + closest_names(key, sorted(names)))
    try:
        return dataclasses.replace(defaults, **table)
    except LacError as exc:  # the dataclass names the field and the rule; the file and table say where
        raise SpecError(f"{where}: {exc}") from None


def _waypoints(path: Path, wps: object, arm_names: list[str], width: int, what: str) -> tuple[list[float], np.ndarray]:
    """``[[trajectory.waypoints]]`` as times and an (K, n_arms, width) array of finite numbers."""
    if not isinstance(wps, list) or not wps:
        raise SpecError(f"{path}: 'trajectory.waypoints' must list at least one waypoint")
    times, rows = [], []
    for i, wp in enumerate(wps):
        try:
            t = float(wp["t"])
            arms = [np.asarray(wp[a], dtype=float) for a in arm_names]
        except (KeyError, TypeError, ValueError) as exc:
            raise SpecError(f"{path}: waypoint {i + 1} needs t and {', '.join(arm_names)} ({what}): {exc}") from None
        if any(a.shape != (width,) for a in arms):
            raise SpecError(f"{path}: waypoint {i + 1}: {', '.join(arm_names)} take {width} numbers ({what})")
        if not math.isfinite(t) or not all(np.all(np.isfinite(a)) for a in arms):
            raise SpecError(f"{path}: waypoint {i + 1}: t and the values must be finite numbers")
        times.append(t)
        rows.append(arms)
    return times, np.array(rows)


def _robot_gains(robot: RobotModel | None) -> ControllerGains:
    """The controller gains a robot spec sets (its [gains] table), else the defaults."""
    if robot is None or not robot.default_gains:
        return ControllerGains()
    where = f"{robot.spec.path if robot.spec is not None else robot.name} [gains]"
    return _override(ControllerGains, ControllerGains(), robot.default_gains, where)


def load_weights(path: str | Path, base: Weights | None = None) -> Weights:
    """Objective weights from a TOML file: a ``[weights]`` table (or top-level keys) of :class:`Weights` fields.

    Keys not given keep their value in ``base`` (default: :class:`Weights`'s defaults).

    Raises:
        SpecError: a missing or invalid file, or an unknown key (naming the closest valid ones).
    """
    path = Path(path)
    data = read_toml(path, "weights file")
    table = data.get("weights", data)
    if not isinstance(table, dict):
        raise SpecError(f"{path}: 'weights' must be a table")
    return _override(Weights, base or Weights(), table, f"{path} [weights]")


def _scenario_path(name_or_path: str | Path) -> Path:
    """The file of a bundled scenario name, or the path itself when it ends in ``.toml``."""
    path = Path(name_or_path)
    if path.suffix == ".toml":
        return path
    valid = list_scenarios()
    if str(name_or_path) not in valid:
        raise InputError(
            f"unknown scenario '{name_or_path}'; "
            + closest_names(str(name_or_path), valid)
            + " Or give the path of a scenario .toml file"
        )
    return scenario_dir() / f"{name_or_path}.toml"


def _table(path: Path, data: dict[str, Any], key: str) -> dict[str, Any]:
    """The sub-table ``[key]`` of a scenario file (empty when absent)."""
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise SpecError(f"{path}: '{key}' must be a table")
    return value


def _robot_for(
    path: Path, scenario: dict[str, Any], initial: dict[str, Any], trajectory: dict[str, Any], robot: RobotModel | None
) -> RobotModel | None:
    """The robot the scenario runs on: the one given, else the bundled one where the file needs a robot."""
    needs_robot = robot is None and (initial.get("from") == "home" or trajectory.get("type") == "relative")
    if needs_robot:
        from ..robots import load_robot

        robot = load_robot()
    written_for = scenario.get("robot")
    if written_for is not None and robot is not None and written_for != robot.name:
        raise SpecError(
            f"{path}: scenario written for robot '{written_for}', not '{robot.name}'; its joint angles and "
            "poses do not carry over. Use the robot-agnostic scenario 'generic' (or write one for this robot)"
        )
    return robot


def _duration(path: Path, scenario: dict[str, Any]) -> float:
    """``scenario.duration`` [s]: a finite number > 0."""
    duration = scenario.get("duration")
    if not isinstance(duration, (int, float)) or not math.isfinite(duration) or duration <= 0:
        raise SpecError(f"{path}: 'scenario.duration' must be a positive number of seconds, got {duration!r}")
    return float(duration)


def _initial_deg(path: Path, initial: dict[str, Any], robot: RobotModel | None, arm_names: list[str]) -> np.ndarray:
    """The ``[initial]`` configuration [deg], as the file gives it (unchecked)."""
    if initial.get("from") is not None:
        if initial["from"] != "home":
            raise SpecError(f"{path}: 'initial.from' can only be \"home\", got {initial['from']!r}")
        if robot is None or robot.home is None:
            raise SpecError(f"{path}: 'initial.from = \"home\"' needs a robot spec with a [home] table")
        return np.degrees(robot.home)
    if "q_deg" in initial:
        return np.asarray(initial["q_deg"], dtype=float)
    try:
        return np.concatenate([np.asarray(initial[f"{a}_deg"], dtype=float) for a in arm_names])
    except KeyError as exc:
        raise SpecError(
            f"{path}: 'initial' needs {' and '.join(a + '_deg' for a in arm_names)} (or q_deg, or "
            f'from = "home"); {exc.args[0]} is missing'
        ) from None
    except (TypeError, ValueError):
        raise SpecError(f"{path}: 'initial' angles must be lists of numbers [deg]") from None


def _check_initial(path: Path, q_deg: np.ndarray, nq: int, robot: RobotModel | None) -> None:
    """The start configuration has ``nq`` finite angles inside the robot's joint limits."""
    if q_deg.shape != (nq,) or not np.all(np.isfinite(q_deg)):
        raise SpecError(f"{path}: the initial configuration has {q_deg.size} finite angles, expected {nq}")
    if robot is None:
        return
    outside = np.flatnonzero((np.radians(q_deg) < robot.lower) | (np.radians(q_deg) > robot.upper))
    if outside.size:
        raise SpecError(
            f"{path}: the initial configuration is outside the joint limits at "
            + ", ".join(f"{robot.joint_names[i]} = {q_deg[i]:g} deg" for i in outside[:4])
            + " (angles are in degrees)"
        )


def _trajectory(
    path: Path, traj: dict[str, Any], arm_names: list[str], robot: RobotModel | None, q_init: np.ndarray
) -> PoseTrajectory:
    """The ``[trajectory]`` table as a :class:`PoseTrajectory` (``q_init`` [rad] anchors ``relative`` ones)."""
    kind = traj.get("type")
    if kind == "csv":
        f = traj.get("file")
        if not isinstance(f, str):
            raise SpecError(f"{path}: 'trajectory.file' must name the CSV file")
        return load_csv((path.parent / f) if not Path(f).is_absolute() else Path(f))
    if kind == "relative":
        from ..control.impedance import ImpedanceController

        times, offsets = _waypoints(path, traj.get("waypoints"), arm_names, 3, "dx, dy, dz [m]")
        p0, R0 = ImpedanceController(robot).flange_poses(q_init)
        return min_jerk(times, p0 + offsets, rotations=[R0] * len(times))
    if kind == "min-jerk":
        times, poses = _waypoints(path, traj.get("waypoints"), arm_names, 7, "x, y, z, qw, qx, qy, qz")
        if np.abs(poses[..., :3]).max() > MAX_POSITION:
            k = int(np.argmax(np.abs(poses[..., :3]).max(axis=(1, 2))))
            raise SpecError(
                f"{path}: waypoint {k + 1}: a position farther than {MAX_POSITION:g} m from the world origin; "
                "positions are in metres (millimetres given?)"
            )
        return min_jerk(times, poses[..., :3], quats=np.array(poses[..., 3:]))
    raise SpecError(f"{path}: 'trajectory.type' must be 'min-jerk', 'relative' or 'csv', got {kind!r}")


def load_scenario(
    name_or_path: str | Path = "collision", nq: int | None = None, robot: RobotModel | None = None
) -> Scenario:
    """Load a bundled scenario by name, or a scenario TOML by path.

    Args:
        name_or_path: A bundled scenario's name (:func:`list_scenarios`) or the path of a ``.toml`` file.
        nq: Number of arm joints expected (default: the robot's, else 14).
        robot: The robot it runs on (default: the bundled dual iiwa 14 where
            one is needed); gives the arm names, the home configuration, the
            start flange poses of ``relative`` trajectories and the default gains.

    Raises:
        InputError: an unknown scenario name (listing the valid ones).
        SpecError: a missing file, invalid TOML, a scenario written for another robot,
            or a missing or malformed value (naming file and key).
    """
    path = _scenario_path(name_or_path)
    data = read_toml(path, "scenario file")
    sc, init, traj = (_table(path, data, key) for key in ("scenario", "initial", "trajectory"))
    robot = _robot_for(path, sc, init, traj, robot)
    if robot is not None:
        nq = robot.nq
    nq = 14 if nq is None else nq
    arm_names = [a.name for a in robot.arms] if robot is not None else ["left", "right"]
    duration = _duration(path, sc)
    q_deg = _initial_deg(path, init, robot, arm_names)
    _check_initial(path, q_deg, nq, robot)
    trajectory = _trajectory(path, traj, arm_names, robot, np.radians(q_deg))
    planner = _table(path, data, "planner")
    return Scenario(
        name=str(sc.get("name", path.stem)),
        description=str(sc.get("description", "")),
        duration=duration,
        q_init=np.radians(q_deg),
        trajectory=trajectory,
        gains=_override(ControllerGains, _robot_gains(robot), _table(path, data, "controller"), f"{path} [controller]"),
        weights=_override(Weights, Weights(), _table(path, data, "weights"), f"{path} [weights]"),
        lac_rate=float(planner.get("lac_rate", 100.0)),
        horizon=int(planner.get("horizon", 10)),
        path=path,
        bar=bool(sc.get("bar", False)),
    )
