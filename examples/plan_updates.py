"""Plan a few look-ahead updates in-process: build the problem, inspect it, solve, warm-start the next.

The targets circle 5 cm in the world y-z plane from the home pose of the bundled dual iiwa 14;
each update plans N steps and the first one is executed exactly (a kinematic rollout).

    python examples/plan_updates.py [--updates 5] [--horizon 5] [--kind ipopt]
"""

from __future__ import annotations

import argparse

from lac_casadi import load_robot
from lac_casadi.experiments.bench_motion import HOME, dual_arm
from lac_casadi.nlp import LacProblem, ProblemConfig, circle_targets, rollout


def main(argv: list[str] | None = None) -> int:
    """Run the updates and print one line per update."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=5, help="look-ahead updates (default 5)")
    ap.add_argument("--horizon", type=int, default=5, help="horizon steps N (default 5)")
    ap.add_argument("--kind", default="ipopt", help="in-process solver kind: ipopt, sqp, slsqp (default ipopt)")
    args = ap.parse_args(argv)

    problem = LacProblem(load_robot(), ProblemConfig(horizon=args.horizon, dt=0.01))
    print(f"problem: N = {problem.horizon}, dt = {problem.config.dt} s, {problem.robot.nq} joints")
    solver = problem.solver(args.kind, "horizon")
    q_start = dual_arm(HOME)
    run = rollout(problem, solver, q_start, circle_targets(problem, q_start), args.updates)
    for k, result in enumerate(run.results):
        print(
            f"update {k}: {result.status}, {result.iterations} iterations, "
            f"{1e3 * result.wall_time:.1f} ms, first-step cost {result.stage_costs[0]:.4g}"
        )
    print(f"success rate {run.success_rate:.0%}")
    return 0 if run.success_rate > 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
