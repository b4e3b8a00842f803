"""The sim node's control steps with targets that arrive while it runs.

The loops of :mod:`~lac_casadi.sim.loops` read a run's targets from arrays sampled before
the run. Here the targets come from the received paths, one control step ahead: each loop
keeps its target arrays and the node writes row i before it runs step i
(:meth:`LiveLoop.set_targets`).

:class:`LiveCompiledLoop` runs the generated loop of :mod:`~lac_casadi.codegen.loop_lib`
(the law of the Python loop, compiled and tested against it); its context reads the target
arrays it was bound to on every call, so a row written in place is what the next step
sees. :class:`LivePythonLoop` runs :class:`~lac_casadi.sim.loops.PythonLoop` (without a compiler).
Both feed one :class:`~lac_casadi.sim.metrics.MetricsAccumulator`, as in ``lac-casadi run``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from ..control.impedance import ImpedanceController
from ..robots.model import RobotModel
from ..sim.loops import CompiledLoop, LoopRecord, PythonLoop
from ..sim.metrics import MetricsAccumulator
from ..sim.plan import Plan
from ..sim.scene import Scene
from ..sim.settings import RunSettings
from ..sim.targets import Targets

__all__ = ["LiveCompiledLoop", "LiveLoop", "LivePythonLoop"]


class LiveLoop(Protocol):
    """Control steps whose targets are written one step ahead."""

    name: str

    def set_targets(self, i: int, p: np.ndarray, R: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        """Targets of steps i .. i + B - 1: positions (B, n_arms, 3) [m], rotations (B, n_arms, 3, 3), twists and
        accelerations (B, n_arms, 6) [m/s, rad/s; m/s^2, rad/s^2]."""
        ...

    def run(self, i0: int, i1: int, plan: Plan) -> str | None:
        """Run steps i0 .. i1-1 following ``plan``; ``None``, or why the run stopped."""
        ...

    def finish(self) -> LoopRecord:
        """The metrics are complete; the time series."""
        ...


def _empty_targets(steps: int, n_arms: int) -> Targets:
    n = steps + 1
    return Targets(
        np.zeros((n, n_arms, 3)), np.zeros((n, n_arms, 3, 3)), np.zeros((n, n_arms, 6)), np.zeros((n, n_arms, 6))
    )


class LivePythonLoop:
    """:class:`~lac_casadi.sim.loops.PythonLoop` over target arrays written as the run goes."""

    name = "python"

    def __init__(
        self, robot: RobotModel, scene: Scene, ctrl: ImpedanceController, settings: RunSettings,
        q_init: np.ndarray, q_d_step: np.ndarray, metrics: MetricsAccumulator, steps: int,
    ) -> None:  # fmt: skip
        self.targets = _empty_targets(steps, len(robot.arms))
        self.loop = PythonLoop(robot, scene, ctrl, self.targets, settings, q_init, q_d_step, metrics)

    def set_targets(self, i: int, p: np.ndarray, R: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        """Rows i .. i + B - 1 of the targets."""
        tg, rows = self.targets, slice(i, i + len(p))
        tg.positions[rows], tg.rotations[rows], tg.twists[rows], tg.accelerations[rows] = p, R, v, a

    def run(self, i0: int, i1: int, plan: Plan) -> str | None:
        """Steps i0 .. i1-1 in Python."""
        return self.loop.run(i0, i1, plan)

    def finish(self) -> LoopRecord:
        """The Python loop's record."""
        return self.loop.finish()


class LiveCompiledLoop(CompiledLoop):
    """The generated loop (:class:`~lac_casadi.sim.loops.CompiledLoop`) over target arrays written as
    the run goes: they start at zero and :meth:`set_targets` fills them row by row.

    Args:
        folder: The loop library (:func:`~lac_casadi.sim.choice.pick_loop`).
        robot, scene, ctrl, settings, q_init, q_d_step, metrics: As :class:`~lac_casadi.sim.loops.CompiledLoop`.
        steps: Control steps of the run.

    Raises:
        BuildError: The library fails its check or its context cannot be made.
    """

    def __init__(
        self, folder: Path, robot: RobotModel, scene: Scene, ctrl: ImpedanceController, settings: RunSettings,
        q_init: np.ndarray, q_d_step: np.ndarray, metrics: MetricsAccumulator, steps: int,
    ) -> None:  # fmt: skip
        na, n = len(robot.arms), steps + 1
        self.poses = np.zeros((n, 12 * na))
        self.twists, self.accelerations = np.zeros((n, 6 * na)), np.zeros((n, 6 * na))
        self._bind(folder, robot, scene, ctrl, settings, q_init, q_d_step, metrics, steps)

    def set_targets(self, i: int, p: np.ndarray, R: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        """Rows i .. i + B - 1 of the bound arrays (written in place: the C context holds their memory)."""
        n, rows = len(p), slice(i, i + len(p))
        poses = self.poses[rows].reshape(n, -1, 12)
        poses[:, :, :3] = p
        poses[:, :, 3:] = np.transpose(R, (0, 1, 3, 2)).reshape(n, -1, 9)  # R column by column
        self.twists[rows] = v.reshape(n, -1)
        self.accelerations[rows] = a.reshape(n, -1)
