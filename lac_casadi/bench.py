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
* scaling (``--horizons``): the ``gn`` and ``gn-rti`` update times against N.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .model import load_robot
from .nlp import LacProblem, ProblemConfig, SolverOptions, interpolated_targets, rollout

__all__ = ["BenchEntry", "BenchReport", "run_bench", "HOME", "ELBOWS_CLOSE", "TARGETS"]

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
        self.calls.append((np.array(x0, dtype=float), np.array(p, dtype=float)))
        out = self._solve(x0, p, lam_x0)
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
    for x0, p, x_gn in calls[:limit]:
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


def run_bench(
    horizon: int = 10,
    updates: int = 200,
    *,
    out: str | Path = "generated",
    entries: tuple[str, ...] = DEFAULT_ENTRIES,
    horizons: tuple[int, ...] = (),
    scaling_updates: int = 100,
    agreement_instances: int = 100,
    progress=print,
) -> BenchReport:
    """Run the bench.

    Args:
        horizon: N of the main table.
        updates: Warm-started updates per solver.
        out: Cache folder of the generated solvers.
        entries: Solvers of the main table; the first is the baseline the speed-ups divide by.
        horizons: N values of the scaling table (empty: no scaling table).
        scaling_updates: Updates per solver and N in the scaling table.
        agreement_instances: How many of the gn updates Ipopt re-solves.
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
            gn_calls = [(x0, p, r.q_traj.reshape(-1)) for (x0, p), r in zip(rec.calls, run.results)]
        say(f"  {name}: {updates} updates in {time.perf_counter() - t0:.1f} s")
    if gn_calls:
        t0 = time.perf_counter()
        report.agreement = ipopt_agreement(problem, gn_calls, agreement_instances)
        say(f"  agreement with Ipopt: {report.agreement['instances']} instances in {time.perf_counter() - t0:.1f} s")
    for n in horizons:
        row = {"horizon": n}
        prob_n = LacProblem(problem.sym, ProblemConfig(horizon=n))
        q0n, targets_n = bench_start_and_targets(prob_n)
        for kind in ("gn", "gn-rti"):
            solver = _makers(prob_n, out)[f"{kind}-generated"]()
            rec = _Recorder(solver._backend)
            run = rollout(prob_n, solver, q0n, targets_n, scaling_updates)
            row[f"{kind}_median_ms"] = float(np.median(run.wall_times) * 1e3)
            row[f"{kind}_c_median_ms"] = float(np.median(np.array(rec.stats)[:, 0]) * 1e3)
            row[f"{kind}_mean_iterations"] = float(run.iterations.mean())
            row[f"{kind}_success_rate"] = run.success_rate
        report.scaling.append(row)
        say(f"  N = {n}: gn {row['gn_median_ms']:.3f} ms, gn-rti {row['gn-rti_median_ms']:.3f} ms")
    report.checks = _checks(report)
    return report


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
    if rti is not None:
        check("RTI update median [ms]", rti.median_ms, TARGETS["rti_median_ms"])
        if gn is not None:
            check("RTI closed-loop cost / converged", rti.mean_cost / gn.mean_cost, TARGETS["rti_cost_ratio"])
    if len(report.scaling) >= 2:
        lo, hi = report.scaling[0], report.scaling[-1]
        check(
            f"gn time N = {hi['horizon']} / N = {lo['horizon']}",
            hi["gn_median_ms"] / lo["gn_median_ms"],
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
    """Write the report as JSON: ``{"horizon", "updates", "results", "agreement", "scaling", "checks"}``."""
    Path(path).write_text(
        json.dumps(
            _finite(
                {
                    "horizon": report.horizon,
                    "updates": report.updates,
                    "results": [asdict(e) for e in report.entries],
                    "agreement": report.agreement,
                    "scaling": report.scaling,
                    "checks": report.checks,
                }
            ),
            indent=2,
        ),
        encoding="utf-8",
    )
