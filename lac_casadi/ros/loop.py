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

from ..codegen import loop_lib
from ..control.impedance import ImpedanceController
from ..robots.model import RobotModel
from ..sim.loops import LoopRecord, PythonLoop, nonfinite_torque_message, unstable_message
from ..sim.metrics import LOG_COLUMNS, SAMPLE_COLUMNS, MetricsAccumulator, manipulability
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


class LiveCompiledLoop:
    """The generated loop over target arrays written as the run goes.

    Args:
        folder: The loop library (:func:`~lac_casadi.sim.choice.pick_loop`).
        robot, scene, ctrl, settings, q_init, q_d_step, metrics: As :class:`~lac_casadi.sim.loops.CompiledLoop`.
        steps: Control steps of the run.

    Raises:
        BuildError: The library fails its check or its context cannot be made.
    """

    name = "compiled"

    def __init__(
        self, folder: Path, robot: RobotModel, scene: Scene, ctrl: ImpedanceController, settings: RunSettings,
        q_init: np.ndarray, q_d_step: np.ndarray, metrics: MetricsAccumulator, steps: int,
    ) -> None:  # fmt: skip
        na, n = len(robot.arms), steps + 1
        # The layouts the context binds: per step and arm, p then R column by column; twists; accelerations.
        self.poses, self.twists, self.accelerations = (
            np.zeros((n, 12 * na)),
            np.zeros((n, 6 * na)),
            np.zeros((n, 6 * na)),
        )
        self.robot, self.scene, self.metrics, self.settings = robot, scene, metrics, settings
        self._loop = loop_lib.GeneratedLoop(
            folder, robot, scene.m, scene.d, scene.qadr, scene.vadr, scene.act, scene.pair_geoms,
            ctrl.gain_vector(), robot.effort_limit, scene.dt, self.poses, self.twists,
            -(-steps // settings.log_every), -(-steps // settings.distance_every),
            settings.log_every, settings.distance_every, q_init=q_init, q_d_step=q_d_step,
            target_a=self.accelerations,
        )  # fmt: skip
        scene.d.xfrc_applied[:] = 0
        self._shown: Plan | None = None

    def set_targets(self, i: int, p: np.ndarray, R: np.ndarray, v: np.ndarray, a: np.ndarray) -> None:
        """Rows i .. i + B - 1 of the bound arrays (written in place: the C context holds their memory)."""
        n, rows = len(p), slice(i, i + len(p))
        poses = self.poses[rows].reshape(n, -1, 12)
        poses[:, :, :3] = p
        poses[:, :, 3:] = np.transpose(R, (0, 1, 3, 2)).reshape(n, -1, 9)  # R column by column
        self.twists[rows] = v.reshape(n, -1)
        self.accelerations[rows] = a.reshape(n, -1)

    def run(self, i0: int, i1: int, plan: Plan) -> str | None:
        """Steps i0 .. i1-1 in C."""
        if plan is not self._shown:
            self._loop.set_plan(plan.times, plan.values)
            self._shown = plan
        code = self._loop.run(i0, i1)
        if not code:
            return None
        t_stop = self._loop.stop_step * self.scene.dt
        return unstable_message(t_stop) if code == 1 else nonfinite_torque_message(t_stop)

    def finish(self) -> LoopRecord:
        """The C accumulator's totals into the metrics (as :class:`~lac_casadi.sim.loops.CompiledLoop`); the series."""
        acc, m, na = self._loop.acc, self.metrics, len(self.robot.arms)
        m.torque_clip_steps, m.limit_violations = int(acc[loop_lib.ACC_CLIP]), int(acc[loop_lib.ACC_VIOL])
        m.steps, m.rate_limited_steps = int(acc[loop_lib.ACC_STEPS]), int(acc[loop_lib.ACC_QDLIM])
        m.velocity_jump_max = float(acc[loop_lib.ACC_DQDJUMP])
        m.min_limit_margin, m.orientation_max = float(acc[loop_lib.ACC_MARGIN]), float(acc[loop_lib.ACC_ROT])
        pe = loop_lib.ACC_PEMAX
        m.position_max, m.position_sq_sum = acc[pe : pe + na].copy(), acc[pe + na : pe + 2 * na].copy()
        n_log, n_sample = int(acc[loop_lib.ACC_NLOG]), int(acc[loop_lib.ACC_NSAMPLE])
        self._loop.close()
        log = {k: self._loop.log[k][:n_log].copy() for k in LOG_COLUMNS}
        st, sd, sJ = (self._loop.samples[k][:n_sample] for k in ("t", "d", "J"))
        mus = np.zeros((n_sample, na))
        for a, arm in enumerate(self.robot.arms):
            mus[:, a] = manipulability(np.transpose(sJ[:, self.robot.arm_slice(arm.name), :], (0, 2, 1)))
        if n_sample:
            m.min_distance, m.min_mu = float(sd.min()), float(mus.min())
        return LoopRecord(log=log, samples=dict(zip(SAMPLE_COLUMNS, (st, sd, mus), strict=True)))
