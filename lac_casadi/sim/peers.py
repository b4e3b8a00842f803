"""Peer baselines: what a user would run instead of the look-ahead planner.

:class:`MinkPlanner` computes q_d with one differential-IK step of mink per
update, integrated over the update period: a flange :class:`mink.FrameTask`
per arm, a :class:`mink.PostureTask` towards the initial configuration,
:class:`mink.ConfigurationLimit` and :class:`mink.CollisionAvoidanceLimit`
over the same inter-arm capsule pairs the planner uses. It needs the
optional extra ``[peers]`` (``pip install -e ".[peers]"``).

Its settings (:class:`MinkSettings`) mirror the planner's where they have a
counterpart: the collision detection range equals the planner's capsule
range (15 cm), and the distance it keeps equals the 5 cm the runtime tests
ask of the planner.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from ..errors import DependencyError, InputError, SpecError
from ..robots.model import RobotModel

if TYPE_CHECKING:
    from .planners import PlanInput, PlannerResult

__all__ = ["MinkPlanner", "MinkSettings", "PeerStep", "require_mink"]

INSTALL_PEERS = 'pip install -e ".[peers]"  (or: pip install mink)'


def require_mink() -> ModuleType:
    """Import mink, or raise :class:`~lac_casadi.errors.DependencyError` naming the install command."""
    try:
        import mink
    except ImportError as exc:
        raise DependencyError(f"mode 'mink' needs the optional extra [peers]: {INSTALL_PEERS} ({exc})") from None
    return mink


@dataclass(frozen=True)
class MinkSettings:
    """Costs and limits of the differential-IK step.

    Attributes:
        position_cost: Flange position task cost [1/m].
        orientation_cost: Flange orientation task cost [1/rad].
        posture_cost: Posture task cost per joint [1/rad] (towards the initial configuration).
        min_distance: Distance the collision limit keeps between capsule pairs [m].
        detection_distance: Pairs farther apart than this are not constrained [m].
        collision_gain: The limit's gain (mink's default 0.85).
        damping: Levenberg-Marquardt damping of the IK QP.
        solver: A qpsolvers backend (daqp ships with mink).
    """

    position_cost: float = 1.0
    orientation_cost: float = 1.0
    posture_cost: float = 1e-2
    min_distance: float = 0.05
    detection_distance: float = 0.15
    collision_gain: float = 0.85
    damping: float = 1e-3
    solver: str = "daqp"


@dataclass
class PeerStep:
    """The result of one peer update: a :class:`~lac_casadi.sim.planners.PlannerResult`.

    Attributes:
        q_traj: (1, nq) the q_d one update ahead [rad].
        success: The IK step was solved and is finite.
        status: ``"ok"``, or why not.
        wall_time: Seconds in the step [s].
        best_effort: Always ``False``: the IK step has no notion of unreachable targets.
        deadline_cut: Always ``False``: the IK step has no deadline.
    """

    q_traj: np.ndarray
    success: bool
    status: str
    wall_time: float
    best_effort: bool = False
    deadline_cut: bool = False


class MinkPlanner:
    """One mink differential-IK step per look-ahead update.

    Args:
        robot: The robot; its MJCF scene (without the bar) is mink's model.
        q_posture: Posture task target (nq,) [rad].
        settings: Costs and limits.
    """

    horizon = 1

    def __init__(self, robot: RobotModel, q_posture: np.ndarray, settings: MinkSettings | None = None):
        mink = require_mink()
        import mujoco
        import qpsolvers  # a dependency of mink: its QP backends raise qpsolvers' errors

        if robot.mjcf_path is None:
            raise InputError("mode 'mink' needs the robot's MuJoCo scene (mjcf_path)")
        self.robot, self.settings = robot, settings or MinkSettings()
        self._mink = mink
        # What a step may raise when its QP has no solution or is ill-posed (NaN targets, say).
        self._ik_errors = (mink.MinkError, qpsolvers.QPError)
        spec = mujoco.MjSpec.from_file(str(robot.mjcf_path))
        # The bar's free joint and its grasp welds are not the arms' to solve for.
        for eq in list(spec.equalities):
            spec.delete(eq)
        bar = spec.body("bar")
        if bar is not None:
            spec.delete(bar)
        self.model = spec.compile()
        m = self.model
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.joint_names]
        if min(jids) < 0 or m.nq != robot.nq:
            raise SpecError("mode 'mink': the MJCF's joints do not match the robot's arm joints")
        self._qadr = np.array([m.jnt_qposadr[j] for j in jids])
        s = self.settings
        self.frame_tasks = []
        for arm in robot.arms:
            kind = "site" if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, arm.flange_frame) >= 0 else "body"
            self.frame_tasks.append(
                mink.FrameTask(
                    arm.flange_frame, kind, position_cost=s.position_cost, orientation_cost=s.orientation_cost
                )
            )
        self.posture = mink.PostureTask(m, cost=s.posture_cost)
        q_full = np.zeros(m.nq)
        q_full[self._qadr] = robot.check_q(q_posture, "q_posture")
        self.posture.set_target(q_full)
        geoms = {c.name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, c.name) for c in robot.capsules}
        pairs = [([p.names[0]], [p.names[1]]) for p in robot.pairs if min(geoms[n] for n in p.names) >= 0]
        self.limits = [
            mink.ConfigurationLimit(m),
            mink.CollisionAvoidanceLimit(
                m,
                pairs,
                gain=s.collision_gain,
                minimum_distance_from_collisions=s.min_distance,
                collision_detection_distance=s.detection_distance,
            ),
        ]
        self.configuration = mink.Configuration(m)
        self.configuration.update(q_full)

    def plan(self, inputs: PlanInput, warm: PlannerResult | None) -> PeerStep:
        """:meth:`solve` towards the first of the update's targets (the :class:`~lac_casadi.sim.planners.Planner`
        interface); ``warm`` is unused: the IK carries its own configuration."""
        targets = list(zip(inputs.target_positions, inputs.target_rotations, inputs.target_twists, strict=True))
        return self.solve(inputs.q, targets, inputs.dt)

    def solve(self, q: np.ndarray, targets: list[tuple[np.ndarray, np.ndarray, np.ndarray]], dt: float) -> PeerStep:
        """One step of the IK configuration towards the flange targets one update ahead.

        As in mink's own examples, the IK integrates its own configuration
        (the commanded q_d), started at ``q_posture``; the measured ``q`` is
        only used to restart it if a step ever went non-finite.

        Args:
            q: Measured configuration (nq,) [rad].
            targets: ``[(p (n_arms, 3) [m], R (n_arms, 3, 3), v (n_arms, 6)), ...]``; the first's pose is used.
            dt: Update period [s].

        Never raises for a solver failure: a failed step is flagged not successful.
        """
        mink = self._mink
        t0 = time.perf_counter()
        p, R = targets[0][0], targets[0][1]
        try:
            if not np.all(np.isfinite(self.configuration.q)):
                q_full = np.zeros(self.model.nq)
                q_full[self._qadr] = np.clip(q, self.robot.lower, self.robot.upper)
                self.configuration.update(q_full)
            for a, task in enumerate(self.frame_tasks):
                task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(R[a]), p[a]))
            v = mink.solve_ik(
                self.configuration,
                [*self.frame_tasks, self.posture],
                dt,
                self.settings.solver,
                damping=self.settings.damping,
                limits=self.limits,
            )
            self.configuration.integrate_inplace(v, dt)
            q_next = self.configuration.q[self._qadr].copy()
            ok = bool(np.all(np.isfinite(q_next)))
            status = "ok" if ok else "non-finite step"
        except self._ik_errors as exc:  # an IK step without a solution keeps the last plan in the loop
            q_next, ok, status = np.full(self.robot.nq, np.nan), False, f"mink: {type(exc).__name__}: {exc}"
        return PeerStep(q_traj=q_next[None, :], success=ok, status=status, wall_time=time.perf_counter() - t0)
