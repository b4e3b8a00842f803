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
  the closed loop (where the collision term is active, unlike most bench updates).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .model import load_robot
from .nlp import LacProblem, ProblemConfig, SolverOptions, interpolated_targets, rollout

__all__ = ["BenchEntry", "BenchReport", "run_bench", "machine_reference_ms", "HOME", "ELBOWS_CLOSE", "TARGETS"]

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
    checks: list[dict] = field(default_factory=list)  # each target: name, value, limit, met


def bench_start_and_targets(problem: LacProblem, duration: float = 1.0):
    """The bench's start configuration and target trajectory."""
    q0 = np.concatenate([HOME, HOME * _MIRROR])
    q1 = np.concatenate([ELBOWS_CLOSE, ELBOWS_CLOSE * _MIRROR])
    return q0, interpolated_targets(problem, q0, q1, duration)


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
    from .codegen import load_solver
    from .codegen.build import PORTABLE_FLAGS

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
    from .nlp.solvers import _Backend

    fns = problem.horizon_functions()
    lo, hi = problem.bounds()
    N = problem.horizon
    ref = _Backend(
        fns,
        "ipopt",
        SolverOptions(tol=1e-10, max_iter=500, warm_start=False),
        np.tile(lo, N),
        np.tile(hi, N),
        "lac_bench_ref",
    )
    rel, failed, precision = [], 0, 0
    if limit is not None and len(calls) > limit:  # spread over the whole run
        calls = [calls[i] for i in np.linspace(0, len(calls) - 1, limit).round().astype(int)]
    for x0, p, x_gn in calls:
        x_ref, _, _, status, ok = ref.solve(x0, p)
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
    """
    say = progress or (lambda *a: None)
    problem = LacProblem(load_robot(), ProblemConfig(horizon=horizon))
    q0, targets = bench_start_and_targets(problem)
    makers = _makers(problem, out)
    unknown = [e for e in entries if e not in makers]
    if unknown:
        from .errors import LacError

        raise LacError(f"unknown bench solver(s) {', '.join(unknown)}; valid: {', '.join(makers)}")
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
    from .codegen import load_solver
    from .runtime import RunSettings, planner_problem, simulate
    from .scenarios import load_scenario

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


def _checks(report: BenchReport) -> list[dict]:
    by = {e.name: e for e in report.entries}
    checks = []

    def check(name, value, limit, le=True):
        met = bool(np.isfinite(value) and (value <= limit if le else value >= limit))
        checks.append({"target": name, "value": float(value), "limit": limit, "met": met})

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
    if report.machine:
        parts = ", ".join(f"{k.replace('_ms', '').replace('_', ' ')} {v:.1f}" for k, v in report.machine.items())
        lines += ["", f"Machine reference (a fixed Python loop, ms; lower is faster): {parts}"]
    if report.checks:
        lines += ["", "| target | measured | limit | met |", "| --- | ---: | ---: | --- |"]
        for c in report.checks:
            lines.append(f"| {c['target']} | {c['value']:.4g} | {c['limit']:g} | {'yes' if c['met'] else 'NO'} |")
    return "\n".join(lines)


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
    """Write the report as JSON: ``{"horizon", "updates", "results", "agreement", "closed_loop", "scaling",
    "checks"}``."""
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
                    "checks": report.checks,
                }
            ),
            indent=2,
        ),
        encoding="utf-8",
    )
