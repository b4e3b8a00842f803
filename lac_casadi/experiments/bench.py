"""``lac-casadi bench``: solve times of the formulations and solvers on the same updates, like for like.

The main table (:mod:`.bench_instances`): a kinematic closed-loop rollout of the converged
``gn`` solver (each plan's first step executed exactly; the flange targets move from the home
pose to a pose where, left alone, the upper arms end up 2 cm apart) records every update.
Every entry then solves exactly those updates from exactly the same initial plans: ``gn`` and
its real-time iteration, CasADi's sqpmethod (generated), Ipopt, the library peers that exploit
the same stage structure (sqpmethod + HPIPM and fatrop, on the state-lifted form) and the
method's Algorithm 1 (sequential SLSQP). Each update is timed around the whole ``solve()``
call. Each entry reports the median, p95 and p99 time, the mean iterations, the share of
successful solves, the share *matched* (at the converged optimum), the cost gap to the
optimum, the evaluation time where the solver reports it, and ``gn``'s speed-up over it: the
ratio of median times over the instances where both succeed with matched plans. For the
generated Gauss-Newton solvers it also splits each update into QP time and evaluations, as
measured inside the C call.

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

The module is split by idea: the motions (:mod:`.bench_motion`), the worst-case section
(:mod:`.worst_case`) and the report with its targets (:mod:`.bench_report`); this module runs
the timed parts and re-exports the names of the others.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..nlp import LacProblem, ProblemConfig, Solver, SolverOptions, Weights, rollout
from ..nlp.backend import BackendResult, WarmStart
from ..paths import cache_dir
from ..robots import load_robot
from .bench_instances import MATCH_GAP, EntryRun, common_ratio, gaps, record_instances, solve_instances
from .bench_motion import (
    ELBOWS_CLOSE,
    HOME,
    bench_cycle_targets,
    bench_start_and_targets,
    binding_start_and_targets,
)
from .bench_report import PEER_NAMES, TARGETS, BenchEntry, BenchReport, check_targets, format_table, write_json
from .worst_case import (
    DEADLINE_LABEL,
    PLAIN_LABEL,
    POSE_CURVATURE_LABEL,
    WORST_CASE_DEADLINE_S,
    WORST_CASE_HORIZON,
    WORST_CASE_STATS,
    UpdateRecords,
    WorstCase,
    plan_binding,
    stats_reader,
    worst_case,
    worst_case_summary,
)

__all__ = [
    "DEFAULT_ENTRIES",
    "BackendRecorder",
    "PEER_NAMES",
    "MATCH_GAP",
    "ELBOWS_CLOSE",
    "HOME",
    "TARGETS",
    "BenchEntry",
    "BenchReport",
    "UpdateRecords",
    "WorstCase",
    "bench_cycle_targets",
    "bench_start_and_targets",
    "binding_start_and_targets",
    "check_targets",
    "closed_loop_figures",
    "format_table",
    "ipopt_agreement",
    "machine_reference_ms",
    "plan_binding",
    "run_bench",
    "stats_reader",
    "worst_case",
    "worst_case_summary",
    "write_json",
]

DEFAULT_ENTRIES = (
    "gn-generated",
    "gn-rti-generated",
    "gn-portable",
    "sqp-generated",
    "rti-generated",
    "ipopt-horizon",
    "sqpmethod-hpipm",
    "fatrop",
    "slsqp-sequential",
)
Call = tuple[np.ndarray, np.ndarray, np.ndarray]  # (x0, p, x) of one backend solve


class BackendRecorder:
    """Wraps a generated gn solver's backend: keeps every (x0, p) it was given and the C-side statistics."""

    def __init__(self, solver: Solver) -> None:
        self.backend = solver.backend
        self.calls: list[Call] = []
        self.stats: list[tuple[float, ...]] = []
        self._solve = self.backend.solve
        self.backend.solve = self  # the instance attribute shadows the method: every solve passes here

    def __call__(self, x0: np.ndarray, p: np.ndarray, warm: WarmStart | None = None) -> BackendResult:
        x0, p = np.array(x0, dtype=float), np.array(p, dtype=float)
        out = self._solve(x0, p, warm)
        self.calls.append((x0, p, np.array(out.x, dtype=float)))
        s = self.backend.last_stats
        self.stats.append(
            (s.t_total, s.t_eval, s.t_qp, s.qp_iterations, s.evaluations + s.cost_evaluations, s.iterations)
        )
        return out


def _recorder(solver: Solver) -> BackendRecorder | None:
    """A recorder for a solver that reports C statistics (the generated gn kinds), else ``None``."""
    from ..codegen.solver_lib import LacStats

    return BackendRecorder(solver) if isinstance(solver.last_stats, LacStats) else None


def _makers(problem: LacProblem, out: Path) -> dict[str, Callable[[], Solver]]:
    from ..codegen import load_solver
    from ..codegen.build import PORTABLE_FLAGS

    def gen(kind: str, **kw: Any) -> Callable[[], Solver]:
        return lambda: load_solver(problem, kind, SolverOptions(), out=out, **kw)

    return {
        "slsqp-sequential": lambda: problem.solver("slsqp", "sequential"),
        "sqp-sequential": lambda: problem.solver("sqp", "sequential"),
        "sqpmethod-hpipm": lambda: problem.solver("sqp-hpipm", "horizon"),
        "fatrop": lambda: problem.solver("fatrop", "horizon"),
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


def _entry(run: EntryRun, gap: dict[str, np.ndarray], gn: EntryRun | None, rec: BackendRecorder | None) -> BenchEntry:
    """One table line from an entry's run on the instances; ``gn`` is the ratio's reference run."""
    ms, g = run.wall_ms, gap[run.name]
    extra: dict[str, float] = {}
    if rec is not None and rec.stats and np.max(np.array(rec.stats)[:, 0]) > 0:  # the sqp kinds' C times nothing
        st = np.array(rec.stats)
        extra = {
            "c_total_ms": float(np.median(st[:, 0]) * 1e3),
            "c_qp_ms": float(np.median(st[:, 2]) * 1e3),
            "mean_qp_iterations": float(st[:, 3].mean()),
            "mean_evaluations": float(st[:, 4].mean()),
        }
    ratio, common = common_ratio(run, gn, gap) if gn is not None else (float("nan"), 0)
    failed = [st for st, ok in zip(run.statuses, run.success) if not ok]
    return BenchEntry(
        name=run.name,
        formulation=run.formulation,
        median_ms=float(np.median(ms)),
        p95_ms=float(np.percentile(ms, 95)),
        p99_ms=float(np.percentile(ms, 99)),
        mean_iterations=float(run.iterations.mean()),
        success_rate=float(run.success.mean()),
        matched_rate=float(np.mean(run.success & (g <= MATCH_GAP))) if run.formulation == "horizon" else float("nan"),
        gap_median=float(np.median(g)),
        gap_p95=float(np.percentile(g, 95)),
        common=common,
        gn_speedup=ratio,
        eval_ms=float(np.nanmedian(run.eval_ms)) if np.isfinite(run.eval_ms).any() else float("nan"),
        first_failure=failed[0][:160] if failed else "",
        **extra,
    )


def ipopt_agreement(problem: LacProblem, calls: list[Call], limit: int | None = None) -> dict[str, Any]:
    """Re-solve recorded (x0, p) instances with in-process Ipopt (tol 1e-10) and compare the costs.

    Returns the largest and median relative cost difference (gn - Ipopt) / |Ipopt|
    of the converged gn solutions ``calls`` carries as (x0, p, x_gn), over every instance and
    (``max_rel_cost_diff_converged``) over those where Ipopt converged or stopped at its precision
    limit, so that an Ipopt failure does not read as a disagreement; and the largest signed
    difference (``gn_above_ipopt_max``: positive where gn ended above Ipopt).
    """
    from ..nlp.nlp_backend import horizon_reference

    fns = problem.horizon_functions()
    ref = horizon_reference(problem, SolverOptions(tol=1e-10, max_iter=500, warm_start=False), "lac_bench_ref")
    rel, converged, failed, precision = [], [], 0, 0
    if limit is not None and len(calls) > limit:  # spread over the whole run
        calls = [calls[i] for i in np.linspace(0, len(calls) - 1, limit).round().astype(int)]
    for x0, p, x_gn in calls:
        res = ref.solve(x0, p)
        x_ref, status, ok = res.x, res.status, res.success
        # From a start that is already optimal to ~1e-11, Ipopt at tol 1e-10 often ends with
        # "search direction too small": it stopped at its precision limit, not a failure.
        at_limit = status == "Search_Direction_Becomes_Too_Small"
        precision += at_limit
        failed += not ok and not at_limit
        f_ref, f_gn = float(fns.cost(x_ref, p)), float(fns.cost(x_gn, p))
        rel.append((f_gn - f_ref) / max(abs(f_ref), 1e-12))
        converged.append(ok or at_limit)
    rel, converged = np.array(rel), np.array(converged, dtype=bool)
    return {
        "instances": len(rel),
        "ipopt_failed": failed,
        "ipopt_precision_limit": precision,
        "max_rel_cost_diff": float(np.abs(rel).max()) if len(rel) else float("nan"),
        "max_rel_cost_diff_converged": float(np.abs(rel[converged]).max()) if converged.any() else float("nan"),
        "gn_above_ipopt_max": float(rel.max()) if len(rel) else float("nan"),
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
    out: str | Path | None = None,
    entries: tuple[str, ...] = DEFAULT_ENTRIES,
    horizons: tuple[int, ...] = (),
    scaling_updates: int = 100,
    scaling_rounds: int = 3,
    agreement_instances: int = 100,
    closed_loop: bool = True,
    worst_case_updates: int = 10_000,
    progress: Callable[[str], None] | None = print,
) -> BenchReport:
    """Run the bench.

    Args:
        horizon: N of the main table.
        updates: Warm-started updates per solver.
        out: Cache folder of the generated solvers (default: :func:`~lac_casadi.paths.cache_dir`,
            ``$LAC_CASADI_CACHE`` or ``generated/``).
        entries: Solvers of the main table; the first is the baseline the speed-ups divide by.
        horizons: N values of the scaling table (empty: no scaling table).
        scaling_updates: Updates per solver and N in the scaling table, per round.
        scaling_rounds: Interleaved rounds of the scaling table.
        agreement_instances: How many of the gn updates Ipopt re-solves.
        closed_loop: Also measure the closed-loop targets (:func:`closed_loop_figures`).
        worst_case_updates: Warm-started N = 10 updates of the ``gn`` solver's worst case
            (:func:`worst_case`); 0 skips it.
        progress: ``f(line)`` after each part (``None``: silent).

    Raises:
        InputError: an unknown entry, or ``worst_case_updates`` of 1 or below 0.
    """
    say = progress or (lambda line: None)
    out = cache_dir(out)
    problem = LacProblem(load_robot(), ProblemConfig(horizon=horizon))
    makers = _makers(problem, out)
    unknown = [e for e in entries if e not in makers]
    if unknown:
        raise InputError(f"unknown bench solver(s) {', '.join(unknown)}; valid: {', '.join(makers)}")
    if worst_case_updates < 0 or worst_case_updates == 1:
        raise InputError(f"worst_case_updates = {worst_case_updates}: give 0 (skip) or at least 2 (one per rollout)")
    if worst_case_updates:  # built first, so that a solver without the stats it needs fails before the table
        prob_wc, wc_solver, wc_variants = _worst_case_solvers(problem, out)
    report = BenchReport(horizon, updates, [])
    report.machine["start_ms"] = machine_reference_ms()
    gn_calls = _time_table(report, problem, makers, entries, say)
    report.machine["after_table_ms"] = machine_reference_ms()
    if gn_calls:
        t0 = time.perf_counter()
        report.agreement = ipopt_agreement(problem, gn_calls, agreement_instances)
        say(f"  agreement with Ipopt: {report.agreement['instances']} instances in {time.perf_counter() - t0:.1f} s")
    if worst_case_updates:
        t0 = time.perf_counter()
        report.worst_case = worst_case(prob_wc, wc_solver, worst_case_updates, variants=wc_variants).summary
        report.machine["after_worst_case_ms"] = machine_reference_ms()
        say(f"  worst case: {worst_case_updates} gn updates in {time.perf_counter() - t0:.1f} s")
    report.scaling = _scaling(problem, out, horizons, scaling_updates, scaling_rounds if horizons else 0, say)
    report.machine["after_scaling_ms"] = machine_reference_ms()
    if closed_loop and "gn-generated" in entries:
        t0 = time.perf_counter()
        report.closed_loop = closed_loop_figures(out, agreement_instances)
        report.machine["after_closed_loop_ms"] = machine_reference_ms()
        say(f"  closed loop: {time.perf_counter() - t0:.1f} s")
    report.checks = check_targets(report)
    return report


def _worst_case_solvers(problem: LacProblem, out: Path) -> tuple[LacProblem, Solver, dict[str, tuple[Solver, str]]]:
    """The N = 10 problem of the worst-case section, its generated gn solver and the variants run
    beside it (:func:`worst_case`): the same solver with a deadline of
    :data:`WORST_CASE_DEADLINE_S`, the plain Gauss-Newton build (``-DLAC_SECANT=0``) and the
    build with the opt-in pose curvature (``-DLAC_POSE_CURV=1``); all checked for their statistics."""
    from ..codegen import load_solver
    from ..codegen.build import NATIVE_FLAGS
    from ..nlp.stages import POSE_CURVATURE_GATE

    prob_wc = problem
    if problem.horizon != WORST_CASE_HORIZON:
        prob_wc = LacProblem(problem.sym, ProblemConfig(horizon=WORST_CASE_HORIZON))
    solver = _makers(prob_wc, out)["gn-generated"]()
    deadline = load_solver(prob_wc, "gn", SolverOptions(deadline=WORST_CASE_DEADLINE_S), out=out)
    plain = load_solver(prob_wc, "gn", SolverOptions(), out=out, flags=(*NATIVE_FLAGS, "-DLAC_SECANT=0"))
    curvature = load_solver(prob_wc, "gn", SolverOptions(), out=out, flags=(*NATIVE_FLAGS, "-DLAC_POSE_CURV=1"))
    variants = {
        DEADLINE_LABEL: (
            deadline,
            f"the same solver with `SolverOptions(deadline={WORST_CASE_DEADLINE_S:g})`: a solve that would run "
            "longer returns its last accepted iterate (within the limits, no costlier than its start)",
        ),
        PLAIN_LABEL: (
            plain,
            "the same solver built without the stage blocks' secant correction (`-DLAC_SECANT=0`)",
        ),
        POSE_CURVATURE_LABEL: (
            curvature,
            "the same solver built with the opt-in pose curvature (`-DLAC_POSE_CURV=1`: each arm's second-order "
            f"pose term in the stage blocks while its pose error is above {1e3 * POSE_CURVATURE_GATE:g} mm)",
        ),
    }
    for s in (solver, deadline, plain, curvature):
        stats_reader(s.last_stats, WORST_CASE_STATS)
    return prob_wc, solver, variants


def _time_table(
    report: BenchReport,
    problem: LacProblem,
    makers: dict[str, Callable[[], Solver]],
    entries: tuple[str, ...],
    say: Callable[[str], None],
) -> list[Call] | None:
    """The main table on recorded instances (:mod:`.bench_instances`), appended to ``report.entries``;
    returns the reference gn solver's backend calls (for the Ipopt agreement)."""
    q0, targets = bench_start_and_targets(problem)
    weights = Weights()
    t0 = time.perf_counter()
    reference = makers["gn-generated"]()
    ref_rec = _recorder(reference)
    instances = record_instances(problem, reference, q0, targets, report.updates, weights)
    say(f"  recorded {len(instances)} updates of the gn rollout in {time.perf_counter() - t0:.1f} s")
    runs, recs = [], {}
    for name in entries:
        solver = makers[name]()
        recs[name] = _recorder(solver)
        t0 = time.perf_counter()
        runs.append(solve_instances(name, solver, instances, weights))
        say(f"  {name}: {len(instances)} updates in {time.perf_counter() - t0:.1f} s")
    gap = gaps(runs, instances)
    gn = next((r for r in runs if r.name == "gn-generated"), None)
    for run in runs:
        report.entries.append(_entry(run, gap, gn, recs[run.name]))
    return ref_rec.calls if ref_rec is not None else None


def _scaling(
    problem: LacProblem,
    out: Path,
    horizons: tuple[int, ...],
    updates: int,
    rounds: int,
    say: Callable[[str], None],
) -> list[dict[str, Any]]:
    """The scaling table: gn and gn-rti update times at each N of ``horizons``.

    The N values are measured in interleaved rounds (each a full rollout), so that a change
    of the machine's speed during the bench (seen here: up to 1.8x) falls on all of them alike.
    """
    runs = {}
    for n in horizons:
        prob_n = LacProblem(problem.sym, ProblemConfig(horizon=n))
        q0n, targets_n = bench_start_and_targets(prob_n)
        for kind in ("gn", "gn-rti"):
            solver = _makers(prob_n, out)[f"{kind}-generated"]()
            runs[n, kind] = (prob_n, q0n, targets_n, solver, BackendRecorder(solver), [])
    for _ in range(rounds):
        for prob_n, q0n, targets_n, solver, _rec, results in runs.values():
            results.extend(rollout(prob_n, solver, q0n, targets_n, updates).results)
    rows = []
    for n in horizons:
        row: dict[str, Any] = {"horizon": n}
        for kind in ("gn", "gn-rti"):
            *_, rec, results = runs[n, kind]
            wall = np.array([r.wall_time for r in results])
            row[f"{kind}_median_ms"] = float(np.median(wall) * 1e3)
            row[f"{kind}_c_median_ms"] = float(np.median(np.array(rec.stats)[:, 0]) * 1e3)
            row[f"{kind}_mean_iterations"] = float(np.mean([r.iterations for r in results]))
            row[f"{kind}_success_rate"] = float(np.mean([r.success for r in results]))
        rows.append(row)
        say(f"  N = {n}: gn {row['gn_median_ms']:.3f} ms, gn-rti {row['gn-rti_median_ms']:.3f} ms")
    return rows


def closed_loop_figures(
    out: str | Path | None = None, agreement_instances: int = 100, scenario: str = "collision"
) -> dict[str, Any]:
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

    out = cache_dir(out)
    robot = load_robot()
    sc = load_scenario(scenario, robot=robot)

    def run(mode: str, lac_rate: float | None = None, realtime: bool = False, solver: Any = None) -> tuple[Any, Any]:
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
            solver.recorder = BackendRecorder(solver)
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
