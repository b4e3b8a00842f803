"""In-process (uncompiled) solve times of every formulation x solver, against the SLSQP baseline.

Runs a kinematic rollout of 50 look-ahead updates (N = 10, dt = 10 ms) on the
bundled dual iiwa 14, the flange targets circling 5 cm in the y-z plane from
the home pose, and prints per combination the median and 90th-percentile wall
time per update, the ratio to the method's own baseline (sequential SLSQP with
CasADi gradients, run in the same process), iterations, success rate and the
worst position error.

    python benchmarks/nlp_baseline.py [--updates 50] [--horizon 10]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from lac_casadi import load_robot
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, circle_targets, rollout

COMBINATIONS = [
    ("sequential", "slsqp", "gauss-newton"),  # the baseline: first, so every ratio divides by it
    ("sequential", "slsqp-fd", "gauss-newton"),
    ("sequential", "ipopt", "gauss-newton"),
    ("sequential", "sqp", "gauss-newton"),
    ("horizon", "ipopt", "gauss-newton"),
    ("horizon", "ipopt", "exact"),
    ("horizon", "sqp", "gauss-newton"),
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

    print(f"N = {args.horizon}, {problem.n_variables} variables, {args.updates} updates, in-process CasADi VM\n")
    print(
        f"{'formulation/solver':<30}{'median ms':>10}{'p90 ms':>9}{'x SLSQP':>9}{'mean it':>9}{'ok':>6}"
        f"{'max pos err':>13}"
    )
    baseline = None
    for formulation, method, hessian in COMBINATIONS:
        solver = problem.solver(method, formulation, SolverOptions(hessian=hessian))
        t0 = time.perf_counter()
        run = rollout(problem, solver, q0, targets, args.updates)
        elapsed = time.perf_counter() - t0
        med = 1e3 * np.median(run.wall_times)
        baseline = baseline or med
        err = max(r.metrics.position_error.max() for r in run.results)
        name = f"{formulation}/{method}" + ("/exact" if hessian == "exact" else "")
        print(
            f"{name:<30}{med:>10.1f}{1e3 * np.percentile(run.wall_times, 90):>9.1f}{baseline / med:>9.2f}"
            f"{run.iterations.mean():>9.1f}{run.success_rate:>6.0%}{err:>12.2e}  ({elapsed:.1f} s)"
        )


if __name__ == "__main__":
    main()
