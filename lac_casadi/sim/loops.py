"""The 1 kHz control steps: the Python loop (the reference) and the compiled loop, behind one interface.

A :class:`ControlLoop` runs the control steps i0 .. i1-1 between two planner events: q_d from
the plan through the rate limit (:func:`~lac_casadi.sim.plan.rate_limit_q_d`), the desired
nullspace velocity dq_d = (q_d_i - q_d_(i-1)) / dt of the applied q_d (zero at the first step,
where the applied q_d before is q_init), the impedance controller (with the step's target pose,
twist and acceleration), torque clipping, the metrics,
the log rows, the distance samples and ``mj_step``.
:class:`PythonLoop` does it step by step in Python; :class:`CompiledLoop` in one call of the
generated loop of :mod:`lac_casadi.codegen.loop_lib` (the same law, tested against it). Both feed
one :class:`~lac_casadi.sim.metrics.MetricsAccumulator` and return the same log columns.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import mujoco
import numpy as np
import pinocchio as pin

from ..codegen import loop_lib
from ..control.impedance import ImpedanceController
from ..robots.model import RobotModel
from .metrics import LOG_COLUMNS, SAMPLE_COLUMNS, MetricsAccumulator, manipulability
from .plan import Plan, rate_limit_q_d
from .scene import Scene
from .settings import RunSettings
from .targets import Targets

__all__ = [
    "CompiledLoop",
    "ControlLoop",
    "ExternalForce",
    "LoopRecord",
    "PythonLoop",
    "SampleHook",
    "nonfinite_torque_message",
    "unstable_message",
]

# f(t [s]) -> (body name, force (3,) [N]) or None: a disturbance applied at the body's origin.
ExternalForce = Callable[[float], tuple[str, np.ndarray] | None]
# f(model, data, t [s], closest segment (6,) of each capsule pair) at every distance sample.
SampleHook = Callable[[mujoco.MjModel, mujoco.MjData, float, list[np.ndarray]], None]


def unstable_message(t: float) -> str:
    """Why a run stopped when its state diverged at ``t`` [s]."""
    return (
        f"simulation became unstable (NaN or diverging state) at t = {t:.3f} s; the log up to "
        "there is saved. Lower the gains or the time step"
    )


def nonfinite_torque_message(t: float) -> str:
    """Why a run stopped when the controller's torques went non-finite at ``t`` [s]."""
    return (
        f"the controller produced non-finite torques at t = {t:.3f} s (NaN in the state or the "
        "targets); the log up to there is saved"
    )


@dataclass(frozen=True)
class LoopRecord:
    """The time series a loop recorded.

    Attributes:
        log: :data:`~lac_casadi.sim.metrics.LOG_COLUMNS`, one row every ``log_every`` steps.
        samples: :data:`~lac_casadi.sim.metrics.SAMPLE_COLUMNS`, one row every
            ``max(log_every, distance_every)`` steps.
        bar_force: The bar's internal force at each log row [N], or ``None`` without the bar.
        bar_force_max: The largest magnitude of the bar's internal force over every step [N].
    """

    log: dict[str, np.ndarray]
    samples: dict[str, np.ndarray]
    bar_force: np.ndarray | None = None
    bar_force_max: float = 0.0


class ControlLoop(Protocol):
    """Control steps of one run, between planner events."""

    @property
    def name(self) -> str:
        """``"python"`` or ``"compiled"``."""
        ...

    def run(self, i0: int, i1: int, plan: Plan) -> str | None:
        """Run control steps i0 .. i1-1 following ``plan``; ``None``, or why the run stopped."""
        ...

    def finish(self) -> LoopRecord:
        """End the run: the metrics are complete, and the time series are returned."""
        ...


class PythonLoop:
    """The reference loop, one control step at a time in Python; also runs a disturbance, the bar
    and a sample hook.

    Args:
        robot, scene, ctrl: The robot, its simulated scene and its controller.
        targets: The targets of every control step.
        settings: ``log_every`` and ``distance_every``.
        q_init: (nq,) the q_d applied before the first step [rad].
        q_d_step: (nq,) the rate limit of q_d [rad per step].
        metrics: Where each step is counted.
        external_force: A disturbance, or ``None``.
        on_sample: Called at every distance sample, or ``None``.
    """

    name = "python"

    def __init__(
        self,
        robot: RobotModel,
        scene: Scene,
        ctrl: ImpedanceController,
        targets: Targets,
        settings: RunSettings,
        q_init: np.ndarray,
        q_d_step: np.ndarray,
        metrics: MetricsAccumulator,
        *,
        external_force: ExternalForce | None = None,
        on_sample: SampleHook | None = None,
    ) -> None:
        self.robot, self.scene, self.ctrl, self.targets, self.metrics = robot, scene, ctrl, targets, metrics
        self.log_every, self.distance_every = settings.log_every, settings.distance_every
        self.q_d_step, self._q_d_prev = q_d_step, q_init.copy()
        self._dq_d_prev = np.zeros_like(self._q_d_prev)  # [rad/s]: at rest before the first step
        self.external_force, self.on_sample = external_force, on_sample
        self._jac_arms = [(robot.frame_id(a.flange_frame), robot.v_index[robot.arm_slice(a.name)]) for a in robot.arms]
        self._rows: dict[str, list] = {k: [] for k in LOG_COLUMNS}
        self._samples: dict[str, list] = {k: [] for k in SAMPLE_COLUMNS}
        self._bar_force: list[float] = []
        self._bar_force_max = 0.0  # [N]

    def run(self, i0: int, i1: int, plan: Plan) -> str | None:
        """Run control steps i0 .. i1-1; ``None``, or why the run stopped."""
        for i in range(i0, i1):
            stopped = self._step(i, plan)
            if stopped is not None:
                return stopped
        return None

    def _step(self, i: int, plan: Plan) -> str | None:
        scene, t = self.scene, i * self.scene.dt
        q, dq = scene.state()
        if scene.diverged(q, dq):
            return unstable_message(t)
        q_d, limited = rate_limit_q_d(plan(t), self._q_d_prev, self.q_d_step)
        # The operations of loop.c's lac_rate_limit and lac_velocity_jump, so both loops agree to the bit.
        dq_d = (q_d - self._q_d_prev) / scene.dt
        self.metrics.rate_limited_steps += limited
        self.metrics.add_velocity_jump(float(np.max(np.abs(dq_d - self._dq_d_prev))))
        self._q_d_prev, self._dq_d_prev = q_d, dq_d
        tg = self.targets
        out = self.ctrl.compute(
            q, dq, tg.positions[i], tg.rotations[i], q_d, tg.twists[i], dq_d=dq_d, target_a=tg.accelerations[i]
        )
        if not np.all(np.isfinite(out.tau)):
            return nonfinite_torque_message(t)
        scene.d.ctrl[scene.act] = out.tau
        self._push(t)
        robot = self.robot
        self.metrics.add_step(q, robot.lower, robot.upper, out.clipped, out.position_error, out.orientation_error)
        if i % self.log_every == 0:
            row = (t, q, q_d, out.tau, out.tau_null, out.position_error, out.orientation_error)
            for k, v in zip(LOG_COLUMNS, row, strict=True):
                self._rows[k].append(v)
        if i % self.distance_every == 0:
            self._sample(i, t)
        mujoco.mj_step(scene.m, scene.d)
        if scene.holds_bar:
            f_bar = scene.bar_force()
            self._bar_force_max = max(self._bar_force_max, abs(f_bar))
            if i % self.log_every == 0:
                self._bar_force.append(f_bar)
        return None

    def _push(self, t: float) -> None:
        """Apply the disturbance at ``t`` [s] (and clear the last one)."""
        m, d = self.scene.m, self.scene.d
        d.xfrc_applied[:] = 0
        if self.external_force is not None:
            push = self.external_force(t)
            if push is not None:
                body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, push[0])
                d.xfrc_applied[body, :3] = push[1]

    def _sample(self, i: int, t: float) -> None:
        """A distance and manipulability sample at step i, after the controller updated the kinematics."""
        dist, segments = self.scene.distances()
        if self.on_sample is not None:
            self.on_sample(self.scene.m, self.scene.d, t, segments)
        ctrl = self.ctrl
        mus = [
            manipulability(pin.getFrameJacobian(ctrl.model, ctrl.data, fid, pin.LOCAL_WORLD_ALIGNED)[:, cols])
            for fid, cols in self._jac_arms
        ]
        self.metrics.add_sample(dist, mus)
        if i % max(self.log_every, self.distance_every) == 0:
            for k, v in zip(SAMPLE_COLUMNS, (t, dist, mus), strict=True):
                self._samples[k].append(v)

    def finish(self) -> LoopRecord:
        """The log and the samples as arrays."""
        return LoopRecord(
            log={k: np.array(v) for k, v in self._rows.items()},
            samples={k: np.array(v) for k, v in self._samples.items()},
            bar_force=np.array(self._bar_force) if self.scene.holds_bar else None,
            bar_force_max=float(self._bar_force_max),
        )


class CompiledLoop:
    """The generated loop: every stretch of control steps between planner events in one C call.

    It covers neither a disturbance, nor the bar, nor a sample hook (:func:`~lac_casadi.sim.choice.pick_loop`
    runs the Python loop for those).

    Args:
        folder: The loop library's folder (:func:`~lac_casadi.codegen.loop_lib.build_loop`).
        robot, scene, ctrl, targets, settings, q_init, q_d_step, metrics: As :class:`PythonLoop`.
        steps: Control steps of the run (the capacity of the log and the samples).

    Raises:
        BuildError: The library fails its check or its context cannot be made.
    """

    name = "compiled"

    def __init__(
        self,
        folder: Path,
        robot: RobotModel,
        scene: Scene,
        ctrl: ImpedanceController,
        targets: Targets,
        settings: RunSettings,
        q_init: np.ndarray,
        q_d_step: np.ndarray,
        metrics: MetricsAccumulator,
        *,
        steps: int,
    ) -> None:
        n, n_arms = len(targets), len(robot.arms)
        rotations = np.transpose(targets.rotations, (0, 1, 3, 2)).reshape(n, n_arms, 9)
        self.poses = np.concatenate([targets.positions, rotations], axis=2).reshape(n, 12 * n_arms)
        self.twists = targets.twists.reshape(n, 6 * n_arms)
        self.accelerations = targets.accelerations.reshape(n, 6 * n_arms)
        self._bind(folder, robot, scene, ctrl, settings, q_init, q_d_step, metrics, steps)

    def _bind(
        self, folder: Path, robot: RobotModel, scene: Scene, ctrl: ImpedanceController, settings: RunSettings,
        q_init: np.ndarray, q_d_step: np.ndarray, metrics: MetricsAccumulator, steps: int,
    ) -> None:  # fmt: skip
        """Make the C context over ``self.poses``, ``self.twists`` and ``self.accelerations``: per step
        and arm, p then R column by column; the twists; the accelerations. The context reads these
        arrays on every call (a row written in place is what the next step sees)."""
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

    def run(self, i0: int, i1: int, plan: Plan) -> str | None:
        """Run control steps i0 .. i1-1 in C; ``None``, or why the run stopped."""
        if plan is not self._shown:
            self._loop.set_plan(plan.times, plan.values)
            self._shown = plan
        code = self._loop.run(i0, i1)
        if not code:
            return None
        t_stop = self._loop.stop_step * self.scene.dt
        return unstable_message(t_stop) if code == 1 else nonfinite_torque_message(t_stop)

    def finish(self) -> LoopRecord:
        """Hand the C accumulator's totals to the metrics, free the context, return the time series."""
        acc, m, n_arms = self._loop.acc, self.metrics, len(self.robot.arms)
        # The accumulator's slots, named once: loop.c's LAC_ACC_* (codegen.loop_lib.ACC_*).
        m.torque_clip_steps, m.limit_violations = int(acc[loop_lib.ACC_CLIP]), int(acc[loop_lib.ACC_VIOL])
        m.steps, m.rate_limited_steps = int(acc[loop_lib.ACC_STEPS]), int(acc[loop_lib.ACC_QDLIM])
        m.velocity_jump_max = float(acc[loop_lib.ACC_DQDJUMP])
        m.min_limit_margin, m.orientation_max = float(acc[loop_lib.ACC_MARGIN]), float(acc[loop_lib.ACC_ROT])
        pe = loop_lib.ACC_PEMAX
        m.position_max, m.position_sq_sum = acc[pe : pe + n_arms].copy(), acc[pe + n_arms : pe + 2 * n_arms].copy()
        n_log, n_sample = int(acc[loop_lib.ACC_NLOG]), int(acc[loop_lib.ACC_NSAMPLE])
        self._loop.close()
        log = {k: self._loop.log[k][:n_log].copy() for k in LOG_COLUMNS}
        return LoopRecord(log=log, samples=self._samples(n_sample))

    def _samples(self, n_sample: int) -> dict[str, np.ndarray]:
        """The distance samples' minima into the metrics, and the samples the log keeps."""
        robot, dt = self.robot, self.scene.dt
        st, sd, sJ = (self._loop.samples[k][:n_sample] for k in ("t", "d", "J"))
        mus = np.zeros((n_sample, len(robot.arms)))
        for a, arm in enumerate(robot.arms):
            mus[:, a] = manipulability(np.transpose(sJ[:, robot.arm_slice(arm.name), :], (0, 2, 1)))
        if not n_sample:
            return {k: np.array([]) for k in SAMPLE_COLUMNS}
        self.metrics.min_distance, self.metrics.min_mu = float(sd.min()), float(mus.min())
        every_slow = max(self.settings.log_every, self.settings.distance_every)
        keep = np.rint(st / dt).astype(int) % every_slow == 0
        return dict(zip(SAMPLE_COLUMNS, (st[keep], sd[keep], mus[keep]), strict=True))
