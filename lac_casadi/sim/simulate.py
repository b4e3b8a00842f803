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
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin

from ..control.impedance import ControllerGains, ImpedanceController
from ..errors import LacError
from ..nlp import LacProblem, ProblemConfig, SolverOptions, Weights
from ..nlp.problem import PlanRequest
from ..robots.model import RobotModel
from ..tasks.trajectory import PoseTrajectory

__all__ = [
    "MODES",
    "FaultInjection",
    "Plan",
    "RunResult",
    "RunSettings",
    "planner_problem",
    "rate_limit_q_d",
    "scene_model",
    "simulate",
]

MODES = ("none", "sequential", "horizon", "rti", "mink")
# The generated solver of each planner mode: the banded Gauss-Newton SQP, converged or one step.
# Without it the modes fall back to CasADi's sqpmethod in-process (same NLP, same iterations).
GENERATED_KIND = {"horizon": "gn", "rti": "gn-rti"}
LOOPS = ("auto", "compiled", "python")


@dataclass(frozen=True)
class RunSettings:
    """How a run is scheduled.

    Attributes:
        duration: Simulated time [s].
        mode: One of :data:`MODES`.
        lac_rate: Look-ahead updates per second [Hz]; the horizon step is 1 / lac_rate.
        horizon: N.
        realtime: Apply each plan only after its measured solve time.
        budget_ms: A solve slower than this is discarded like a failure [ms]; ``None``: no budget.
        use_generated: Use a generated solver for ``horizon``/``rti`` when one is built.
        build_generated: Build the generated solver when it is not in the cache yet
            (about 25 s; what ``lac-casadi run`` does), instead of falling back.
        generated_dir: Where generated solvers are cached.
        sequential_method: The per-step solver of ``sequential`` (``"slsqp"`` is the method's own).
        distance_every: Control steps between two MuJoCo distance and manipulability samples.
        log_every: Control steps between two rows of the time-series log (the
            metrics still see every step); raise it for long runs.
        faults: Injected solver faults, for testing the fallback (``None``: none).
        loop: How the 1 kHz control steps run: ``"compiled"`` (the generated
            controller and loop of :mod:`lac_casadi.codegen.loop_lib`, one C call per
            stretch between planner events; built on first use like the solver
            when ``build_generated``), ``"python"`` (the reference loop), or
            ``"auto"``: compiled when ``use_generated`` and it is built (or
            ``build_generated``), else Python. Runs with an external force, the
            bar, or a viewer or video hook always use the Python loop. ``RunResult.loop`` says which ran.
    """

    duration: float = 5.0
    mode: str = "horizon"
    lac_rate: float = 100.0
    horizon: int = 10
    realtime: bool = False
    budget_ms: float | None = None
    use_generated: bool = True
    build_generated: bool = False
    generated_dir: str = "generated"
    sequential_method: str = "sqp"
    distance_every: int = 10
    log_every: int = 1
    faults: FaultInjection | None = None
    loop: str = "auto"

    def __post_init__(self):
        if self.loop not in LOOPS:
            raise LacError(f"RunSettings.loop = {self.loop!r}; use one of: {', '.join(LOOPS)}")
        if self.mode not in MODES:
            raise LacError(f"unknown mode {self.mode!r}; valid modes are: {', '.join(MODES)}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise LacError(f"RunSettings.duration = {self.duration!r}; it must be > 0 [s]")
        if not (math.isfinite(self.lac_rate) and self.lac_rate > 0):
            raise LacError(f"RunSettings.lac_rate = {self.lac_rate!r}; it must be > 0 [Hz]")
        for name in ("distance_every", "log_every", "horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise LacError(f"RunSettings.{name} = {v!r}; it must be an integer >= 1")
        if self.budget_ms is not None and not (math.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise LacError(f"RunSettings.budget_ms = {self.budget_ms!r}; it must be > 0 [ms] or None")


@dataclass(frozen=True)
class FaultInjection:
    """A test hook: make a fraction of the planner's solves fail, return NaN, or overrun.

    Attributes:
        rate: Fraction of solves hit, in [0, 1].
        kind: ``"fail"`` (flagged not successful), ``"nan"`` (a plan full of NaN
            flagged successful: the loop must catch it), ``"overrun"`` (the
            solve reports a wall time of 10x the budget, or 1 s without one),
            or ``"mixed"`` (each hit picks one of the three).
        seed: Seed of the faults' random draws.
    """

    rate: float = 0.1
    kind: str = "fail"
    seed: int = 0

    def __post_init__(self):
        if not (isinstance(self.rate, (int, float)) and 0.0 <= self.rate <= 1.0):
            raise LacError(f"FaultInjection.rate = {self.rate!r}; it must be in [0, 1]")
        if self.kind not in ("fail", "nan", "overrun", "mixed"):
            raise LacError(f"FaultInjection.kind = {self.kind!r}; use 'fail', 'nan', 'overrun' or 'mixed'")


class _FaultySolver:
    """Wraps a solver and corrupts a random fraction of its results (after they are computed)."""

    def __init__(self, solver, faults: FaultInjection, budget_ms: float | None):
        self.solver, self.faults, self.budget_ms = solver, faults, budget_ms
        self.rng = np.random.default_rng(faults.seed)
        self.horizon = getattr(solver, "horizon", None)
        self.injected = 0

    def solve(self, *args, **kwargs):
        import dataclasses

        res = self.solver.solve(*args, **kwargs)
        if self.rng.random() >= self.faults.rate:
            return res
        self.injected += 1
        kind = self.faults.kind
        if kind == "mixed":
            kind = ("fail", "nan", "overrun")[int(self.rng.integers(3))]
        if kind == "fail":
            extra = {"best_effort": False} if hasattr(res, "best_effort") else {}
            return dataclasses.replace(res, success=False, status="injected fault: failed", **extra)
        if kind == "nan":
            return dataclasses.replace(res, q_traj=np.full_like(res.q_traj, np.nan), success=True)
        over = 10 * self.budget_ms / 1e3 if self.budget_ms is not None else 1.0
        return dataclasses.replace(res, wall_time=max(res.wall_time, over))


class Plan:
    """A piecewise-linear q_d(t) through knots; held constant outside them."""

    def __init__(self, times: np.ndarray, values: np.ndarray):
        self.times, self.values = np.asarray(times, dtype=float), np.asarray(values, dtype=float)

    def __call__(self, t: float) -> np.ndarray:
        ts = self.times
        if t <= ts[0]:
            return self.values[0].copy()
        if t >= ts[-1]:
            return self.values[-1].copy()
        k = int(np.searchsorted(ts, t, side="right")) - 1
        s = (t - ts[k]) / (ts[k + 1] - ts[k])
        return (1 - s) * self.values[k] + s * self.values[k + 1]


# A step beyond the rate limit by more than this factor is clamped (loop.c's LAC_QD_RATE_SLACK).
QD_RATE_SLACK = 1.0 + 1e-9


def rate_limit_q_d(q_d: np.ndarray, previous: np.ndarray, max_step: np.ndarray) -> tuple[np.ndarray, bool]:
    """The applied q_d: ``q_d`` moved at most ``max_step`` from the q_d applied at the step before.

    Per joint j, ``previous[j] + clip(q_d[j] - previous[j], -max_step[j], max_step[j])`` where the
    step exceeds ``max_step[j]`` by more than the factor :data:`QD_RATE_SLACK` (a plan that runs at
    its limit reaches it up to rounding, which is not a jump); a joint the clip leaves alone keeps
    ``q_d[j]`` itself (not ``previous + (q_d - previous)``,
    which can differ in the last bit), so q_d is the plan's exactly wherever the limit is
    idle. The compiled loop (``lac_rate_limit`` in ``codegen/loop.c``) does the same
    operations, bit for bit.

    Args:
        q_d: (nq,) the plan's q_d at this step [rad].
        previous: (nq,) the q_d applied at the step before (q_init before the first) [rad].
        max_step: (nq,) the largest change in one step [rad]; ``inf`` for no limit.

    Returns:
        ``(q_d, limited)``: the applied q_d (nq,) [rad], and whether the limit changed it.
    """
    delta = q_d - previous
    lim = max_step * QD_RATE_SLACK
    above, below = delta > lim, delta < -lim
    if not (above.any() or below.any()):
        return q_d, False
    return np.where(above, previous + max_step, np.where(below, previous - max_step, q_d)), True


@dataclass
class RunResult:
    """Metrics, time series and notices of one run."""

    metrics: dict
    log: dict
    notices: list = field(default_factory=list)
    stopped_early: str | None = None
    failures: list = field(default_factory=list)  # (t [s], status) of every discarded solve
    extra: dict = field(default_factory=dict)  # scenario-specific figures, e.g. the bar's internal force
    loop: str = "python"  # which control loop ran: "python" or "compiled"


def planner_problem(
    robot: RobotModel, settings: RunSettings, problem_config: ProblemConfig | None = None, timestep: float | None = None
) -> LacProblem:
    """The NLP that :func:`simulate` solves for these settings (its horizon step is the update period).

    Args:
        timestep: The simulation step [s]; default: read from the robot's MJCF.
    """
    if timestep is None:
        timestep = float(mujoco.MjModel.from_xml_path(str(robot.mjcf_path)).opt.timestep)
    every = max(1, int(round(1.0 / (settings.lac_rate * timestep))))
    cfg = problem_config or ProblemConfig()
    return LacProblem(robot, ProblemConfig(**{**cfg.__dict__, "horizon": settings.horizon, "dt": every * timestep}))


def _pick_solver(problem: LacProblem, settings: RunSettings, notices: list):
    mode = settings.mode
    if mode == "sequential":
        return problem.solver(settings.sequential_method, "sequential")
    kind = GENERATED_KIND[mode]
    if settings.use_generated:
        from ..codegen import load_solver, lookup

        if lookup(problem, kind, SolverOptions(), out=settings.generated_dir) is not None:
            return load_solver(problem, kind, SolverOptions(), out=settings.generated_dir, log=False, progress=False)
        if settings.build_generated:
            t0 = time.perf_counter()
            try:
                solver = load_solver(problem, kind, SolverOptions(), out=settings.generated_dir, log=False)
            except LacError as exc:  # no compiler, say: the in-process solver still runs the loop
                notices.append(f"could not build the generated '{kind}' solver ({exc}); using the in-process one")
                return problem.solver("sqp" if mode == "horizon" else "rti", "horizon")
            notices.append(
                f"built the generated '{kind}' solver for N = {problem.horizon}, dt = {problem.config.dt:g} s in "
                f"{time.perf_counter() - t0:.0f} s ({solver.build.directory}); later runs reuse it"
            )
            return solver
        from ..robots.bundled import bundled_robot_spec

        spec = getattr(problem.robot, "spec", None)
        robot_arg = "" if abs(problem.config.dt - 0.01) < 1e-12 else f" --dt {problem.config.dt:g}"
        if spec is not None and Path(spec.path).resolve() != bundled_robot_spec().resolve():
            robot_arg += f" --robot {spec.path}"
        notices.append(
            f"no generated '{kind}' solver for N = {problem.horizon} in {settings.generated_dir}/; using the "
            f"in-process one (build it with `lac-casadi generate --horizon {problem.horizon} --solver {kind}"
            f"{robot_arg}`)"
        )
    return problem.solver("sqp" if mode == "horizon" else "rti", "horizon")


def _sample_all(trajectory, ts: np.ndarray):
    """(p, R, v) of the trajectory at every time of ``ts``; one ``sample`` call per time for
    trajectory objects that have no vectorised ``sample_many``."""
    if hasattr(trajectory, "sample_many"):
        return trajectory.sample_many(ts)
    rows = [trajectory.sample(float(t)) for t in ts]
    return tuple(np.array([r[k] for r in rows]) for k in range(3))


def _pick_loop(robot, settings: RunSettings, ctrl, external_force, attach_bar, on_sample, notices: list):
    """The compiled control loop's constructor for this run, or ``None`` for the Python loop."""
    if settings.loop == "python" or (settings.loop == "auto" and not settings.use_generated):
        return None
    why = None
    if external_force is not None:
        why = "an external force"
    elif attach_bar:
        why = "the bar"
    elif on_sample is not None:
        why = "a viewer or video hook"
    if why is not None:
        if settings.loop == "compiled":
            notices.append(f"the compiled control loop does not cover {why}; the Python loop runs instead")
        return None
    from ..codegen.loop_lib import GeneratedLoop, build_loop, loop_entry

    try:
        projector = ctrl.gains.projector
        folder, built = loop_entry(robot, projector, settings.generated_dir)
        if not built:
            if not (settings.build_generated or settings.loop == "compiled"):
                return None
            t0 = time.perf_counter()
            folder = build_loop(robot, projector, settings.generated_dir, log=False, progress=False)
            notices.append(
                f"built the compiled control loop in {time.perf_counter() - t0:.0f} s ({folder}); later runs reuse it"
            )
    except LacError as exc:  # no compiler, no MuJoCo headers: the Python loop still runs
        notices.append(f"could not build the compiled control loop ({exc}); the Python loop runs instead")
        return None
    return lambda *args, **kwargs: GeneratedLoop(folder, *args, **kwargs)


def simulate(
    robot: RobotModel,
    trajectory: PoseTrajectory,
    q_init: np.ndarray,
    settings: RunSettings,
    *,
    weights: Weights | None = None,
    gains: ControllerGains | None = None,
    problem_config: ProblemConfig | None = None,
    external_force=None,
    attach_bar: bool = False,
    progress=None,
    on_sample=None,
    solver=None,
) -> RunResult:
    """Run the closed loop.

    Args:
        robot: The robot (its ``mjcf_path`` is simulated; its Pinocchio model is the controller's).
        trajectory: Desired flange poses.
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
    """
    if robot.mjcf_path is None:
        raise LacError("the robot has no MuJoCo scene (mjcf_path); give a robot loaded from a description")
    q_init = robot.check_q(q_init, "q_init")
    weights = weights or Weights()
    notices: list[str] = []
    for arm in robot.arms:
        if len(arm.joints) == 6 and settings.mode != "none":
            notices.append(
                f"arm {arm.name} has 6 joints: its nullspace is empty, so the planner cannot move it "
                "without leaving the flange pose; its q_d only follows the pose"
            )
    m = scene_model(robot, attach_bar)
    d = mujoco.MjData(m)
    jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.joint_names]
    qa = np.array([m.jnt_qposadr[j] for j in jids])
    va = np.array([m.jnt_dofadr[j] for j in jids])
    act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in robot.joint_names])
    if np.any(act < 0):
        raise LacError("the MJCF lacks a motor for every arm joint")
    d.qpos[qa] = q_init
    mujoco.mj_forward(m, d)
    ctrl = ImpedanceController(robot, gains)
    bar_weld = bar_body = -1
    if attach_bar:
        _attach_bar(m, d, robot)
        bar_weld = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"{robot.arms[0].name}_grasp")
        bar_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "bar")
    bar_force = []

    geom = {c.name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, c.name) for c in robot.capsules}
    pair_geoms = [(geom[p.names[0]], geom[p.names[1]]) for p in robot.pairs if min(geom[n] for n in p.names) >= 0]
    fromto = np.zeros(6)

    dt_sim = float(m.opt.timestep)
    steps = int(round(settings.duration / dt_sim))
    every = max(1, int(round(1.0 / (settings.lac_rate * dt_sim))))
    dt_lac = every * dt_sim
    given_solver, problem, solver, peer = solver, None, None, None
    if settings.mode == "mink":
        from .peers import MinkPlanner

        peer = MinkPlanner(robot, q_init)
    elif settings.mode != "none":
        problem = planner_problem(robot, settings, problem_config, dt_sim)
        if given_solver is None:
            solver = _pick_solver(problem, settings, notices)
        else:
            solver, given = given_solver, given_solver.problem
            if given.horizon != problem.horizon or abs(given.config.dt - problem.config.dt) > 1e-12:
                raise LacError(
                    f"the solver given plans N = {given.horizon} steps of {given.config.dt:g} s; this run needs "
                    f"N = {problem.horizon} steps of {problem.config.dt:g} s (make it from planner_problem())"
                )
            problem = given
    if settings.faults is not None and settings.faults.rate > 0:
        if solver is not None:
            solver = _FaultySolver(solver, settings.faults, settings.budget_ms)
        if peer is not None:
            peer = _FaultySolver(peer, settings.faults, settings.budget_ms)
            peer.horizon = 1
    # The safety rate limit of the applied q_d [rad per control step], and the planned speed's
    # reference for qd_velocity_ratio_max: the planner's velocity fraction of the model's limits.
    run_config = problem.config if problem is not None else (problem_config or ProblemConfig())
    velocity_fraction = run_config.velocity_fraction
    v_max = np.asarray(robot.velocity_limit, dtype=float)
    has_limit = np.isfinite(v_max) & (v_max > 0)
    q_d_step = np.where(has_limit, v_max, np.inf) * velocity_fraction * dt_sim
    q_d_prev = q_init.copy()
    ratio_max = 0.0
    plan = Plan([0.0], [q_init])
    pending: tuple[float, Plan] | None = None
    history = [q_init.copy(), q_init.copy(), q_init.copy()]
    last_good = None

    n_arms = len(robot.arms)
    log = {k: [] for k in ("t", "q", "q_d", "tau", "tau_null", "pos_err", "rot_err")}
    slow = {k: [] for k in ("t", "min_distance", "mu")}
    solve_ms, failures = [], []
    counts = {"clip": 0, "violations": 0, "best_effort": 0, "rate_limited": 0}
    lo, hi = robot.lower, robot.upper
    min_margin = np.inf
    pe_max, pe_sq, rot_max, n_steps = np.zeros(n_arms), np.zeros(n_arms), 0.0, 0
    min_dist, min_mu, bar_force_max = np.inf, np.inf, 0.0
    stopped = None
    bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
    jac_arms = [(robot.frame_id(a.flange_frame), robot.v_index[robot.arm_slice(a.name)]) for a in robot.arms]
    # The targets of every control step and of every horizon step, sampled once: the horizon
    # step k of the update at step i is control step i + k * every.
    n_plan = problem.horizon if problem is not None else (peer.horizon if peer is not None else 0)
    n_targets = steps + n_plan * every + 1
    tp, tR, tv = _sample_all(trajectory, np.arange(n_targets) * dt_sim)
    fast = _pick_loop(robot, settings, ctrl, external_force, attach_bar, on_sample, notices)
    wall0 = time.perf_counter()

    offsets, knots = every * np.arange(1, n_plan + 1), dt_lac * np.arange(n_plan + 1)

    def unstable(q, dq, t):
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))) or d.warning[bad_qacc].number > 0:
            # MuJoCo resets the state when its accelerations blow up; either way the run is over.
            return (
                f"simulation became unstable (NaN or diverging state) at t = {t:.3f} s; the log up to "
                "there is saved. Lower the gains or the time step"
            )
        return None

    def update(i: int, t: float, q: np.ndarray) -> None:
        """One look-ahead update at control step i (the plan, or a pending one with realtime)."""
        nonlocal plan, pending, history, last_good, ratio_max
        history = history[1:] + [plan(t)]
        idx = i + offsets
        if peer is not None:
            res = peer.solve(q, [(tp[j], tR[j], tv[j]) for j in idx], dt_lac)
        else:
            # The inputs are valid by construction (finite state, validated trajectory).
            req = PlanRequest(q.copy(), np.array(history), tp[idx], tR[idx])
            res = solver.solve(req, weights, warm=last_good, skip_checks=True, evaluate=False)
        solve_ms.append(1e3 * res.wall_time)
        over = settings.budget_ms is not None and 1e3 * res.wall_time > settings.budget_ms
        # A best-effort plan (converged, but the targets are out of reach) is still the best
        # nullspace reference there is: it is applied, and counted.
        usable = res.success or getattr(res, "best_effort", False)
        counts["best_effort"] += bool(getattr(res, "best_effort", False)) and usable and not over
        if usable and not over and np.all(np.isfinite(res.q_traj)):
            new = Plan(t + knots, np.concatenate([history[-1][None], res.q_traj]))
            speed = np.abs(np.diff(new.values, axis=0))[:, has_limit] / np.diff(new.times)[:, None]
            if speed.size:
                ratio_max = max(ratio_max, float(np.max(speed / (v_max[has_limit] * velocity_fraction))))
            last_good = res
            if settings.realtime:
                pending = (t + res.wall_time, new)
            else:
                plan = new
        elif over:
            failures.append((t, f"over budget ({1e3 * res.wall_time:.2f} ms)"))
        elif usable:
            failures.append((t, f"non-finite plan discarded ({res.status})"))
        else:
            failures.append((t, res.status))

    planner = solver is not None or peer is not None

    def begin(i: int):
        """The start of control step i: the state, the stability check, a plan that became ready, a
        planner update. ``(t, q, dq)``, or ``None`` when the run is over (``stopped`` says why)."""
        nonlocal stopped, plan, pending
        t = i * dt_sim
        q, dq = d.qpos[qa].copy(), d.qvel[va].copy()
        stopped = unstable(q, dq, t)
        if stopped:
            return None
        if pending is not None and t >= pending[0]:
            plan, pending = pending[1], None
        # With realtime, a planner still busy with the last solve skips this update (one planner thread).
        if planner and i % every == 0 and pending is None:
            update(i, t, q)
        return t, q, dq

    if fast is not None:
        na12 = np.concatenate([tp, np.transpose(tR, (0, 1, 3, 2)).reshape(n_targets, n_arms, 9)], axis=2)
        loop = fast(
            robot, m, d, qa, va, act, pair_geoms, ctrl.gain_vector(), robot.effort_limit, dt_sim,
            na12.reshape(n_targets, 12 * n_arms), tv.reshape(n_targets, 6 * n_arms),
            -(-steps // settings.log_every), -(-steps // settings.distance_every),
            settings.log_every, settings.distance_every, q_init=q_init, q_d_step=q_d_step,
        )  # fmt: skip
        d.xfrc_applied[:] = 0
        shown = None
        i = 0
        while i < steps:
            if begin(i) is None:
                break
            # Run the control steps up to the next planner event in C.
            nxt = min(steps, (i // 100 + 1) * 100)
            if planner:
                nxt = min(nxt, (i // every + 1) * every)
            if pending is not None:
                k = max(i + 1, int(math.ceil(pending[0] / dt_sim)) - 1)
                while k * dt_sim < pending[0]:
                    k += 1
                nxt = min(nxt, k)
            if shown is not plan:
                loop.set_plan(plan.times, plan.values)
                shown = plan
            code = loop.run(i, nxt)
            if code:
                t_stop = loop.stop_step * dt_sim
                stopped = (
                    unstable(np.full(1, np.nan), np.zeros(1), t_stop)
                    if code == 1
                    else f"the controller produced non-finite torques at t = {t_stop:.3f} s (NaN in the state or "
                    "the targets); the log up to there is saved"
                )
                break
            if progress is not None:
                for j in range(i, nxt):
                    if j % 100 == 0:
                        progress(j / steps)
            i = nxt
        from ..codegen import loop as loop_lib

        acc = loop.acc
        counts["clip"], counts["violations"] = int(acc[loop_lib.ACC_CLIP]), int(acc[loop_lib.ACC_VIOL])
        n_steps, counts["rate_limited"] = int(acc[loop_lib.ACC_STEPS]), int(acc[loop_lib.ACC_QDLIM])
        min_margin, rot_max = float(acc[loop_lib.ACC_MARGIN]), float(acc[loop_lib.ACC_ROT])
        pe = loop_lib.ACC_PEMAX
        pe_max, pe_sq = acc[pe : pe + n_arms].copy(), acc[pe + n_arms : pe + 2 * n_arms].copy()
        n_log, n_sample = int(acc[loop_lib.ACC_NLOG]), int(acc[loop_lib.ACC_NSAMPLE])
        loop.close()
        log = {k: v[:n_log].copy() for k, v in loop.log.items()}
        st, sd, sJ = (loop.samples[k][:n_sample] for k in ("t", "d", "J"))
        mus = np.zeros((n_sample, n_arms))
        for a, arm in enumerate(robot.arms):
            Ja = np.transpose(sJ[:, robot.arm_slice(arm.name), :], (0, 2, 1))
            s = np.linalg.svd(Ja, compute_uv=False)
            mus[:, a] = s[:, -1] / s[:, 0]
        if n_sample:
            min_dist, min_mu = float(sd.min()), float(mus.min())
            every_slow = max(settings.log_every, settings.distance_every)
            keep = np.rint(st / dt_sim).astype(int) % every_slow == 0
            slow = {"t": st[keep], "min_distance": sd[keep], "mu": mus[keep]}
    for i in range(steps if fast is None else 0):
        begun = begin(i)
        if begun is None:
            break
        t, q, dq = begun
        q_d, limited = rate_limit_q_d(plan(t), q_d_prev, q_d_step)
        counts["rate_limited"] += limited
        q_d_prev = q_d
        out = ctrl.compute(q, dq, tp[i], tR[i], q_d, tv[i])
        tau = out.tau
        if not np.all(np.isfinite(tau)):
            stopped = (
                f"the controller produced non-finite torques at t = {t:.3f} s (NaN in the state or the "
                "targets); the log up to there is saved"
            )
            break
        d.ctrl[act] = tau
        d.xfrc_applied[:] = 0
        if external_force is not None:
            push = external_force(t)
            if push is not None:
                body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, push[0])
                d.xfrc_applied[body, :3] = push[1]
        counts["clip"] += out.clipped
        counts["violations"] += bool(np.any(q < lo - 1e-9) or np.any(q > hi + 1e-9))
        min_margin = min(min_margin, float(np.min(np.minimum(q - lo, hi - q))))
        pe_max = np.maximum(pe_max, out.position_error)
        pe_sq += np.square(out.position_error)
        rot_max = max(rot_max, float(np.max(out.orientation_error)))
        n_steps += 1
        if i % settings.log_every == 0:
            for k, v in (
                ("t", t),
                ("q", q),
                ("q_d", q_d),
                ("tau", tau),
                ("tau_null", out.tau_null),
                ("pos_err", out.position_error),
                ("rot_err", out.orientation_error),
            ):
                log[k].append(v)
        if i % settings.distance_every == 0:
            dist, segments = np.inf, []
            for g1, g2 in pair_geoms:
                dist = min(dist, mujoco.mj_geomDistance(m, d, g1, g2, 1.0, fromto))
                segments.append(fromto.copy())
            if on_sample is not None:
                on_sample(m, d, t, segments)
            mus = []
            for fid, cols in jac_arms:  # the controller has just updated the kinematics at q
                J = pin.getFrameJacobian(ctrl.model, ctrl.data, fid, pin.LOCAL_WORLD_ALIGNED)[:, cols]
                s = np.linalg.svd(J, compute_uv=False)
                mus.append(s[-1] / s[0])
            min_dist, min_mu = min(min_dist, dist), min(min_mu, min(mus))
            if i % max(settings.log_every, settings.distance_every) == 0:
                slow["t"].append(t)
                slow["min_distance"].append(dist)
                slow["mu"].append(mus)
        mujoco.mj_step(m, d)
        if bar_weld >= 0:
            # translational force of the left grasp weld, along the bar's axis: the squeeze between the arms
            rows = np.flatnonzero(
                (d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (d.efc_id[: d.nefc] == bar_weld)
            )[:3]
            axis = d.xmat[bar_body].reshape(3, 3)[:, 0]
            f_bar = float(d.efc_force[rows] @ axis) if len(rows) == 3 else 0.0
            bar_force_max = max(bar_force_max, abs(f_bar))
            if i % settings.log_every == 0:
                bar_force.append(f_bar)
        if progress is not None and i % 100 == 0:
            progress(i / steps)
    wall = time.perf_counter() - wall0
    arrays = {k: np.array(v) for k, v in log.items()}
    arrays.update({f"sample_{k}": np.array(v) for k, v in slow.items()})
    arrays["solve_ms"] = np.array(solve_ms)
    if bar_weld >= 0:
        arrays["bar_force"] = np.array(bar_force)
    sim_time = n_steps * dt_sim
    nan = float("nan")
    metrics = {
        "min_distance_m": float(min_dist) if np.isfinite(min_dist) else nan,
        "position_rms_m": float(np.max(np.sqrt(pe_sq / n_steps))) if n_steps else nan,
        "position_max_m": float(pe_max.max()) if n_steps else nan,
        "orientation_max_rad": rot_max if n_steps else nan,
        "min_mu": float(min_mu) if np.isfinite(min_mu) else nan,
        "min_limit_margin_rad": float(min_margin),
        "limit_violations": int(counts["violations"]),
        "torque_clip_steps": int(counts["clip"]),
        "solve_ms_median": float(np.median(solve_ms)) if solve_ms else 0.0,
        "solve_ms_p99": float(np.percentile(solve_ms, 99)) if solve_ms else 0.0,
        "failed_solves": len(failures),
        "best_effort_solves": int(counts["best_effort"]),
        # The fastest planned joint speed over velocity_fraction * v_max, over every plan accepted
        # (applied, or pending with realtime); <= 1 when the planner met its limits.
        "qd_velocity_ratio_max": float(ratio_max),
        # Control steps in which the rate limit changed q_d (a jump at a plan switch, say).
        "qd_rate_limited_steps": int(counts["rate_limited"]),
        "real_time_factor": float(sim_time / wall) if wall > 0 else float("inf"),
    }
    extra = {}
    for wrapped in (solver, peer):
        if isinstance(wrapped, _FaultySolver):
            extra["injected_faults"] = wrapped.injected
    if bar_weld >= 0:
        extra["bar_internal_force_max_n"] = float(bar_force_max)
    return RunResult(
        metrics=metrics,
        log=arrays,
        notices=notices,
        stopped_early=stopped,
        failures=failures,
        extra=extra,
        loop="python" if fast is None else "compiled",
    )


def scene_model(robot: RobotModel, attach_bar: bool = False) -> mujoco.MjModel:
    """The MuJoCo model a run simulates: the robot's MJCF, with the bar parked unless it is attached.

    A parked bar keeps its place (gravity compensated, its contacts off) instead of resting on
    the floor through four contacts, which cost about 30 % of each ``mj_step``; it touches
    nothing, so the arms move exactly as beside a resting bar.
    """
    spec = mujoco.MjSpec.from_file(str(robot.mjcf_path))
    bar = spec.body("bar")
    if bar is not None and not attach_bar:
        bar.gravcomp = 1.0
        for geom in bar.geoms:
            geom.contype = geom.conaffinity = 0
    return spec.compile()


def _attach_bar(m, d, robot: RobotModel) -> None:
    """Place the bar on the left grasp pose and activate both grasp welds."""
    bar = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "bar")
    if bar < 0:
        raise LacError("the MJCF has no body 'bar'")
    weld = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"{robot.arms[0].name}_grasp")
    flange = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.arms[0].flange_frame)
    rel_pos, rel_quat = m.eq_data[weld, 3:6], m.eq_data[weld, 6:10]
    R_f = d.xmat[flange].reshape(3, 3)
    R_rel = np.zeros(9)
    mujoco.mju_quat2Mat(R_rel, rel_quat)
    pos = d.xpos[flange] + R_f @ rel_pos
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (R_f @ R_rel.reshape(3, 3)).ravel())
    adr = m.jnt_qposadr[m.body_jntadr[bar]]
    d.qpos[adr : adr + 3] = pos
    d.qpos[adr + 3 : adr + 7] = quat
    for arm in robot.arms:
        e = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"{arm.name}_grasp")
        d.eq_active[e] = 1
    mujoco.mj_forward(m, d)
