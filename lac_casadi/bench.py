"""``lac-casadi bench``: solve times of the formulations and solvers, against SLSQP in the same run.

A kinematic closed-loop rollout (each plan's first step is executed exactly)
of warm-started updates: the flange targets move from the home pose to a pose
where, left alone, the upper arms end up 2 cm apart, so the collision term
has work to do. Each entry reports the median, p95 and p99 wall time per
update, the mean iterations, the mean closed-loop cost (the weighted cost of
the executed steps), the smallest executed inter-arm distance, and its
speed-up over the SLSQP baseline (ratio of medians, same process).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .model import load_robot
from .nlp import LacProblem, ProblemConfig, SolverOptions, interpolated_targets, rollout

__all__ = ["BenchEntry", "run_bench", "HOME", "ELBOWS_CLOSE"]

HOME = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0])
# The left arm of a configuration whose upper arms are 2 cm apart (right arm mirrored).
ELBOWS_CLOSE = np.array([-0.392874, 1.694395, 0.624663, -1.113512, 0.00018, 1.4099, 0.0])
_MIRROR = np.array([-1, 1, -1, 1, -1, 1, -1])


@dataclass(frozen=True)
class BenchEntry:
    """One line of the bench table."""

    name: str
    median_ms: float
    p95_ms: float
    p99_ms: float
    mean_iterations: float
    mean_cost: float
    min_distance: float
    success_rate: float
    speedup_vs_slsqp: float


def bench_start_and_targets(problem: LacProblem, duration: float = 1.0):
    """The bench's start configuration and target trajectory."""
    q0 = np.concatenate([HOME, HOME * _MIRROR])
    q1 = np.concatenate([ELBOWS_CLOSE, ELBOWS_CLOSE * _MIRROR])
    return q0, interpolated_targets(problem, q0, q1, duration)


def run_bench(
    horizon: int = 10,
    updates: int = 200,
    *,
    out: str | Path = "generated",
    entries: tuple[str, ...] = ("slsqp-sequential", "ipopt-horizon", "sqp-horizon", "sqp-generated", "rti-generated"),
    progress=print,
) -> list[BenchEntry]:
    """Run the bench and return its table (the first entry must be the SLSQP baseline)."""
    from .codegen import load_solver

    problem = LacProblem(load_robot(), ProblemConfig(horizon=horizon))
    q0, targets = bench_start_and_targets(problem)
    makers = {
        "slsqp-sequential": lambda: problem.solver("slsqp", "sequential"),
        "ipopt-horizon": lambda: problem.solver("ipopt", "horizon"),
        "sqp-horizon": lambda: problem.solver("sqp", "horizon"),
        "rti-horizon": lambda: problem.solver("rti", "horizon"),
        "sqp-generated": lambda: load_solver(problem, "sqp", SolverOptions(), out=out),
        "rti-generated": lambda: load_solver(problem, "rti", SolverOptions(), out=out),
        "ipopt-generated": lambda: load_solver(problem, "ipopt", SolverOptions(), out=out),
    }
    table, baseline = [], None
    for name in entries:
        solver = makers[name]()
        t0 = time.perf_counter()
        run = rollout(problem, solver, q0, targets, updates)
        ms = 1e3 * run.wall_times
        med = float(np.median(ms))
        baseline = baseline if baseline is not None else med
        entry = BenchEntry(
            name=name,
            median_ms=med,
            p95_ms=float(np.percentile(ms, 95)),
            p99_ms=float(np.percentile(ms, 99)),
            mean_iterations=float(run.iterations.mean()),
            mean_cost=float(run.closed_loop_costs.mean()),
            min_distance=run.executed_min_distance,
            success_rate=run.success_rate,
            speedup_vs_slsqp=baseline / med,
        )
        table.append(entry)
        if progress:
            progress(f"  {name}: {updates} updates in {time.perf_counter() - t0:.1f} s")
    return table


def format_table(table: list[BenchEntry], horizon: int, updates: int) -> str:
    """The bench table as markdown."""
    lines = [
        f"N = {horizon}, {updates} warm-started updates, single-threaded",
        "",
        "| solver | median ms | p95 ms | p99 ms | mean iter | mean cost | min distance m | ok | x SLSQP |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for e in table:
        lines.append(
            f"| {e.name} | {e.median_ms:.2f} | {e.p95_ms:.2f} | {e.p99_ms:.2f} | {e.mean_iterations:.2f} | "
            f"{e.mean_cost:.4f} | {e.min_distance:.4f} | {e.success_rate:.0%} | {e.speedup_vs_slsqp:.1f} |"
        )
    return "\n".join(lines)


def write_json(table: list[BenchEntry], path: str | Path, horizon: int, updates: int) -> None:
    """Write the table as JSON: ``{"horizon", "updates", "results": [...]}``."""
    Path(path).write_text(
        json.dumps({"horizon": horizon, "updates": updates, "results": [asdict(e) for e in table]}, indent=2),
        encoding="utf-8",
    )
