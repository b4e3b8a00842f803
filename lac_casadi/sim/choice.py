"""What a run runs: its planner and that planner's solver, and which control loop steps it.

The generated solver and the compiled loop are used when they are built (or may be built
now); otherwise the in-process solver and the Python loop run, with a notice.
"""

from __future__ import annotations

import time
from pathlib import Path

import mujoco
import numpy as np

from ..codegen.loop_lib import build_loop, loop_entry
from ..codegen.registry import kind_for_mode, lookup_generated, make_solver
from ..control.impedance import ImpedanceController
from ..errors import BuildError, DependencyError, InputError
from ..nlp import LacProblem, ProblemConfig, Solver, SolverOptions, Weights
from ..robots.bundled import bundled_robot_spec
from ..robots.model import RobotModel
from .loops import CompiledLoop, ControlLoop, ExternalForce, PythonLoop, SampleHook
from .metrics import MetricsAccumulator
from .notices import MissingBuild, Notices
from .peers import MinkPlanner
from .planners import FaultyPlanner, LacPlanner, Planner, PlanSolver
from .scene import Scene
from .settings import RunSettings
from .targets import Targets

__all__ = ["make_loop", "make_planner", "pick_loop", "pick_solver", "planner_problem"]


def planner_problem(
    robot: RobotModel, settings: RunSettings, problem_config: ProblemConfig | None = None, timestep: float | None = None
) -> LacProblem:
    """The NLP that :func:`~lac_casadi.sim.simulate.simulate` solves for these settings (its horizon
    step is the update period).

    Args:
        robot: The robot.
        settings: The run's settings (its horizon and update rate).
        problem_config: Planner settings; horizon and dt come from ``settings``.
        timestep: The simulation step [s]; default: read from the robot's MJCF.
    """
    if timestep is None:
        timestep = float(mujoco.MjModel.from_xml_path(str(robot.mjcf_path)).opt.timestep)
    cfg = problem_config or ProblemConfig()
    dt = _step(settings, timestep)
    return LacProblem(robot, ProblemConfig(**{**cfg.__dict__, "horizon": settings.horizon, "dt": dt}))


def _step(settings: RunSettings, timestep: float) -> float:
    """The horizon step of a run's NLP: its update period, a whole number of simulation steps [s]."""
    return settings.planner_every(timestep) * timestep


def _in_process(problem: LacProblem, mode: str, notices: Notices, deadline: float | None) -> Solver:
    """The in-process solver of ``mode``; a deadline has no meaning there, which the notices say."""
    if deadline is not None:
        notices.add(f"the in-process solver of mode {mode!r} has no deadline: {1e3 * deadline:g} ms is not applied")
    return make_solver(problem, kind_for_mode(mode, generated=False), "horizon", generated=False)


def _robot_spec(problem: LacProblem) -> Path | None:
    """The robot's spec file, or ``None`` for the bundled robot (or a robot built without a spec)."""
    spec = problem.robot.spec
    if spec is None or Path(spec.path).resolve() == bundled_robot_spec().resolve():
        return None
    return spec.path


def pick_solver(problem: LacProblem, settings: RunSettings, notices: Notices) -> Solver:
    """The solver of ``settings.mode`` (not ``none`` or ``mink``) for ``problem``.

    ``sequential`` runs ``settings.sequential_method`` in-process. ``horizon`` and ``rti`` run
    their generated kind (:func:`~lac_casadi.codegen.registry.kind_for_mode`) when
    ``use_generated`` and it is in the cache, or is built now with ``build_generated``;
    otherwise their in-process kind, with a notice (a :class:`MissingBuild` when the build
    was only missing).
    """
    mode = settings.mode
    if mode == "sequential":
        return make_solver(problem, settings.sequential_method, "sequential", generated=False)
    deadline = None if settings.deadline_ms is None else 1e-3 * settings.deadline_ms
    if not settings.use_generated:
        return _in_process(problem, mode, notices, deadline)
    kind, out = kind_for_mode(mode, generated=True), settings.generated_dir
    options = SolverOptions(deadline=deadline)
    if lookup_generated(problem, kind, options, generated_dir=out):
        return make_solver(problem, kind, options=options, generated=True, generated_dir=out, log=False, progress=False)
    if not settings.build_generated:
        notices.missing(MissingBuild(kind, problem.horizon, problem.config.dt, _robot_spec(problem), out))
        return _in_process(problem, mode, notices, deadline)
    t0 = time.perf_counter()
    try:
        solver = make_solver(problem, kind, options=options, generated=True, generated_dir=out, log=False)
    except (BuildError, DependencyError) as exc:  # no compiler, say: the in-process solver still runs the loop
        notices.add(f"could not build the generated '{kind}' solver ({exc}); using the in-process one")
        return _in_process(problem, mode, notices, deadline)
    notices.add(
        f"built the generated '{kind}' solver for N = {problem.horizon}, dt = {problem.config.dt:g} s in "
        f"{time.perf_counter() - t0:.0f} s ({solver.build.directory}); later runs reuse it"
    )
    return solver


def _given_solver(solver: PlanSolver, settings: RunSettings, timestep: float) -> PlanSolver:
    """``solver``, checked to plan the run's horizon and step (no problem is built for the check)."""
    given, horizon, dt = solver.problem, settings.horizon, _step(settings, timestep)
    if given.horizon != horizon or abs(given.config.dt - dt) > 1e-12:
        raise InputError(
            f"the solver given plans N = {given.horizon} steps of {given.config.dt:g} s; this run needs "
            f"N = {horizon} steps of {dt:g} s (make it from planner_problem())"
        )
    return solver


def make_planner(
    robot: RobotModel,
    settings: RunSettings,
    q_init: np.ndarray,
    timestep: float,
    notices: Notices,
    *,
    weights: Weights,
    problem_config: ProblemConfig | None = None,
    solver: PlanSolver | None = None,
) -> tuple[Planner | None, ProblemConfig]:
    """The planner of ``settings.mode`` (``None`` for ``none``) and the problem settings it plans with.

    Args:
        robot: The robot.
        settings: The run's settings.
        q_init: (nq,) initial configuration [rad] (the mink peer's posture target).
        timestep: The simulation step [s].
        notices: Where solver choices are told.
        weights: The NLP's objective weights.
        problem_config: The NLP's settings; horizon and dt come from ``settings``.
        solver: A solver for the NLP modes instead of the one the settings pick.

    Raises:
        InputError: ``solver`` plans another horizon or step than the run's.
    """
    planner: Planner | None = None
    config = problem_config or ProblemConfig()
    if settings.mode == "mink":
        planner = MinkPlanner(robot, q_init)
    elif settings.mode != "none":
        if solver is None:
            chosen = pick_solver(planner_problem(robot, settings, problem_config, timestep), settings, notices)
        else:
            chosen = _given_solver(solver, settings, timestep)
        planner, config = LacPlanner(chosen, weights), chosen.problem.config
    if planner is not None and settings.faults is not None and settings.faults.rate > 0:
        planner = FaultyPlanner(planner, settings.faults, settings.budget_ms)
    return planner, config


def pick_loop(
    robot: RobotModel, settings: RunSettings, projector: str, python_only: str | None, notices: Notices
) -> Path | None:
    """The compiled loop library's folder for this run, or ``None`` for the Python loop.

    Args:
        robot: The robot.
        settings: Its ``loop``, ``use_generated``, ``build_generated`` and ``generated_dir``.
        projector: The controller's nullspace projector.
        python_only: What the run has that only the Python loop covers (``"the bar"``, say), or ``None``.
        notices: Where a build, a failed build or a refused ``loop="compiled"`` is told.
    """
    if settings.loop == "python" or (settings.loop == "auto" and not settings.use_generated):
        return None
    if python_only is not None:
        if settings.loop == "compiled":
            notices.add(f"the compiled control loop does not cover {python_only}; the Python loop runs instead")
        return None
    try:
        folder, built = loop_entry(robot, projector, settings.generated_dir)
        if not built:
            if not (settings.build_generated or settings.loop == "compiled"):
                return None
            t0 = time.perf_counter()
            folder = build_loop(robot, projector, settings.generated_dir, log=False, progress=False)
            notices.add(
                f"built the compiled control loop in {time.perf_counter() - t0:.0f} s ({folder}); later runs reuse it"
            )
    except (BuildError, DependencyError) as exc:  # no compiler, no MuJoCo headers: the Python loop still runs
        notices.add(f"could not build the compiled control loop ({exc}); the Python loop runs instead")
        return None
    return folder


def make_loop(
    robot: RobotModel,
    scene: Scene,
    ctrl: ImpedanceController,
    targets: Targets,
    settings: RunSettings,
    q_init: np.ndarray,
    q_d_step: np.ndarray,
    metrics: MetricsAccumulator,
    notices: Notices,
    *,
    steps: int,
    external_force: ExternalForce | None = None,
    on_sample: SampleHook | None = None,
) -> ControlLoop:
    """The control loop of this run: compiled when :func:`pick_loop` finds (or builds) it, else Python.

    Args: as :class:`~lac_casadi.sim.loops.PythonLoop`, and ``steps``, the run's control steps.
    """
    python_only = None
    if external_force is not None:
        python_only = "an external force"
    elif scene.holds_bar:
        python_only = "the bar"
    elif on_sample is not None:
        python_only = "a viewer or video hook"
    folder = pick_loop(robot, settings, ctrl.gains.projector, python_only, notices)
    common = (robot, scene, ctrl, targets, settings, q_init, q_d_step, metrics)
    if folder is None:
        return PythonLoop(*common, external_force=external_force, on_sample=on_sample)
    return CompiledLoop(folder, *common, steps=steps)
