"""In-process (uncompiled) solve times of every formulation x solver, like for like, on recorded updates.

A rollout of in-process sqpmethod on the horizon NLP (N = 10, dt = 10 ms) records 50 look-ahead
updates on the bundled dual iiwa 14, the flange targets circling 5 cm in the y-z plane from the
home pose. Every combination then solves exactly those updates from exactly the same initial plans
(:mod:`lac_casadi.experiments.bench_instances`), each timed around the whole ``solve()`` call, and
prints the median and 90th-percentile time, iterations, the share of successful and of matched
solves (at the optimum of the horizon NLP), the median cost gap, and the ratio of its median time
to ``horizon/sqp``'s over the instances where both succeed with matched plans. The sequential
formulation (Algorithm 1) solves another NLP: it is scored on the horizon NLP's cost but gets no
ratio.

    python benchmarks/nlp_baseline.py [--updates 50] [--horizon 10]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lac_casadi import load_robot
from lac_casadi.experiments.bench_instances import MATCH_GAP, common_ratio, gaps, record_instances, solve_instances
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights, circle_targets

COMBINATIONS = [
    ("horizon", "sqp", "gauss-newton"),  # the reference of the ratios: first
    ("horizon", "ipopt", "gauss-newton"),
    ("horizon", "ipopt", "exact"),
    ("sequential", "slsqp", "gauss-newton"),
    ("sequential", "slsqp-fd", "gauss-newton"),
    ("sequential", "ipopt", "gauss-newton"),
    ("sequential", "sqp", "gauss-newton"),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=50)
    parser.add_argument("--horizon", type=int, default=10)
    args = parser.parse_args()

    problem = LacProblem(load_robot(), ProblemConfig(horizon=args.horizon))
    home = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0])
    q0 = np.concatenate([home, home * np.array([-1, 1, -1, 1, -1, 1, -1])])
    targets = circle_targets(problem, q0, radius=0.05, period=2.0)
    weights = Weights()
    instances = record_instances(problem, problem.solver("sqp"), q0, targets, args.updates, weights)

    print(f"N = {args.horizon}, {problem.n_variables} variables, {args.updates} recorded updates, in-process\n")
    print(
        f"{'formulation/solver':<30}{'median ms':>10}{'p90 ms':>9}{'mean it':>9}{'ok':>6}{'matched':>9}"
        f"{'gap median':>12}{'common':>8}{'x sqp':>8}"
    )
    runs = []
    for formulation, method, hessian in COMBINATIONS:
        solver = problem.solver(method, formulation, SolverOptions(hessian=hessian))
        name = f"{formulation}/{method}" + ("/exact" if hessian == "exact" else "")
        t0 = time.perf_counter()
        runs.append(solve_instances(name, solver, instances, weights))
        print(f"  {name}: {time.perf_counter() - t0:.1f} s", flush=True)
    gap = gaps(runs, instances)
    for run in runs:
        ratio, common = common_ratio(run, runs[0], gap)
        matched = "-"
        if run.formulation == "horizon":
            matched = f"{np.mean(run.success & (gap[run.name] <= MATCH_GAP)):.0%}"
        print(
            f"{run.name:<30}{np.median(run.wall_ms):>10.1f}{np.percentile(run.wall_ms, 90):>9.1f}"
            f"{run.iterations.mean():>9.1f}{run.success.mean():>6.0%}{matched:>9}"
            f"{np.median(gap[run.name]):>12.2e}{common:>8d}{ratio:>8.2f}"
        )


if __name__ == "__main__":
    main()
