"""``lac-casadi bench``: solve times of the formulations and solvers, against SLSQP in the same run.

A kinematic closed-loop rollout (each plan's first step is executed exactly)
of warm-started updates: the flange targets move from the home pose to a pose
where, left alone, the upper arms end up 2 cm apart, so the collision term
has work to do. Each entry reports the median, p95 and p99 wall time per
update (measured in Python around the solver call, so it includes the call
overhead), the mean iterations, the mean closed-loop cost (the weighted cost
of the executed steps), the smallest executed inter-arm distance, and its
speed-up over the SLSQP baseline (ratio of medians, same process). For the
generated Gauss-Newton solvers it also splits each update into stage
evaluations, QP and the rest, as measured inside the C call.

Two further checks run on the same instances:

* agreement: every update the converged ``gn`` solver saw is solved again by
  in-process Ipopt from the same initial guess to a tight tolerance; the
  largest relative cost difference shows both reach the same local optimum;
* scaling (``--horizons``): the ``gn`` and ``gn-rti`` update times against N;
* closed loop: MuJoCo runs of the ``collision`` scenario with the compiled loop
  (:func:`closed_loop_figures`): the real-time factors of the horizon mode and of RTI
  at 1 kHz, realtime against instant plans, and the Ipopt agreement on the updates of
  the closed loop (where the collision term is active, unlike most bench updates);
* worst case (``--worst-case-updates``, :func:`worst_case`): the tail of the ``gn``
  solver's update times (p99, p99.9, max) over many warm-started N = 10 updates of two
  rollouts, the bench's own motion and one where joint bounds and velocity limits bind
  (:func:`binding_start_and_targets`).
"""

from __future__ import annotations

import json
import operator
import re
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import LacError
from ..nlp import LacProblem, ProblemConfig, SolverOptions, Weights, interpolated_targets, rollout
from ..robots.model import load_robot

__all__ = [
    "BenchEntry",
    "BenchReport",
    "UpdateRecords",
    "WorstCase",
    "run_bench",
    "machine_reference_ms",
    "binding_start_and_targets",
    "bench_cycle_targets",
    "plan_binding",
    "stats_reader",
    "worst_case",
    "worst_case_summary",
    "HOME",
    "ELBOWS_CLOSE",
    "TARGETS",
]

HOME = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0])
# The left arm of a configuration whose upper arms are 2 cm apart (right arm mirrored).
ELBOWS_CLOSE = np.array([-0.392874, 1.694395, 0.624663, -1.113512, 0.00018, 1.4099, 0.0])
_MIRROR = np.array([-1, 1, -1, 1, -1, 1, -1])
DEFAULT_ENTRIES = (
    "slsqp-sequential",
    "ipopt-horizon",
    "sqp-generated",
    "rti-generated",
    "gn-portable",
    "gn-generated",
    "gn-rti-generated",
)
# The speed targets: converged median/p99, RTI median [ms], speed-up over SLSQP, agreement with
# Ipopt (relative cost), RTI closed-loop cost against converged, and N_max / N_min time growth.
TARGETS = {
    "converged_median_ms": 1.0,
    "converged_p99_ms": 2.0,
    "converged_speedup": 200.0,
    "ipopt_rel_cost": 1e-6,
    "rti_median_ms": 0.25,
    "rti_cost_ratio": 1.10,
    "scaling_ratio": 10.0,
    "realtime_change": 0.05,
    "rtf_horizon": 10.0,
    "rtf_rti": 1.0,
    # worst case of the gn solver over many N = 10 updates (wall: around the whole solve call)
    "worst_c_max_ms": 1.0,
    "worst_wall_p999_ms": 0.6,
    "worst_converged_median_ms": 0.3,
    "worst_binding_fraction": 0.0,  # strictly above: the binding rollout exercises the active set
}


@dataclass(frozen=True)
class BenchEntry:
    """One line of the bench table. The ``c_*`` split is NaN for solvers that do not report it."""

    name: str
    median_ms: float
    p95_ms: float
    p99_ms: float
    mean_iterations: float
    mean_cost: float
    min_distance: float
    success_rate: float
    speedup_vs_slsqp: float
    c_total_ms: float = float("nan")  # median time inside the C call
    c_eval_ms: float = float("nan")  # median time in stage evaluations
    c_qp_ms: float = float("nan")  # median time in the QPs
    mean_qp_iterations: float = float("nan")
    mean_evaluations: float = float("nan")  # full stage evaluations per update (+ cost-only ones)


@dataclass
class BenchReport:
    """Everything one bench run measured."""

    horizon: int
    updates: int
    entries: list[BenchEntry]
    agreement: dict = field(default_factory=dict)  # gn against Ipopt on the gn instances
    closed_loop: dict = field(default_factory=dict)  # the MuJoCo runs: real-time factors, agreement
    machine: dict = field(default_factory=dict)  # machine_reference_ms() at the start and after each part
    scaling: list[dict] = field(default_factory=list)  # per N: gn and gn-rti medians
    checks: list[dict] = field(default_factory=list)  # each target: name, value, op, limit, met
    worst_case: dict = field(default_factory=dict)  # worst_case().summary: per rollout and overall


def _dual(arm: np.ndarray) -> np.ndarray:
    """Dual-arm configuration: the left arm as given, the right arm its mirror image."""
    return np.concatenate([arm, arm * _MIRROR])


def bench_start_and_targets(problem: LacProblem, duration: float = 1.0):
    """The bench's start configuration and target trajectory."""
    return _dual(HOME), interpolated_targets(problem, _dual(HOME), _dual(ELBOWS_CLOSE), duration)


class _Recorder:
    """Wraps a generated gn backend: keeps every (x0, p) it was given and the C-side statistics."""

    def __init__(self, backend):
        self.backend, self.calls, self.stats = backend, [], []
        self._solve = backend.solve
        backend.solve = self

    def __call__(self, x0, p, lam_x0=None):
        x0, p = np.array(x0, dtype=float), np.array(p, dtype=float)
        out = self._solve(x0, p, lam_x0)
        self.calls.append((x0, p, np.array(out[0], dtype=float)))
        s = self.backend.last_stats
        self.stats.append(
            (s.t_total, s.t_eval, s.t_qp, s.qp_iterations, s.evaluations + s.cost_evaluations, s.iterations)
        )
        return out


def _makers(problem: LacProblem, out):
    from ..codegen import load_solver
    from ..codegen.build import PORTABLE_FLAGS

    def gen(kind, **kw):
        return lambda: load_solver(problem, kind, SolverOptions(), out=out, **kw)

    return {
        "slsqp-sequential": lambda: problem.solver("slsqp", "sequential"),
        "ipopt-horizon": lambda: problem.solver("ipopt", "horizon"),
        "sqp-horizon": lambda: problem.solver("sqp", "horizon"),
        "rti-horizon": lambda: problem.solver("rti", "horizon"),
        "sqp-generated": gen("sqp"),
        "rti-generated": gen("rti"),
        "ipopt-generated": gen("ipopt"),
        "gn-generated": gen("gn"),
        "gn-rti-generated": gen("gn-rti"),
        "gn-portable": gen("gn", flags=PORTABLE_FLAGS),
        "gn-rti-portable": gen("gn-rti", flags=PORTABLE_FLAGS),
    }


def _entry(name, run, baseline, rec) -> BenchEntry:
    ms = 1e3 * run.wall_times
    med = float(np.median(ms))
    extra = {}
    if rec is not None and rec.stats:
        st = np.array(rec.stats)
        extra = {
            "c_total_ms": float(np.median(st[:, 0]) * 1e3),
            "c_eval_ms": float(np.median(st[:, 1]) * 1e3),
            "c_qp_ms": float(np.median(st[:, 2]) * 1e3),
            "mean_qp_iterations": float(st[:, 3].mean()),
            "mean_evaluations": float(st[:, 4].mean()),
        }
    return BenchEntry(
        name=name,
        median_ms=med,
        p95_ms=float(np.percentile(ms, 95)),
        p99_ms=float(np.percentile(ms, 99)),
        mean_iterations=float(run.iterations.mean()),
        mean_cost=float(run.closed_loop_costs.mean()),
        min_distance=run.executed_min_distance,
        success_rate=run.success_rate,
        speedup_vs_slsqp=(baseline / med) if baseline else float("nan"),
        **extra,
    )


def ipopt_agreement(problem: LacProblem, calls, limit: int | None = None) -> dict:
    """Re-solve recorded (x0, p) instances with in-process Ipopt (tol 1e-10) and compare the costs.

    Returns the largest and median relative cost difference (gn - Ipopt) / |Ipopt|
    of the converged gn solutions ``calls`` carries as (x0, p, x_gn).
    """
    from ..nlp.solvers import horizon_reference

    fns = problem.horizon_functions()
    ref = horizon_reference(problem, SolverOptions(tol=1e-10, max_iter=500, warm_start=False), "lac_bench_ref")
    rel, failed, precision = [], 0, 0
    if limit is not None and len(calls) > limit:  # spread over the whole run
        calls = [calls[i] for i in np.linspace(0, len(calls) - 1, limit).round().astype(int)]
    for x0, p, x_gn in calls:
        x_ref, _, _, status, ok, _ = ref.solve(x0, p)
        # From a start that is already optimal to ~1e-11, Ipopt at tol 1e-10 often ends with
        # "search direction too small": it stopped at its precision limit, not a failure.
        precision += status == "Search_Direction_Becomes_Too_Small"
        failed += not ok and status != "Search_Direction_Becomes_Too_Small"
        f_ref, f_gn = float(fns.cost(x_ref, p)), float(fns.cost(x_gn, p))
        rel.append((f_gn - f_ref) / max(abs(f_ref), 1e-12))
    rel = np.array(rel)
    return {
        "instances": len(rel),
        "ipopt_failed": failed,
        "ipopt_precision_limit": precision,
        "max_rel_cost_diff": float(np.abs(rel).max()) if len(rel) else float("nan"),
        "median_rel_cost_diff": float(np.median(np.abs(rel))) if len(rel) else float("nan"),
        "gn_lower_than_ipopt": int(np.sum(rel < 0)),
    }


def machine_reference_ms() -> float:
    """Median time of a fixed pure-Python workload [ms]: how fast the machine is right now.

    Shared virtual machines change speed by up to 1.8x within minutes (seen here); the bench
    prints this at its start and after each part, so that figures from different parts, or
    different runs, can be read against the machine's state at the time.
    """
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        s = 0
        for i in range(200_000):
            s += i * i
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def run_bench(
    horizon: int = 10,
    updates: int = 200,
    *,
    out: str | Path = "generated",
    entries: tuple[str, ...] = DEFAULT_ENTRIES,
    horizons: tuple[int, ...] = (),
    scaling_updates: int = 100,
    scaling_rounds: int = 3,
    agreement_instances: int = 100,
    closed_loop: bool = True,
    worst_case_updates: int = 10_000,
    progress=print,
) -> BenchReport:
    """Run the bench.

    Args:
        horizon: N of the main table.
        updates: Warm-started updates per solver.
        out: Cache folder of the generated solvers.
        entries: Solvers of the main table; the first is the baseline the speed-ups divide by.
        horizons: N values of the scaling table (empty: no scaling table).
        scaling_updates: Updates per solver and N in the scaling table, per round.
        scaling_rounds: Interleaved rounds of the scaling table.
        agreement_instances: How many of the gn updates Ipopt re-solves.
        closed_loop: Also measure the closed-loop targets (:func:`closed_loop_figures`).
        worst_case_updates: Warm-started N = 10 updates of the ``gn`` solver's worst case
            (:func:`worst_case`); 0 skips it.
    """
    say = progress or (lambda *a: None)
    problem = LacProblem(load_robot(), ProblemConfig(horizon=horizon))
    q0, targets = bench_start_and_targets(problem)
    makers = _makers(problem, out)
    unknown = [e for e in entries if e not in makers]
    if unknown:
        raise LacError(f"unknown bench solver(s) {', '.join(unknown)}; valid: {', '.join(makers)}")
    if worst_case_updates < 0 or worst_case_updates == 1:
        raise LacError(f"worst_case_updates = {worst_case_updates}: give 0 (skip) or at least 2 (one per rollout)")
    if worst_case_updates:  # built first, so that a solver without the stats it needs fails before the table
        prob_wc = problem
        if horizon != WORST_CASE_HORIZON:
            prob_wc = LacProblem(problem.sym, ProblemConfig(horizon=WORST_CASE_HORIZON))
        wc_solver = _makers(prob_wc, out)["gn-generated"]()
        stats_reader(wc_solver.last_stats, WORST_CASE_STATS)
    report = BenchReport(horizon, updates, [])
    report.machine["start_ms"] = machine_reference_ms()
    baseline, gn_calls = None, None
    for name in entries:
        solver = makers[name]()
        rec = _Recorder(solver._backend) if hasattr(solver._backend, "last_stats") else None
        t0 = time.perf_counter()
        run = rollout(problem, solver, q0, targets, updates)
        med = float(np.median(run.wall_times)) * 1e3
        baseline = baseline if baseline is not None else med
        report.entries.append(_entry(name, run, baseline, rec))
        if name == "gn-generated" and rec is not None:
            gn_calls = rec.calls
        say(f"  {name}: {updates} updates in {time.perf_counter() - t0:.1f} s")
    report.machine["after_table_ms"] = machine_reference_ms()
    if gn_calls:
        t0 = time.perf_counter()
        report.agreement = ipopt_agreement(problem, gn_calls, agreement_instances)
        say(f"  agreement with Ipopt: {report.agreement['instances']} instances in {time.perf_counter() - t0:.1f} s")
    if worst_case_updates:
        t0 = time.perf_counter()
        report.worst_case = worst_case(prob_wc, wc_solver, worst_case_updates).summary
        report.machine["after_worst_case_ms"] = machine_reference_ms()
        say(f"  worst case: {worst_case_updates} gn updates in {time.perf_counter() - t0:.1f} s")
    # The N values are measured in interleaved rounds (each a full rollout), so that a change
    # of the machine's speed during the bench (seen here: up to 1.8x) falls on all of them alike.
    runs = {}
    for n in horizons:
        prob_n = LacProblem(problem.sym, ProblemConfig(horizon=n))
        q0n, targets_n = bench_start_and_targets(prob_n)
        for kind in ("gn", "gn-rti"):
            solver = _makers(prob_n, out)[f"{kind}-generated"]()
            runs[n, kind] = (prob_n, q0n, targets_n, solver, _Recorder(solver._backend), [])
    for _ in range(scaling_rounds if horizons else 0):
        for prob_n, q0n, targets_n, solver, _rec, results in runs.values():
            results.extend(rollout(prob_n, solver, q0n, targets_n, scaling_updates).results)
    for n in horizons:
        row = {"horizon": n}
        for kind in ("gn", "gn-rti"):
            *_, rec, results = runs[n, kind]
            wall = np.array([r.wall_time for r in results])
            row[f"{kind}_median_ms"] = float(np.median(wall) * 1e3)
            row[f"{kind}_c_median_ms"] = float(np.median(np.array(rec.stats)[:, 0]) * 1e3)
            row[f"{kind}_mean_iterations"] = float(np.mean([r.iterations for r in results]))
            row[f"{kind}_success_rate"] = float(np.mean([r.success for r in results]))
        report.scaling.append(row)
        say(f"  N = {n}: gn {row['gn_median_ms']:.3f} ms, gn-rti {row['gn-rti_median_ms']:.3f} ms")
    report.machine["after_scaling_ms"] = machine_reference_ms()
    if closed_loop and "gn-generated" in entries:
        t0 = time.perf_counter()
        report.closed_loop = closed_loop_figures(out, agreement_instances)
        report.machine["after_closed_loop_ms"] = machine_reference_ms()
        say(f"  closed loop: {time.perf_counter() - t0:.1f} s")
    report.checks = _checks(report)
    return report


def closed_loop_figures(out, agreement_instances: int = 100, scenario: str = "collision") -> dict:
    """The closed-loop targets, from MuJoCo runs of a scenario (compiled loop, generated solvers).

    * ``horizon``: ``run --mode horizon`` (1 kHz control, LAC at the scenario's rate): real-time factor;
    * ``rti_1khz``: ``run --mode rti --lac-rate 1000``: real-time factor;
    * ``realtime``: the horizon run with each plan applied after its measured solve time: its
      minimum distance and largest position error against the instant run's;
    * ``agreement``: Ipopt re-solves updates the gn solver saw in a recorded horizon run.
    """
    from ..codegen import load_solver
    from ..sim.simulate import RunSettings, planner_problem, simulate
    from ..tasks.scenarios import load_scenario

    robot = load_robot()
    sc = load_scenario(scenario, robot=robot)

    def run(mode, lac_rate=None, realtime=False, solver=None):
        settings = RunSettings(
            duration=sc.duration,
            mode=mode,
            lac_rate=lac_rate or sc.lac_rate,
            horizon=sc.horizon,
            realtime=realtime,
            build_generated=True,
            generated_dir=str(out),
        )
        if solver == "record":
            prob = planner_problem(robot, settings)
            solver = load_solver(prob, "gn", out=out, log=False, progress=False)
            solver.recorder = _Recorder(solver._backend)
        res = simulate(
            robot, sc.trajectory, sc.q_init, settings, weights=sc.weights, gains=sc.gains, attach_bar=sc.bar,
            solver=solver,
        )  # fmt: skip
        return res, solver

    figures = {"scenario": scenario}
    run("horizon")  # builds what is missing, so the timed runs below compile nothing
    run("rti", 1000.0)
    for key, args in (("horizon", ("horizon",)), ("rti_1khz", ("rti", 1000.0))):
        res, _ = run(*args)
        figures[key] = {
            "real_time_factor": res.metrics["real_time_factor"],
            "solve_ms_median": res.metrics["solve_ms_median"],
            "min_distance_m": res.metrics["min_distance_m"],
            "position_max_m": res.metrics["position_max_m"],
            "failed_solves": res.metrics["failed_solves"],
            "loop": res.loop,
        }
    rt, _ = run("horizon", realtime=True)
    inst = figures["horizon"]
    figures["realtime"] = {
        "min_distance_m": rt.metrics["min_distance_m"],
        "position_max_m": rt.metrics["position_max_m"],
        "min_distance_change": rt.metrics["min_distance_m"] / inst["min_distance_m"] - 1.0,
        "position_max_change": rt.metrics["position_max_m"] / inst["position_max_m"] - 1.0,
    }
    rec_res, solver = run("horizon", solver="record")
    figures["agreement"] = ipopt_agreement(solver.problem, solver.recorder.calls, agreement_instances)
    return figures


# --- worst case -----------------------------------------------------------------------------

WORST_CASE_HORIZON = 10
# The last_stats fields each worst-case update records, in this order.
WORST_CASE_STATS = ("t_total", "iterations", "qp_iterations", "qp_active", "qp_status")
BINDING_TOLERANCE = 1e-9  # [rad] a plan this close to a joint bound or a velocity limit lies on it


def stats_reader(stats, names: tuple[str, ...]):
    """A function that returns the fields ``names`` of the ctypes struct ``stats``, as the last solve left them.

    The names are looked up in ``type(stats)._fields_`` once, here, so that a missing field
    is an error before the first update rather than a silent default inside the loop.

    Args:
        stats: A solver's ``last_stats`` (the struct its C library writes into), or ``None``.
        names: Field names.

    Returns:
        ``read() -> tuple`` of the fields' current values, in the order of ``names``.

    Raises:
        LacError: ``stats`` is ``None`` (not a generated gn solver) or lacks one of the fields.
    """
    if stats is None:
        raise LacError("the worst-case bench needs a generated gn solver (it reads last_stats); this one has none")
    present = [f[0] for f in type(stats)._fields_]
    missing = [n for n in names if n not in present]
    if missing:
        raise LacError(
            f"the solver's last_stats ({type(stats).__name__}) lacks {', '.join(map(repr, missing))}; "
            f"its fields are {', '.join(present)}. Rebuild the solver with this version of lac_casadi, "
            "or skip the worst-case section (`lac-casadi bench --worst-case-updates 0`)"
        )
    get = operator.attrgetter(*names)
    return (lambda: (get(stats),)) if len(names) == 1 else (lambda: get(stats))


def plan_binding(q_traj, q_last_command, lower, upper, max_step, tol: float = BINDING_TOLERANCE):
    """Whether a plan lies on a joint bound or a velocity limit, from the plan alone (numpy).

    The velocity limits constrain the steps ``|q_k - q_{k-1}| <= max_step``, k = 1..N, with
    q_0 the last command (:meth:`LacProblem.max_step`).

    Args:
        q_traj: (N, nq) plan [rad].
        q_last_command: (nq,) the last command, q_0 [rad].
        lower, upper: (nq,) joint bounds [rad].
        max_step: (nq,) largest step per horizon step [rad] (``inf``: none).
        tol: Distance that counts as on the limit [rad].

    Returns:
        ``(at_bound, at_velocity_limit, beyond_velocity_limit)``: some q_k lies within ``tol``
        of a bound; some step's size lies within ``tol`` of ``max_step``; some step exceeds
        ``max_step`` by more than ``tol`` (a solver that does not enforce the limits).
    """
    q = np.asarray(q_traj, dtype=float)
    steps = np.abs(np.diff(q, axis=0, prepend=np.asarray(q_last_command, dtype=float)[None]))
    at_bound = bool(np.any((np.abs(q - lower) <= tol) | (np.abs(upper - q) <= tol)))
    excess = steps - max_step  # -inf for a joint without a limit
    return at_bound, bool(np.any(np.abs(excess) <= tol)), bool(np.any(excess > tol))


def bench_cycle_targets(problem: LacProblem, duration: float = 1.0, hold: float = 0.5):
    """The bench's motion (:func:`bench_start_and_targets`) there and back, repeated.

    Over ``duration`` [s] to the elbows-close pose, held for ``hold`` [s], back over
    ``duration``, held, and so on (period 2 (duration + hold)), so that a long rollout keeps
    moving instead of holding the end pose after the first second.
    """
    q0, forth = bench_start_and_targets(problem, duration)
    back = interpolated_targets(problem, _dual(ELBOWS_CLOSE), q0, duration)
    half = duration + hold

    def target(t: float):
        phase = t % (2 * half)
        return forth(phase) if phase < half else back(phase - half)

    return q0, target


def _path_targets(problem: LacProblem, q_path, period: float):
    """Flange targets that are the FK poses of the periodic joint path ``q_path(t)``, memoised per instant."""
    fks = [problem.sym.fk(arm.flange_frame) for arm in problem.robot.arms]
    cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def target(t: float):
        phase = round(t % period, 9)  # the rollout samples a grid: its instants repeat every period
        if phase not in cache:
            poses = [fk(q_path(phase)) for fk in fks]
            cache[phase] = (
                np.array([np.asarray(p).ravel() for p, _ in poses]),
                np.array([np.asarray(R) for _, R in poses]),
            )
        return cache[phase]

    return target


def binding_start_and_targets(problem: LacProblem, *, overshoot: float = np.radians(0.5), speed_factor: float = 2.0):
    """Start and targets of a rollout in which joint bounds and velocity limits bind.

    The targets are the flange poses of a joint-space path (the problem's own FK), period 2 s:

    * 0.0-0.3 s: the left elbow (joint 4) moves from 10 deg inside its lower bound to
      ``overshoot`` [rad] beyond it (cosine profile, below its velocity limit);
    * 0.3-1.0 s: held there, while the right arm swings joints 1 and 2 through one sine
      period of 0.5 s (0.4-0.9 s) whose peak joint speeds are ``speed_factor`` times the
      velocity limits (``LacProblem.max_step() / dt``);
    * 1.0-1.3 s: the elbow returns; 1.4-1.9 s: the left arm swings the same way.

    The elbow angle of the iiwa is fixed by the flange pose (the shoulder-wrist distance),
    so the held targets put it on its bound: a target exactly at the bound would be held
    about 3e-4 rad inside by the joint-limit band of eq. 9, hence the small overshoot, which
    moves the flange by a few mm (within ``pose_tolerance``); every other target is exactly
    reachable. During the swings the targets need joint speeds above the limits.

    Returns:
        ``(q_start, target)``: the start at rest [rad] and ``target(t) -> (p, R)``.
    """
    lower, _ = problem.bounds()
    n_arm = len(HOME)
    start_arm = HOME.copy()
    start_arm[3] = lower[3] + np.radians(10.0)
    q_start = _dual(start_arm)
    to_limit = np.zeros_like(q_start)
    to_limit[3] = lower[3] - overshoot - q_start[3]
    speed = problem.max_step() / problem.config.dt  # [rad/s]
    omega = 2 * np.pi / 0.5  # [rad/s] one swing period of 0.5 s
    swing = np.where(np.isfinite(speed), speed_factor * speed / omega, 0.0)
    swings = []
    for first in (n_arm, 0):  # right arm, then left
        a = np.zeros_like(q_start)
        a[first : first + 2] = swing[first : first + 2]
        swings.append(a)

    def ramp(s: float) -> float:
        return 0.5 - 0.5 * np.cos(np.pi * min(max(s, 0.0), 1.0))

    def pulse(t: float, t0: float) -> float:
        return float(np.sin(omega * (t - t0))) if t0 <= t <= t0 + 0.5 else 0.0

    def q_path(t: float) -> np.ndarray:
        elbow = ramp(t / 0.3) - ramp((t - 1.0) / 0.3)
        return q_start + elbow * to_limit + pulse(t, 0.4) * swings[0] + pulse(t, 1.4) * swings[1]

    return q_start, _path_targets(problem, q_path, 2.0)


@dataclass(frozen=True)
class UpdateRecords:
    """Per-update records of warm-started updates, one row each, in order.

    Attributes:
        wall_s: Seconds of each whole ``Solver.solve`` call (``time.perf_counter``) [s].
        c_total_s: ``last_stats.t_total`` of the same call, measured inside C [s].
        converged: The solver converged and the plan passed the solver's checks (a
            best-effort plan, whose target is out of reach, counts as converged).
        best_effort: Converged, but the position error exceeds the pose tolerance.
        statuses: The status text of each update.
        iterations: SQP iterations.
        qp_iterations: QP iterations, summed over the SQP iterations.
        qp_active: Active constraints (joint bounds or velocity limits) at the last QP's solution.
        qp_status: The last QP's status (0: optimal).
        plan_at_bound, plan_at_velocity_limit, plan_beyond_velocity_limit: :func:`plan_binding`
            of the returned plan.
    """

    wall_s: np.ndarray
    c_total_s: np.ndarray
    converged: np.ndarray
    best_effort: np.ndarray
    statuses: tuple[str, ...]
    iterations: np.ndarray
    qp_iterations: np.ndarray
    qp_active: np.ndarray
    qp_status: np.ndarray
    plan_at_bound: np.ndarray
    plan_at_velocity_limit: np.ndarray
    plan_beyond_velocity_limit: np.ndarray

    @classmethod
    def concatenate(cls, parts) -> UpdateRecords:
        """The records of several runs, one after the other."""
        parts = list(parts)
        return cls(
            **{
                name: (sum((p.statuses for p in parts), ()) if name == "statuses" else
                       np.concatenate([getattr(p, name) for p in parts]))
                for name in cls.__dataclass_fields__
            }
        )  # fmt: skip


class _TimedSolver:
    """Stands in for the solver in :func:`~lac_casadi.nlp.rollout`: each update is the control
    loop's fast-path call, timed whole, with its C statistics and the plan's binding recorded."""

    def __init__(self, solver, read_stats, limits):
        self.solver, self.read_stats, self.limits = solver, read_stats, limits
        self.rows, self.outcomes = [], []

    def solve(self, request, weights=None, warm=None, *, skip_checks=False):
        t0 = time.perf_counter()
        result = self.solver.solve(request, weights, warm=warm, skip_checks=skip_checks, evaluate=False)
        wall = time.perf_counter() - t0
        if warm is not None:  # a rollout's first update starts cold: not a warm-started update
            self.rows.append(
                (wall, *self.read_stats(), *plan_binding(result.q_traj, request.q_commanded[-1], *self.limits))
            )
            self.outcomes.append((result.success or result.best_effort, result.best_effort, result.status))
        return result

    def records(self) -> UpdateRecords:
        names = ("wall", *WORST_CASE_STATS, "at_bound", "at_velocity_limit", "beyond_velocity_limit")
        col = dict(zip(names, np.array(self.rows, dtype=float).reshape(-1, len(names)).T))
        converged, best_effort, statuses = zip(*self.outcomes) if self.outcomes else ((), (), ())
        return UpdateRecords(
            wall_s=col["wall"],
            c_total_s=col["t_total"],
            converged=np.array(converged, dtype=bool),
            best_effort=np.array(best_effort, dtype=bool),
            statuses=tuple(statuses),
            iterations=col["iterations"].astype(int),
            qp_iterations=col["qp_iterations"].astype(int),
            qp_active=col["qp_active"].astype(int),
            qp_status=col["qp_status"].astype(int),
            plan_at_bound=col["at_bound"].astype(bool),
            plan_at_velocity_limit=col["at_velocity_limit"].astype(bool),
            plan_beyond_velocity_limit=col["beyond_velocity_limit"].astype(bool),
        )


def _status_kind(status: str) -> str:
    """A status text with its numbers elided, so that failures of one kind count together."""
    return re.sub(r"[-+]?\d+(\.\d*)?([eE][-+]?\d+)?", "#", status)


def worst_case_summary(records: UpdateRecords) -> dict:
    """Statistics of a set of updates: the tail of the times, failures, iterations, binding.

    Percentiles interpolate linearly between order statistics (``numpy.percentile``'s
    default); ``p99_9`` is the 99.9th percentile. Times in ms.
    """
    n = len(records.wall_s)
    if n == 0:
        raise LacError("worst_case_summary() needs at least one update")
    wall, c_total, ok = 1e3 * records.wall_s, 1e3 * records.c_total_s, records.converged
    failures = Counter(_status_kind(s) for s, good in zip(records.statuses, ok) if not good)
    binding = records.plan_at_bound | records.plan_at_velocity_limit
    return {
        "updates": n,
        "wall_ms": {
            "median": float(np.median(wall)),
            "p99": float(np.percentile(wall, 99)),
            "p99_9": float(np.percentile(wall, 99.9)),
            "max": float(wall.max()),
        },
        "c_total_ms": {
            "median": float(np.median(c_total)),
            "p99_9": float(np.percentile(c_total, 99.9)),
            "max": float(c_total.max()),
        },
        "converged_wall_median_ms": float(np.median(wall[ok])) if ok.any() else float("nan"),
        "converged_c_median_ms": float(np.median(c_total[ok])) if ok.any() else float("nan"),
        "failures": int(n - ok.sum()),
        "failure_statuses": dict(failures.most_common()),
        "best_effort": int(records.best_effort.sum()),
        "iterations": {"mean": float(records.iterations.mean()), "max": int(records.iterations.max())},
        "qp_iterations": {"mean": float(records.qp_iterations.mean()), "max": int(records.qp_iterations.max())},
        "qp_active_fraction": float(np.mean(records.qp_active > 0)),
        "qp_not_optimal": int(np.sum(records.qp_status != 0)),
        "plan_at_bound_fraction": float(records.plan_at_bound.mean()),
        "plan_at_velocity_limit_fraction": float(records.plan_at_velocity_limit.mean()),
        "plan_binding_fraction": float(binding.mean()),
        "plan_beyond_velocity_limit_fraction": float(records.plan_beyond_velocity_limit.mean()),
    }


@dataclass(frozen=True)
class WorstCase:
    """What :func:`worst_case` measured.

    Attributes:
        records: The per-update records of each rollout: ``"bench"`` and ``"binding"``, in run order.
        summary: :func:`worst_case_summary` of each rollout and of all updates (``"all"``),
            plus ``"horizon"``.
    """

    records: dict[str, UpdateRecords]
    summary: dict


def worst_case(problem: LacProblem, solver, updates: int = 10_000, *, weights: Weights | None = None) -> WorstCase:
    """The tail of a generated gn solver's update times over many warm-started updates.

    Two rollouts run one after the other (:func:`~lac_casadi.nlp.rollout`: each plan's first
    step is executed exactly and enters the next update's command history): half the updates
    on the bench's motion (:func:`bench_cycle_targets`), the rest on
    :func:`binding_start_and_targets`. Each update is the control loop's fast path
    (``solver.solve(request, weights, warm=previous, skip_checks=True, evaluate=False)``)
    timed whole with ``time.perf_counter``, and ``last_stats`` of the same call is read after
    it. Each rollout's first update starts cold and is run but not counted.

    Args:
        problem: The problem (the bench uses N = 10).
        solver: A generated ``gn`` solver of ``problem``.
        updates: Warm-started updates in all (at least 2).
        weights: Objective weights (defaults if ``None``).

    Raises:
        LacError: fewer than 2 updates, or a solver whose ``last_stats`` lacks a field of
            :data:`WORST_CASE_STATS` (:func:`stats_reader`).
    """
    if updates < 2:
        raise LacError(f"worst_case() needs at least 2 updates (one per rollout), got {updates}")
    read_stats = stats_reader(solver.last_stats, WORST_CASE_STATS)
    weights = weights or Weights()  # one instance, as the control loop: packed once, not per call
    limits = (*problem.bounds(), problem.max_step())
    runs = {
        "bench": (bench_cycle_targets(problem), updates // 2),
        "binding": (binding_start_and_targets(problem), updates - updates // 2),
    }
    records = {}
    for name, ((q_start, targets), n) in runs.items():
        timed = _TimedSolver(solver, read_stats, limits)
        rollout(problem, timed, q_start, targets, n + 1, weights=weights)
        records[name] = timed.records()
    summary = {"horizon": problem.horizon, **{name: worst_case_summary(r) for name, r in records.items()}}
    summary["all"] = worst_case_summary(UpdateRecords.concatenate(records.values()))
    return WorstCase(records, summary)


_COMPARE = {"<=": operator.le, ">=": operator.ge, ">": operator.gt}


def _checks(report: BenchReport) -> list[dict]:
    by = {e.name: e for e in report.entries}
    checks = []

    def check(name, value, limit, le=True, op=None):
        op = op or ("<=" if le else ">=")
        met = bool(np.isfinite(value) and _COMPARE[op](value, limit))
        checks.append({"target": name, "value": float(value), "op": op, "limit": limit, "met": met})

    gn, rti = by.get("gn-generated"), by.get("gn-rti-generated")
    if gn is not None:
        check("converged update median [ms]", gn.median_ms, TARGETS["converged_median_ms"])
        check("converged update p99 [ms]", gn.p99_ms, TARGETS["converged_p99_ms"])
        if report.entries[0].name == "slsqp-sequential":
            check("converged speed-up over SLSQP [x]", gn.speedup_vs_slsqp, TARGETS["converged_speedup"], le=False)
    if report.agreement:
        check("relative cost difference to Ipopt", report.agreement["max_rel_cost_diff"], TARGETS["ipopt_rel_cost"])
    cl = report.closed_loop
    if cl:
        check(
            "relative cost difference to Ipopt, closed loop",
            cl["agreement"]["max_rel_cost_diff"],
            TARGETS["ipopt_rel_cost"],
        )
    if rti is not None:
        check("RTI update median [ms]", rti.median_ms, TARGETS["rti_median_ms"])
        if gn is not None:
            check("RTI closed-loop cost / converged", rti.mean_cost / gn.mean_cost, TARGETS["rti_cost_ratio"])
    if cl:
        rt = cl["realtime"]
        change = max(abs(rt["min_distance_change"]), abs(rt["position_max_change"]))
        check("realtime against instant plans, largest change", change, TARGETS["realtime_change"])
        check(
            "closed loop horizon real-time factor [x]",
            cl["horizon"]["real_time_factor"],
            TARGETS["rtf_horizon"],
            le=False,
        )
        check(
            "closed loop rti 1 kHz real-time factor [x]",
            cl["rti_1khz"]["real_time_factor"],
            TARGETS["rtf_rti"],
            le=False,
        )
    wc = report.worst_case
    if wc:
        everything, binding = wc["all"], wc["binding"]
        check("worst case: C-measured update max [ms]", everything["c_total_ms"]["max"], TARGETS["worst_c_max_ms"])
        check("worst case: update p99.9 [ms]", everything["wall_ms"]["p99_9"], TARGETS["worst_wall_p999_ms"])
        check(
            "worst case: converged update median [ms]",
            everything["converged_wall_median_ms"],
            TARGETS["worst_converged_median_ms"],
        )
        limit = TARGETS["worst_binding_fraction"]
        check("worst case: binding updates with active QP constraints", binding["qp_active_fraction"], limit, op=">")
        check("worst case: binding plans on a bound or velocity limit", binding["plan_binding_fraction"], limit, op=">")
    if len(report.scaling) >= 2:
        lo, hi = report.scaling[0], report.scaling[-1]
        check(
            f"gn time N = {hi['horizon']} / N = {lo['horizon']}",
            hi["gn_median_ms"] / lo["gn_median_ms"],
            TARGETS["scaling_ratio"],
        )
        # one Gauss-Newton step per update: the cost of an iteration alone, without the
        # iteration count's growth with N
        check(
            f"gn-rti time N = {hi['horizon']} / N = {lo['horizon']}",
            hi["gn-rti_median_ms"] / lo["gn-rti_median_ms"],
            TARGETS["scaling_ratio"],
        )
    return checks


def format_table(report: BenchReport) -> str:
    """The bench report as markdown."""
    lines = [
        f"N = {report.horizon}, {report.updates} warm-started updates, single-threaded",
        "",
        "| solver | median ms | p95 ms | p99 ms | mean iter | mean cost | min distance m | ok | x SLSQP "
        "| C ms | eval ms | QP ms | QP it | evals |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]

    def f(v, fmt=".3f"):
        return "-" if not np.isfinite(v) else format(v, fmt)

    for e in report.entries:
        lines.append(
            f"| {e.name} | {e.median_ms:.3f} | {e.p95_ms:.3f} | {e.p99_ms:.3f} | {e.mean_iterations:.2f} | "
            f"{e.mean_cost:.4f} | {e.min_distance:.4f} | {e.success_rate:.0%} | {e.speedup_vs_slsqp:.1f} | "
            f"{f(e.c_total_ms)} | {f(e.c_eval_ms)} | {f(e.c_qp_ms)} | {f(e.mean_qp_iterations, '.2f')} | "
            f"{f(e.mean_evaluations, '.2f')} |"
        )
    if report.agreement:
        a = report.agreement
        lines += [
            "",
            f"gn against Ipopt (tol 1e-10, same initial guess) on {a['instances']} of the gn updates: "
            f"max relative cost difference {a['max_rel_cost_diff']:.2e}, median {a['median_rel_cost_diff']:.2e} "
            f"(Ipopt failed on {a['ipopt_failed']}; on {a.get('ipopt_precision_limit', 0)} it stopped at its precision "
            "limit, 'search direction too small')",
        ]
    if report.scaling:
        lines += [
            "",
            "| N | gn median ms | gn C ms | gn iter | gn-rti median ms | gn-rti C ms |",
            "| ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for r in report.scaling:
            lines.append(
                f"| {r['horizon']} | {r['gn_median_ms']:.3f} | {r['gn_c_median_ms']:.3f} | "
                f"{r['gn_mean_iterations']:.2f} | "
                f"{r['gn-rti_median_ms']:.3f} | {r['gn-rti_c_median_ms']:.3f} |"
            )
    cl = report.closed_loop
    if cl:
        a = cl["agreement"]
        lines += [
            "",
            f"Closed loop, scenario {cl['scenario']} (MuJoCo 1 kHz, impedance controller):",
            "",
            "| run | real-time factor | solve median ms | min distance mm | position max mm | failed | loop |",
            "| --- | ---: | ---: | ---: | ---: | ---: | --- |",
        ]
        for key, label in (("horizon", "run --mode horizon"), ("rti_1khz", "run --mode rti --lac-rate 1000")):
            r = cl[key]
            lines.append(
                f"| `{label}` | {r['real_time_factor']:.2f} | {r['solve_ms_median']:.3f} | "
                f"{1e3 * r['min_distance_m']:.2f} | {1e3 * r['position_max_m']:.3f} | {r['failed_solves']} | "
                f"{r['loop']} |"
            )
        rt = cl["realtime"]
        lines += [
            "",
            f"`--realtime` against instant plans: min distance {1e3 * rt['min_distance_m']:.2f} mm "
            f"({100 * rt['min_distance_change']:+.2f} %), position max {1e3 * rt['position_max_m']:.3f} mm "
            f"({100 * rt['position_max_change']:+.2f} %)",
            "",
            f"gn against Ipopt on {a['instances']} of the closed-loop updates: max relative cost difference "
            f"{a['max_rel_cost_diff']:.2e}, median {a['median_rel_cost_diff']:.2e} (Ipopt failed on "
            f"{a['ipopt_failed']}; precision limit on {a['ipopt_precision_limit']})",
        ]
    if report.worst_case:
        lines += ["", *_worst_case_lines(report.worst_case)]
    if report.machine:
        parts = ", ".join(f"{k.replace('_ms', '').replace('_', ' ')} {v:.1f}" for k, v in report.machine.items())
        lines += ["", f"Machine reference (a fixed Python loop, ms; lower is faster): {parts}"]
    if report.checks:
        lines += ["", "| target | measured | limit | met |", "| --- | ---: | ---: | --- |"]
        for c in report.checks:
            limit = f"{c['limit']:g}" if c.get("op", "<=") in ("<=", ">=") else f"{c['op']} {c['limit']:g}"
            lines.append(f"| {c['target']} | {c['value']:.4g} | {limit} | {'yes' if c['met'] else 'NO'} |")
    return "\n".join(lines)


def _worst_case_lines(wc: dict) -> list[str]:
    """The worst-case section of the markdown report."""
    lines = [
        f"Worst case, gn, N = {wc['horizon']}: warm-started updates, each `solve(..., evaluate=False)` timed whole "
        "(wall) and inside C (C):",
        "",
        "| rollout | updates | wall median | p99 | p99.9 | max | C median | C p99.9 | C max | converged median "
        "| failed | iter mean/max | QP it mean/max | QP active | on a limit | beyond velocity limit |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: |",
    ]
    for name in ("bench", "binding", "all"):
        r = wc[name]
        wall, c = r["wall_ms"], r["c_total_ms"]
        lines.append(
            f"| {name} | {r['updates']} | {wall['median']:.3f} | {wall['p99']:.3f} | {wall['p99_9']:.3f} | "
            f"{wall['max']:.3f} | {c['median']:.3f} | {c['p99_9']:.3f} | {c['max']:.3f} | "
            f"{r['converged_wall_median_ms']:.3f} | {r['failures']} | {r['iterations']['mean']:.2f}/"
            f"{r['iterations']['max']} | {r['qp_iterations']['mean']:.2f}/{r['qp_iterations']['max']} | "
            f"{r['qp_active_fraction']:.1%} | {r['plan_binding_fraction']:.1%} | "
            f"{r['plan_beyond_velocity_limit_fraction']:.1%} |"
        )
    lines += [
        "",
        "Times in ms; converged median over the updates whose solve converged; QP active: updates whose last QP "
        "had active constraints (qp_active > 0); on a limit: plans within 1e-9 rad of a joint bound or a velocity "
        "limit (numpy, from the plan).",
    ]
    statuses = wc["all"]["failure_statuses"]
    if statuses:
        lines += ["", "Failed updates: " + "; ".join(f"{n} x `{s}`" for s, n in statuses.items())]
    return lines


def _finite(obj):
    """NaN and inf become null, so the file is strict JSON."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def write_json(report: BenchReport, path: str | Path) -> None:
    """Write the report as JSON: ``{"horizon", "updates", "results", "agreement", "closed_loop",
    "machine_reference_ms", "scaling", "worst_case", "checks"}``."""
    Path(path).write_text(
        json.dumps(
            _finite(
                {
                    "horizon": report.horizon,
                    "updates": report.updates,
                    "results": [asdict(e) for e in report.entries],
                    "agreement": report.agreement,
                    "closed_loop": report.closed_loop,
                    "machine_reference_ms": report.machine,
                    "scaling": report.scaling,
                    "worst_case": report.worst_case,
                    "checks": report.checks,
                }
            ),
            indent=2,
        ),
        encoding="utf-8",
    )
