"""``lac-casadi run``: one closed-loop run of a scenario, written to a folder.

The folder gets ``metrics.json`` (``scenario``, ``mode``, ``loop``, ``metrics`` and the
scenario's extra figures), ``log.npz`` (the run's time series) and the PNG plots of
:func:`~lac_casadi.viz.plots.plot_run`; optionally an animated GIF and a live viewer.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..paths import cache_dir

if TYPE_CHECKING:
    from ..robots.model import RobotModel
    from ..sim.simulate import RunResult
    from ..tasks.scenarios import Scenario

__all__ = ["ScenarioRun", "default_out", "run_scenario"]


@dataclass(frozen=True)
class ScenarioRun:
    """What :func:`run_scenario` ran and wrote.

    Attributes:
        scenario: The scenario as loaded.
        mode: The run mode.
        result: The simulation's metrics, log and notices.
        out: The output folder.
        videos: The video files written.
        plots: The PNG plots written (none for an empty log).
    """

    scenario: Scenario
    mode: str
    result: RunResult
    out: Path
    videos: list[Path]
    plots: list[Path]

    @property
    def table(self) -> dict[str, Any]:
        """The run's figures in one table: the metrics, the scenario's extra figures and the loop."""
        return {**self.result.metrics, **self.result.extra, "loop": self.result.loop}


def default_out(scenario: str, mode: str, realtime: bool) -> Path:
    """The default output folder, ``runs/<scenario>-<mode>[-realtime]``."""
    return Path(f"runs/{scenario}-{mode}{'-realtime' if realtime else ''}")


def _hooks(robot: RobotModel, video: str | Path | None, viewer: bool) -> list[Any]:
    """The per-sample hooks: an offscreen video writer and/or the live viewer."""
    hooks: list[Any] = []
    if video:
        import mujoco

        from ..viz.viewer import VideoWriter

        hooks.append(VideoWriter(mujoco.MjModel.from_xml_path(str(robot.mjcf_path)), video))
    if viewer:
        from ..viz.viewer import Viewer

        hooks.append(Viewer())
    return hooks


def _write(out: Path, scenario: Scenario, mode: str, res: RunResult, joint_names: list[str]) -> list[Path]:
    """``log.npz``, ``metrics.json`` and the plots of a run; returns the plots."""
    np.savez_compressed(out / "log.npz", **res.log)
    (out / "metrics.json").write_text(
        json.dumps(
            {"scenario": scenario.name, "mode": mode, "loop": res.loop, "metrics": res.metrics, **res.extra},
            indent=2,
        ),
        encoding="utf-8",
    )
    if not len(res.log["t"]):
        return []
    from ..viz.plots import plot_run

    return plot_run(res.log, out, joint_names, title=f"{scenario.name} / {mode}")


def run_scenario(
    scenario: str | Path = "collision",
    *,
    robot: str | Path | None = None,
    trajectory: str | Path | None = None,
    mode: str = "horizon",
    duration: float | None = None,
    lac_rate: float | None = None,
    horizon: int | None = None,
    realtime: bool = False,
    budget_ms: float | None = None,
    deadline_ms: float | None = None,
    use_generated: bool = True,
    generated_dir: str | Path | None = None,
    out: str | Path | None = None,
    video: str | Path | None = None,
    viewer: bool = False,
    mcap: str | Path | None = None,
    progress: Callable[[float], None] | None = None,
    say: Callable[[str], None] = print,
) -> ScenarioRun:
    """Simulate a scenario in closed loop and write its outputs.

    Args:
        scenario: A bundled scenario name or a scenario TOML path.
        robot: A robot spec TOML or a bundled robot name (``None``: the bundled dual iiwa 14).
        trajectory: A trajectory CSV instead of the scenario's.
        mode: The run mode (:data:`~lac_casadi.sim.simulate.MODES`).
        duration: Simulated time [s] (default: the scenario's, at least the trajectory's + 0.5 s).
        lac_rate: Look-ahead updates per second [Hz] (default: the scenario's).
        horizon: Horizon steps N (default: the scenario's).
        realtime: Apply each plan only after its measured solve time.
        budget_ms: Discard solves slower than this [ms].
        deadline_ms: The generated gn solvers' deadline [ms] (:attr:`RunSettings.deadline_ms`).
        use_generated: Use the generated solver, built on first use (else the in-process one).
        generated_dir: Cache folder of generated solvers (default: :func:`~lac_casadi.paths.cache_dir`).
        out: Output folder (default: :func:`default_out`).
        video: An animated GIF to render offscreen (``MUJOCO_GL``, default ``egl``).
        viewer: Show MuJoCo's viewer.
        mcap: Also write the run as ROS 2 messages to this MCAP file
            (:func:`~lac_casadi.ros.recording.write_run_mcap`; the ``[ros]`` extra).
        progress: ``f(fraction)`` while the simulation runs.
        say: ``f(line)`` for the run's header line.

    Raises:
        InputError, SpecError: an unknown scenario, a bad file or value.
        DependencyError: a video without a GL backend, a viewer without a display.
    """
    if video:  # MuJoCo picks its GL backend when it first renders
        os.environ.setdefault("MUJOCO_GL", "egl")
    from ..robots import load_robot
    from ..sim.simulate import RunSettings, simulate
    from ..tasks.scenarios import load_scenario
    from ..tasks.trajectory import load_csv

    robot_model = load_robot(robot)
    sc = load_scenario(scenario, robot=robot_model)
    path = load_csv(trajectory) if trajectory else sc.trajectory
    duration = duration or max(sc.duration, path.duration + 0.5)
    settings = RunSettings(
        duration=duration,
        mode=mode,
        lac_rate=lac_rate or sc.lac_rate,
        horizon=horizon or sc.horizon,
        realtime=realtime,
        budget_ms=budget_ms,
        deadline_ms=deadline_ms,
        use_generated=use_generated,
        build_generated=use_generated,
        generated_dir=str(cache_dir(generated_dir)),
    )
    folder = Path(out) if out else default_out(sc.name, mode, realtime)
    folder.mkdir(parents=True, exist_ok=True)
    say(f"run: scenario {sc.name}, mode {mode}, {duration:.1f} s simulated")
    hooks = _hooks(robot_model, video, viewer)

    def on_sample(m: Any, d: Any, t: float, segments: Any) -> None:
        for hook in hooks:
            hook(m, d, t, segments)

    res = simulate(
        robot_model,
        path,
        sc.q_init,
        settings,
        weights=sc.weights,
        gains=sc.gains,
        progress=progress,
        attach_bar=sc.bar,
        on_sample=on_sample if hooks else None,
        keep_plans=bool(mcap),
    )
    videos = [written for written in (hook.close() for hook in hooks) if written]
    plots = _write(folder, sc, mode, res, robot_model.joint_names)
    if mcap:
        from ..ros import write_run_mcap

        arms = [a.name for a in robot_model.arms]
        write_run_mcap(mcap, res, robot_model.joint_names, arms, path, 1.0 / settings.lac_rate, settings.horizon)
    return ScenarioRun(sc, mode, res, folder, videos, plots)
