"""The method's Algorithm 1 as a baseline: the sequential formulation, stepped greedily, on the
bench rollout and in closed loop on the bundled scenarios.

Two smoothing terms are compared (:attr:`~lac_casadi.nlp.config.ProblemConfig.sequential_smoothing`):
the method's f5 as printed (``jerk``), whose greedy recursion diverges, and the stable
acceleration term (``acceleration``, the default). docs/nlp.md derives both.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..nlp import LacProblem, ProblemConfig, rollout
from ..robots import load_robot
from .bench_motion import bench_start_and_targets

__all__ = ["SequentialRow", "bench_rollout_row", "format_sequential_table", "scenario_row", "sequential_rows"]


@dataclass(frozen=True)
class SequentialRow:
    """One sequential run.

    Attributes:
        where: ``"bench rollout"`` or the scenario's name.
        method: The per-step solver (``slsqp``, ``sqp``, ...).
        smoothing: ``"acceleration"`` or ``"jerk"``.
        solves: Updates solved [-].
        ok: Share of the updates that succeeded, neither failed nor best effort [-].
        failures: The first failure's status, or ``""``.
        min_distance_m: Smallest inter-arm distance over the executed steps [m].
        position_max_m: Largest flange position error (closed loop; the bench rollout: of the
            executed plan steps against their targets) [m].
        solve_ms_median: Median time of one update, the whole solve call [ms].
    """

    where: str
    method: str
    smoothing: str
    solves: int
    ok: float
    failures: str
    min_distance_m: float
    position_max_m: float
    solve_ms_median: float


def bench_rollout_row(method: str, smoothing: str, updates: int = 200, horizon: int = 10) -> SequentialRow:
    """The bench's kinematic rollout (:func:`~lac_casadi.experiments.bench_motion.bench_start_and_targets`)
    solved by ``method`` in the sequential formulation with ``smoothing``."""
    problem = LacProblem(load_robot(), ProblemConfig(horizon=horizon, sequential_smoothing=smoothing))
    q0, targets = bench_start_and_targets(problem)
    run = rollout(problem, problem.solver(method, "sequential"), q0, targets, updates)
    bad = [r.status for r in run.results if not r.success]
    pos = max(float(r.metrics.position_error[0].max()) for r in run.results)
    return SequentialRow(
        "bench rollout", method, smoothing, len(run.results), run.success_rate, bad[0] if bad else "",
        run.executed_min_distance, pos, 1e3 * float(np.median(run.wall_times)),
    )  # fmt: skip


def scenario_row(scenario: str, method: str, smoothing: str) -> SequentialRow:
    """A closed-loop run of ``scenario`` in mode ``sequential`` with ``method`` per step (Python loop)."""
    from ..sim.simulate import RunSettings, simulate
    from ..tasks.scenarios import load_scenario

    robot = load_robot()
    sc = load_scenario(scenario, robot=robot)
    settings = RunSettings(
        duration=max(sc.duration, sc.trajectory.duration + 0.5), mode="sequential", lac_rate=sc.lac_rate,
        horizon=sc.horizon, use_generated=False, sequential_method=method,
    )  # fmt: skip
    config = ProblemConfig(sequential_smoothing=smoothing)
    res = simulate(robot, sc.trajectory, sc.q_init, settings, weights=sc.weights, gains=sc.gains,
                   problem_config=config, attach_bar=sc.bar)  # fmt: skip
    m = res.metrics
    solves = len(res.log["solve_ms"])
    bad = int(m["failed_solves"]) + int(m["best_effort_solves"])
    first = res.failures[0][1] if res.failures else ""
    return SequentialRow(
        scenario, method, smoothing, solves, (solves - bad) / solves if solves else float("nan"), first,
        m["min_distance_m"], m["position_max_m"], m["solve_ms_median"],
    )  # fmt: skip


def _run(job: tuple[str, str, str, int]) -> SequentialRow:
    where, method, smoothing, updates = job
    if where == "bench rollout":
        return bench_rollout_row(method, smoothing, updates)
    return scenario_row(where, method, smoothing)


def sequential_rows(
    scenarios: list[str], methods: list[str], smoothings: list[str], updates: int = 200, workers: int = 2
) -> list[SequentialRow]:
    """Every (bench rollout or scenario) x method x smoothing, in ``workers`` processes, in job order."""
    jobs = [(w, m, s, updates) for w in ["bench rollout", *scenarios] for m in methods for s in smoothings]
    if workers <= 1:
        return [_run(j) for j in jobs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_run, jobs))


def format_sequential_table(rows: list[SequentialRow]) -> str:
    """The rows as a markdown table."""
    lines = [
        "| where | method | smoothing | updates | ok | min dist [mm] | pos max [mm] | solve median [ms] "
        "| first failure |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r.where} | {r.method} | {r.smoothing} | {r.solves} | {100 * r.ok:.1f} % | "
            f"{1e3 * r.min_distance_m:.1f} | {1e3 * r.position_max_m:.2f} | {r.solve_ms_median:.1f} | "
            f"{r.failures[:80] or '-'} |"
        )
    return "\n".join(lines)
