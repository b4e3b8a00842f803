"""How much slower the same ``gn`` solve is when the thread did something else, or slept, before it.

The ROS 2 planner node sleeps between its samples; ``run``'s loop never does. This script records
the bench's warm-started N = 10 updates once (:func:`~lac_casadi.nlp.rollout` on the bench's
motion), then solves the same recorded updates again with one solver, each solve preceded by a
pause of one kind, and prints each pause's median and p99 of the whole ``Solver.solve`` call
(wall) and the median time measured inside C. Every row solves the same inputs, in the same
order, in this process; the first row (no pause) is the baseline the ratio divides by.

    python benchmarks/solve_after_pause.py [--updates 300]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from lac_casadi.codegen import load_solver
from lac_casadi.experiments.bench_motion import bench_cycle_targets
from lac_casadi.nlp import LacProblem, LacResult, PlanRequest, ProblemConfig, SolverOptions, Weights, rollout
from lac_casadi.paths import cache_dir
from lac_casadi.robots import load_robot

MEMORY = np.random.default_rng(0).random(1 << 20)  # 8 MB, more than the caches


def _sleep(seconds: float) -> None:
    time.sleep(seconds)


def _sleep_in_2ms(seconds: float) -> None:
    for _ in range(round(seconds / 0.002)):
        time.sleep(0.002)


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def _sweep_memory(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        MEMORY.sum()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--updates", type=int, default=300)
    args = ap.parse_args()
    problem = LacProblem(load_robot(), ProblemConfig(horizon=10))
    solver = load_solver(problem, "gn", SolverOptions(), out=cache_dir(None))
    weights = Weights()
    recorded: list[tuple[PlanRequest, LacResult | None]] = []

    class Recorder:
        def solve(self, request, weights=None, warm=None, *, skip_checks=False):  # noqa: ANN001, ANN202
            recorded.append((request, warm))
            return solver.solve(request, weights, warm=warm, skip_checks=skip_checks, evaluate=False)

    q_start, targets = bench_cycle_targets(problem)
    rollout(problem, Recorder(), q_start, targets, args.updates + 1, weights=weights)
    updates = [(r, w) for r, w in recorded if w is not None]  # warm-started ones only
    pauses: list[tuple[str, Callable[[float], None] | None, float]] = [
        ("none (baseline)", None, 0.0),
        ("sleep 2 ms", _sleep, 0.002),
        ("sleep 10 ms", _sleep, 0.010),
        ("sleep 10 ms as five 2 ms sleeps", _sleep_in_2ms, 0.010),
        ("spin 10 ms", _spin, 0.010),
        ("10 ms of sums over 8 MB", _sweep_memory, 0.010),
    ]
    print(f"{len(updates)} recorded warm-started N = 10 updates of the bench motion, each solved after the pause")
    print()
    print("| pause before each solve | wall median [ms] | wall p99 [ms] | C median [ms] | wall median / baseline |")
    print("| --- | ---: | ---: | ---: | ---: |")
    base = None
    for label, pause, seconds in pauses:
        wall, c_time = [], []
        for request, warm in updates:
            if pause is not None:
                pause(seconds)
            t0 = time.perf_counter()
            solver.solve(request, weights, warm=warm, skip_checks=True, evaluate=False)
            wall.append(time.perf_counter() - t0)
            c_time.append(solver.last_stats.t_total)
        median = 1e3 * float(np.median(wall))
        base = median if base is None else base
        print(
            f"| {label} | {median:.3f} | {1e3 * np.percentile(wall, 99):.3f} | {1e3 * np.median(c_time):.3f} "
            f"| {median / base:.2f} |"
        )


if __name__ == "__main__":
    main()
