"""The bench's report: its entries, the speed targets it is checked against, markdown and JSON."""

from __future__ import annotations

import json
import operator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .worst_case import POSE_CURVATURE_LABEL, worst_case_lines

__all__ = [
    "LIBRARY_NAMES",
    "PEER_NAMES",
    "TARGETS",
    "BenchEntry",
    "BenchReport",
    "check_targets",
    "format_table",
    "write_json",
]

# The library peers that exploit the same stage structure as gn (state-lifted form), against which
# gn's speed-up target is checked, and every library solver of the bench (its speed-up is reported too).
PEER_NAMES = ("sqpmethod-hpipm", "fatrop")
LIBRARY_NAMES = ("sqp-generated", "rti-generated", "ipopt-horizon", *PEER_NAMES)

# The speed targets: converged median/p99 [ms], gn's like-for-like speed-up over the best library
# peer, agreement with Ipopt (relative cost), the RTI median and its cost gap (the share of the
# decrease to the optimum it leaves, median), sequential SLSQP's success rate, N_max / N_min growth.
TARGETS = {
    "converged_median_ms": 1.0,
    "converged_p99_ms": 2.0,
    "peer_speedup": 20.0,
    "ipopt_rel_cost": 1e-6,
    "rti_median_ms": 0.25,
    "rti_gap": 0.10,
    "sequential_ok": 0.90,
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
    """One line of the bench table (see :mod:`.bench_instances` for the gap and the matching).

    The ``c_*`` split is NaN for solvers that do not report it, ``eval_ms`` for those that report
    no evaluation time, ``gn_speedup`` for entries without a common matched instance with gn.
    """

    name: str
    formulation: str
    median_ms: float  # the whole solve() call, over every instance
    p95_ms: float
    p99_ms: float
    mean_iterations: float
    success_rate: float
    matched_rate: float  # successful and at the optimum (gap <= MATCH_GAP); NaN for another NLP
    gap_median: float  # (f - f*) / (f0 - f*) on the horizon NLP's cost
    gap_p95: float
    common: int  # instances where it and gn both succeed with matched plans
    gn_speedup: float  # its median time / gn's over the common instances
    eval_ms: float = float("nan")  # median time in function evaluations, as the solver reports it
    first_failure: str = ""
    c_total_ms: float = float("nan")  # median time inside the C call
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


_COMPARE = {"<=": operator.le, ">=": operator.ge, ">": operator.gt}


def check_targets(report: BenchReport) -> list[dict[str, Any]]:
    """Each target of :data:`TARGETS` the report has a figure for: target, value, op, limit, met."""
    by = {e.name: e for e in report.entries}
    checks = []

    def check(name: str, value: float, limit: float, le: bool = True, op: str | None = None) -> None:
        op = op or ("<=" if le else ">=")
        met = bool(np.isfinite(value) and _COMPARE[op](value, limit))
        checks.append({"target": name, "value": float(value), "op": op, "limit": limit, "met": met})

    gn, rti = by.get("gn-generated"), by.get("gn-rti-generated")
    if gn is not None:
        check("converged update median [ms]", gn.median_ms, TARGETS["converged_median_ms"])
        check("converged update p99 [ms]", gn.p99_ms, TARGETS["converged_p99_ms"])
        for label, names in (
            ("structure-exploiting library peer (HPIPM, fatrop)", PEER_NAMES),
            ("library solver of any kind", tuple(n for n in LIBRARY_NAMES if n != "rti-generated")),
        ):
            ratios = [by[n].gn_speedup for n in names if n in by and np.isfinite(by[n].gn_speedup)]
            if ratios:
                check(f"gn speed-up over the fastest {label}, like for like [x]", min(ratios),
                      TARGETS["peer_speedup"], le=False)  # fmt: skip
    seq = by.get("slsqp-sequential")
    if seq is not None:
        check("sequential SLSQP (Algorithm 1) successful updates", seq.success_rate, TARGETS["sequential_ok"], le=False)
    if report.agreement:
        check(
            "relative cost difference to Ipopt, where Ipopt converged",
            report.agreement["max_rel_cost_diff_converged"],
            TARGETS["ipopt_rel_cost"],
        )
    cl = report.closed_loop
    if cl:
        check(
            "relative cost difference to Ipopt, closed loop, where Ipopt converged",
            cl["agreement"]["max_rel_cost_diff_converged"],
            TARGETS["ipopt_rel_cost"],
        )
    if rti is not None:
        check("RTI update median [ms]", rti.median_ms, TARGETS["rti_median_ms"])
        check("RTI cost gap to the optimum, median (share of the decrease left)", rti.gap_median, TARGETS["rti_gap"])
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

        def tail(prefix: str, group: dict, median: bool = True) -> None:
            check(f"{prefix}: C-measured update max [ms]", group["c_total_ms"]["max"], TARGETS["worst_c_max_ms"])
            check(f"{prefix}: update p99.9 [ms]", group["wall_ms"]["p99_9"], TARGETS["worst_wall_p999_ms"])
            if median:
                check(
                    f"{prefix}: converged update median [ms]",
                    group["converged_wall_median_ms"],
                    TARGETS["worst_converged_median_ms"],
                )

        tail("worst case", everything)
        for label, group in wc.get("variants", {}).items():
            if label.startswith("deadline"):  # the deadline bounds the C time; the wall time adds Python's
                tail(f"worst case, {label}", group["all"], median=False)
            elif label == POSE_CURVATURE_LABEL:  # the opt-in model: the same three targets as the default build
                tail(f"worst case, {label}", group["all"])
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
        f"N = {report.horizon}, {report.updates} recorded updates of the gn rollout, each solved by every entry "
        "from the same initial plan, single-threaded",
        "",
        "| solver | NLP | median ms | p95 ms | p99 ms | mean iter | ok | matched | gap median | gap p95 "
        "| common | gn x | eval ms | C ms | QP ms | QP it | evals |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: | ---: |",
    ]

    def f(v: float, fmt: str = ".3f") -> str:
        return "-" if not np.isfinite(v) else format(v, fmt)

    for e in report.entries:
        matched = "-" if not np.isfinite(e.matched_rate) else f"{e.matched_rate:.0%}"
        lines.append(
            f"| {e.name} | {e.formulation} | {e.median_ms:.3f} | {e.p95_ms:.3f} | {e.p99_ms:.3f} | "
            f"{e.mean_iterations:.2f} | {e.success_rate:.0%} | {matched} | {f(e.gap_median, '.1e')} | "
            f"{f(e.gap_p95, '.1e')} | {e.common} | {f(e.gn_speedup, '.1f')} | {f(e.eval_ms)} | {f(e.c_total_ms)} | "
            f"{f(e.c_qp_ms)} | {f(e.mean_qp_iterations, '.2f')} | {f(e.mean_evaluations, '.2f')} |"
        )
    failures = [(e.name, e.first_failure) for e in report.entries if e.first_failure]
    if failures:
        lines += ["", "First failure of each entry that failed:", ""]
        lines += [f"- {name}: {text}" for name, text in failures]
    if report.agreement:
        a = report.agreement
        lines += [
            "",
            f"gn against Ipopt (tol 1e-10, same initial guess) on {a['instances']} of the gn updates: "
            f"max relative cost difference {a['max_rel_cost_diff_converged']:.2e} where Ipopt converged, "
            f"{a['max_rel_cost_diff']:.2e} over all (gn above Ipopt by at most {a['gn_above_ipopt_max']:.2e}), "
            f"median {a['median_rel_cost_diff']:.2e} (Ipopt failed on {a['ipopt_failed']}; on "
            f"{a['ipopt_precision_limit']} it stopped at its precision limit, 'search direction too small')",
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
            f"{a['max_rel_cost_diff_converged']:.2e} where Ipopt converged, {a['max_rel_cost_diff']:.2e} over all "
            f"(gn above Ipopt by at most {a['gn_above_ipopt_max']:.2e}), median {a['median_rel_cost_diff']:.2e} "
            f"(Ipopt failed on {a['ipopt_failed']}; precision limit on {a['ipopt_precision_limit']})",
        ]
    if report.worst_case:
        lines += ["", *worst_case_lines(report.worst_case)]
    if report.machine:
        parts = ", ".join(f"{k.replace('_ms', '').replace('_', ' ')} {v:.1f}" for k, v in report.machine.items())
        lines += ["", f"Machine reference (a fixed Python loop, ms; lower is faster): {parts}"]
    if report.checks:
        lines += ["", "| target | measured | limit | met |", "| --- | ---: | ---: | --- |"]
        for c in report.checks:
            limit = f"{c['limit']:g}" if c.get("op", "<=") in ("<=", ">=") else f"{c['op']} {c['limit']:g}"
            lines.append(f"| {c['target']} | {c['value']:.4g} | {limit} | {'yes' if c['met'] else 'NO'} |")
    return "\n".join(lines)


def _finite(obj: Any) -> Any:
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
