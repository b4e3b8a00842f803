"""The ROS 2 interface, without a ROS install: the nodes over Cyclone DDS, and MCAP recording.

The nodes (``lac-casadi ros sim|trajectory|planner|launch``) speak the ROS 2 wire protocol
directly: DDS topics ``rt/<topic>``, type names ``<pkg>::msg::dds_::<Type>_``, the ROS 2 field
layouts in plain CDR, and ROS 2's default QoS. They need the ``[ros]`` extra
(``cyclonedds``, ``mcap``, ``mcap-ros2-support``); nothing is imported from it until a node
or a recording is asked for. See docs/ros.md.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import DependencyError, InputError

if TYPE_CHECKING:
    from ..sim.simulate import RunResult
    from ..sim.targets import Trajectory

__all__ = ["require", "run_node", "write_run_mcap"]

NEEDED = {"cyclonedds": "cyclonedds", "mcap": "mcap", "mcap_ros2": "mcap-ros2-support"}


def require() -> None:
    """Check that the ``[ros]`` extra is installed.

    Raises:
        DependencyError: A package of it is missing, with the command that installs it.
    """
    missing = [pkg for mod, pkg in NEEDED.items() if importlib.util.find_spec(mod) is None]
    if missing:
        raise DependencyError(
            f"the ROS 2 interface needs {', '.join(missing)}; install it with `pip install 'lac_casadi[ros]'`"
        )


def run_node(node: str, args: dict[str, Any]) -> int:
    """Run one ``lac-casadi ros`` command with the parsed options ``args``; the exit status.

    Raises:
        DependencyError: The ``[ros]`` extra is missing.
        InputError: An unknown node.
    """
    require()
    common = {"scenario": args.get("scenario", "collision"), "domain": args.get("domain")}
    if node == "sim":
        from .sim_node import SimOptions, run_sim

        opts = SimOptions(
            **common,
            duration=args.get("duration"),
            trajectory=args.get("trajectory"),
            out=args.get("out"),
            wait_start=args["wait_start"],
        )
        report = run_sim(opts)
        return 1 if report.ros.get("stopped_early") else 0
    if node == "planner":
        from .planner_node import PlannerOptions, run_planner

        run_planner(
            PlannerOptions(
                **common,
                wait_start=args["wait_start"],
                deadline_ms=args.get("deadline_ms"),
                solve_ahead=not args.get("no_solve_ahead", False),
            )
        )
        return 0
    if node == "trajectory":
        from .trajectory_node import TrajectoryOptions, run_trajectory

        run_trajectory(TrajectoryOptions(**common, trajectory=args.get("trajectory"), wait_start=args["wait_start"]))
        return 0
    if node == "launch":
        return _launch(common, args)
    raise InputError(f"unknown ROS 2 node {node!r}; use sim, trajectory, planner or launch")


def _launch(common: dict[str, Any], args: dict[str, Any]) -> int:
    from .launch import LaunchOptions, launch

    out = args.get("out") or f"runs/ros-{Path(str(common['scenario'])).stem}"
    opts = LaunchOptions(
        **common,
        trajectory=args.get("trajectory"),
        duration=args.get("duration"),
        out=out,
        mcap=args.get("mcap"),
        deadline_ms=args.get("deadline_ms"),
        solve_ahead=not args.get("no_solve_ahead", False),
    )
    res = launch(opts)
    m, ros = res.metrics.get("metrics", {}), res.ros
    for key in ("min_distance_m", "position_rms_m", "position_max_m", "solve_ms_median", "failed_solves"):
        if key in m:
            print(f"  {key:<28} {m[key]:.4g}")
    for key, value in ros.items():
        if isinstance(value, dict):  # the latency's breakdown by stage
            print(f"  {key} (median / p99):")
            for stage, row in value.items():
                median, p99 = (f"{row[k]:.3g}" if isinstance(row[k], float) else "-" for k in ("median", "p99"))
                print(f"    {stage:<26} {median} / {p99}")
            continue
        print(f"  {key:<28} {value:.4g}" if isinstance(value, float) else f"  {key:<28} {value}")
    print(f"wrote {res.out / 'metrics.json'}, log.npz, ros.json" + (f" and {opts.mcap}" if opts.mcap else ""))
    for problem in res.problems:
        print(f"lac-casadi: error: {problem}")
    return 0 if res.ok else 1


def write_run_mcap(
    path: str | Path,
    result: RunResult,
    joint_names: Sequence[str],
    arms: Sequence[str],
    trajectory: Trajectory,
    period_s: float,
    horizon: int,
) -> int:
    """:func:`~lac_casadi.ros.recording.write_run_mcap`, after checking the ``[ros]`` extra.

    Raises:
        DependencyError: The ``[ros]`` extra is missing.
    """
    require()
    from .recording import write_run_mcap as write

    return write(path, result, joint_names, arms, trajectory, period_s, horizon)
