"""The closed loop: MuJoCo at 1 kHz, the impedance controller, and the look-ahead planner in its nullspace.

Every control step (the MJCF's 1 ms) reads q, dq from MuJoCo, computes the
torques of :class:`~lac_casadi.control.impedance.ImpedanceController` and steps the
simulation. Every ``1 / lac_rate`` seconds the planner solves for the next N
desired configurations (its horizon step equals its period); q_d(t) is the
plan interpolated linearly between its knots at the control rate. The control
steps between two planner events run either in Python (the reference) or, by
default when it is built, in one call to the compiled loop of
:mod:`lac_casadi.codegen.loop_lib` (the same law, generated; tested against it).

Modes: ``none`` (q_d held at the initial configuration: a plain impedance
controller), ``sequential`` (Algorithm 1), ``horizon`` (one NLP; the generated
solver when one is built, else in-process, with a notice), ``rti``, and
``mink`` (the peer baseline of :mod:`lac_casadi.sim.peers`: one differential-IK
step per update, with the same controller and metrics). With ``realtime`` a
new plan takes effect only after its measured solve time has passed in
simulation time; until then the previous plan is used, and a planner still
busy at the next update skips it. A best-effort plan (converged, but the
targets are out of reach) is applied and counted. A failed solve, or one over the time budget,
keeps the last good plan (it is a function of time, so it carries on shifted)
and is counted; the loop never stops because of the solver.

The planned motion respects the joint velocity limits between its knots (the NLP bounds
each horizon step), but a plan that takes effect later than the time it was computed from
(``realtime``) can make q_d jump at the switch. The applied q_d therefore passes a safety
rate limit (:func:`rate_limit_q_d`) in both loops: per control step it moves at most
``velocity_fraction * v_max * dt`` from the q_d applied at the step before.

The parts: :mod:`~lac_casadi.sim.settings`, :mod:`~lac_casadi.sim.scene`,
:mod:`~lac_casadi.sim.plan`, :mod:`~lac_casadi.sim.planners` (and :mod:`~lac_casadi.sim.peers`),
:mod:`~lac_casadi.sim.schedule`, :mod:`~lac_casadi.sim.loops`, :mod:`~lac_casadi.sim.metrics`,
:mod:`~lac_casadi.sim.choice` (what runs) and :mod:`~lac_casadi.sim.notices`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..control.impedance import ControllerGains, ImpedanceController
from ..errors import InputError
from ..nlp import ProblemConfig, Weights
from ..robots.model import RobotModel
from .choice import make_loop, make_planner, planner_problem
from .loops import ControlLoop, ExternalForce, LoopRecord, SampleHook, unstable_message
from .metrics import MetricsAccumulator
from .notices import MissingBuild, Notices
from .plan import Plan, VelocityLimits, rate_limit_q_d
from .planners import FaultyPlanner, Planner, PlanSolver
from .scene import Scene, SceneEdit, scene_model
from .schedule import PROGRESS_EVERY, PlanSchedule
from .settings import GENERATED_KIND, LOOPS, MODES, FaultInjection, RunSettings
from .targets import PoseSampler, Targets

__all__ = [
    "GENERATED_KIND",
    "LOOPS",
    "MODES",
    "FaultInjection",
    "Plan",
    "RunResult",
    "RunSettings",
    "SceneEdit",
    "planner_problem",
    "rate_limit_q_d",
    "scene_model",
    "simulate",
]

# f(fraction of the run done), called every PROGRESS_EVERY control steps.
Progress = Callable[[float], None]


@dataclass
class RunResult:
    """Metrics, time series and notices of one run.

    Attributes:
        metrics: metrics.json's ``metrics``.
        log: The time series (``t``, ``q``, ``q_d``, ``tau``, ``tau_null``, ``pos_err``, ``rot_err``,
            ``sample_t``, ``sample_min_distance``, ``sample_mu``, ``solve_ms``, with the bar ``bar_force``).
        notices: What the user should know about the run, as text.
        stopped_early: Why the run stopped before its end, or ``None``.
        failures: ``(t [s], status)`` of every discarded solve.
        extra: Scenario-specific figures, e.g. the bar's internal force.
        loop: Which control loop ran: ``"python"`` or ``"compiled"``.
        missing_builds: The generated solvers the run found no build of (also among ``notices``).
        plans: ``(t of the update [s], plan)`` of every plan the run accepted, as solved (before
            any blending at its switch), with ``simulate(keep_plans=True)``; else empty.
    """

    metrics: dict[str, float | int]
    log: dict[str, np.ndarray]
    notices: list[str] = field(default_factory=list)
    stopped_early: str | None = None
    failures: list[tuple[float, str]] = field(default_factory=list)
    extra: dict[str, float | int] = field(default_factory=dict)
    loop: str = "python"
    missing_builds: list[MissingBuild] = field(default_factory=list)
    plans: list[tuple[float, Plan]] = field(default_factory=list)


def _start(robot: RobotModel, q_init: np.ndarray, settings: RunSettings) -> tuple[np.ndarray, Notices]:
    """The checked initial configuration, and the notices a run of this robot starts with."""
    if robot.mjcf_path is None:
        raise InputError("the robot has no MuJoCo scene (mjcf_path); give a robot loaded from a description")
    q_init = robot.check_q(q_init, "q_init")
    notices = Notices()
    for arm in robot.arms:
        if len(arm.joints) == 6 and settings.mode != "none":
            notices.add(
                f"arm {arm.name} has 6 joints: its nullspace is empty, so the planner cannot move it "
                "without leaving the flange pose; its q_d only follows the pose"
            )
    return q_init, notices


def _drive(
    loop: ControlLoop, schedule: PlanSchedule, scene: Scene, steps: int, progress: Progress | None
) -> str | None:
    """Run the control steps, stretch by stretch between planner events; ``None``, or why the run stopped."""
    i = 0
    while i < steps:
        q, dq = scene.state()
        if scene.diverged(q, dq):
            # MuJoCo resets the state when its accelerations blow up; either way the run is over.
            return unstable_message(i * scene.dt)
        schedule.begin(i, q)
        nxt = schedule.next_event(i, steps)
        stopped = loop.run(i, nxt, schedule.plan)
        if stopped is not None:
            return stopped
        if progress is not None:
            for j in range(i, nxt):
                if j % PROGRESS_EVERY == 0:
                    progress(j / steps)
        i = nxt
    return None


def _result(
    record: LoopRecord,
    metrics: MetricsAccumulator,
    notices: Notices,
    planner: Planner | None,
    *,
    dt: float,
    wall: float,
    stopped: str | None,
    loop: str,
) -> RunResult:
    """The run's result from the loop's record, the metrics of ``dt`` [s] steps run in ``wall`` seconds,
    and the notices."""
    log = {**record.log, **{f"sample_{k}": v for k, v in record.samples.items()}}
    log["solve_ms"] = np.array(metrics.solve_ms)
    extra: dict[str, float | int] = {}
    if isinstance(planner, FaultyPlanner):
        extra["injected_faults"] = planner.injected
    if record.bar_force is not None:
        log["bar_force"] = record.bar_force
        extra["bar_internal_force_max_n"] = record.bar_force_max
    return RunResult(
        metrics=metrics.metrics(dt, wall), log=log, notices=notices.texts, stopped_early=stopped,
        failures=metrics.failures, extra=extra, loop=loop, missing_builds=notices.missing_builds,
    )  # fmt: skip


def simulate(
    robot: RobotModel,
    trajectory: PoseSampler,
    q_init: np.ndarray,
    settings: RunSettings,
    *,
    weights: Weights | None = None,
    gains: ControllerGains | None = None,
    problem_config: ProblemConfig | None = None,
    external_force: ExternalForce | None = None,
    attach_bar: bool = False,
    progress: Progress | None = None,
    on_sample: SampleHook | None = None,
    solver: PlanSolver | None = None,
    scene_edit: SceneEdit | None = None,
    keep_plans: bool = False,
) -> RunResult:
    """Run the closed loop.

    Args:
        robot: The robot (its ``mjcf_path`` is simulated; its Pinocchio model is the controller's).
        trajectory: Desired flange poses (a :class:`~lac_casadi.sim.targets.Trajectory` is sampled
            in one batch; anything with ``sample(t)`` one time at a time).
        q_init: Initial configuration (nq,) [rad]; the robot starts at rest there.
        settings: Scheduling.
        weights: Objective weights of the planner.
        gains: Controller gains.
        problem_config: Planner settings; horizon and dt come from ``settings``. Its
            ``velocity_fraction`` (that of the given solver's problem, with ``solver``) also
            sets the applied q_d's rate limit, in every mode (:func:`rate_limit_q_d`).
        external_force: ``f(t) -> (body_name, force (3,) [N]) or None``: a disturbance.
        attach_bar: Place the bar between the flanges and activate the grasp welds.
        progress: ``f(fraction)`` called every simulated 0.1 s.
        on_sample: ``f(model, data, t, segments)`` called at every distance
            sample with the closest segment (6,) of each capsule pair: for a
            viewer or a video.
        solver: The planner's :class:`~lac_casadi.nlp.Solver` for the modes ``horizon``,
            ``rti`` and ``sequential``, instead of the one the settings pick; its problem
            must have the run's horizon and time step (:func:`planner_problem`).
        scene_edit: ``f(model)``, changing the simulated MuJoCo model in place before the run
            reads it (for measurements: zero joint damping or armature, no actuator limits, a
            smaller timestep). Both loops step the edited model, and its timestep is the
            control step. The controller's own model (Pinocchio) is not edited.
        keep_plans: Return every accepted plan in :attr:`RunResult.plans` (for ``run --mcap``).
    """
    q_init, notices = _start(robot, q_init, settings)
    scene = Scene(robot, q_init, attach_bar, scene_edit)
    ctrl = ImpedanceController(robot, gains)
    dt, every, steps = scene.dt, settings.planner_every(scene.dt), int(round(settings.duration / scene.dt))
    planner, config = make_planner(
        robot, settings, q_init, dt, notices, weights=weights or Weights(), problem_config=problem_config, solver=solver
    )
    limits = VelocityLimits(np.asarray(robot.velocity_limit, dtype=float), config.velocity_fraction, dt)
    metrics = MetricsAccumulator(len(robot.arms))
    # The targets of every control step and of every horizon step, sampled once: the horizon
    # step k of the update at step i is control step i + k * every.
    n_plan = planner.horizon if planner is not None else 0
    targets = Targets.sample(trajectory, steps + n_plan * every + 1, dt)
    schedule = PlanSchedule(
        planner, q_init, every, dt, targets, limits,
        realtime=settings.realtime, budget_ms=settings.budget_ms, metrics=metrics, blend=settings.blend_switches,
        keep_plans=keep_plans,
    )  # fmt: skip
    loop = make_loop(
        robot, scene, ctrl, targets, settings, q_init, limits.q_d_step, metrics, notices,
        steps=steps, external_force=external_force, on_sample=on_sample,
    )  # fmt: skip
    wall0 = time.perf_counter()
    stopped = _drive(loop, schedule, scene, steps, progress)
    record = loop.finish()
    wall = time.perf_counter() - wall0
    result = _result(record, metrics, notices, planner, dt=dt, wall=wall, stopped=stopped, loop=loop.name)
    result.plans = schedule.plans
    return result
