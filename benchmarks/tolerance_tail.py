"""Is the worst case's tail the convergence tolerance? The gn solver at its tolerance against a looser one.

The worst case's two rollouts of the bench (N = 10: the bench motion, and the one where joint
bounds and velocity limits bind) are driven by the generated gn solver at the default
``SolverOptions.tol``. At each update the same request is solved again by a second library built
with ``SolverOptions(tol=...)`` (the gn step tolerance is 100 tol, its decrease tolerance tol),
warm-started from its own previous plan (``PairedSolver(own_warm=True)``: a start from the other
instance's plan would forfeit its stage cache), the two in turn first. The script prints, per
rollout, both solvers' mean and largest SQP iteration counts, their C-measured solve times
(median, p99, p99.9, max) and the ratio of each to the default's, and what the looser tolerance
gives up: the cost above the default's, relative to max(1, |f|), and the largest joint difference
of the two plans. Each instance carries its own
state from update to update (its plans, secant corrections, active-set guesses), so a looser solve
can also take more iterations than the default's; the printout counts those updates.

    python benchmarks/tolerance_tail.py [--updates 2000] [--tol 1e-6] [--out CACHE]
"""

from __future__ import annotations

import argparse

import numpy as np

from lac_casadi import load_robot
from lac_casadi.codegen import load_solver
from lac_casadi.experiments.bench_motion import bench_cycle_targets, binding_start_and_targets
from lac_casadi.experiments.paired import PairedSolver, PairedUpdate
from lac_casadi.experiments.worst_case import WORST_CASE_HORIZON
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights, rollout


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=2000, help="warm-started updates per rollout (default 2000)")
    ap.add_argument("--tol", type=float, default=1e-6, help="the looser SolverOptions.tol (default 1e-6)")
    ap.add_argument("--out", default=None, help="cache folder of the generated solvers (default: as lac-casadi's)")
    args = ap.parse_args(argv)

    problem = LacProblem(load_robot(), ProblemConfig(horizon=WORST_CASE_HORIZON))
    default_tol = SolverOptions().tol
    default = load_solver(problem, "gn", out=args.out)
    loose = load_solver(problem, "gn", SolverOptions(tol=args.tol), out=args.out)
    weights = Weights()
    print(f"gn, N = {problem.horizon}: tol {default_tol:g} (default) against {args.tol:g}, {args.updates} updates")
    print()
    print(
        "| rollout | tol | iterations mean / max | C median [ms] | p99 | p99.9 | max | ratio p99.9 / max "
        "| cost gap p99 / max | plan difference p99 / max [rad] |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    rollouts = {"bench": bench_cycle_targets(problem), "binding": binding_start_and_targets(problem)}
    for name, (q_start, targets) in rollouts.items():

        def record(u: PairedUpdate) -> tuple:
            (ia, ta), (ib, tb) = u.lead_stats, u.other_stats
            gap = (u.other.cost - u.lead.cost) / max(1.0, abs(u.lead.cost))
            diff = float(np.abs(u.lead.q_traj - u.other.q_traj).max())
            return (ia, 1e3 * ta, ib, 1e3 * tb, gap, diff, u.lead.success, u.other.success)

        paired = PairedSolver(
            default, loose, weights, record, stats=("iterations", "t_total"), alternate=True, own_warm=True
        )
        rollout(problem, paired, q_start, targets, args.updates + 1, weights=weights)
        r = np.array(paired.rows, dtype=float)
        # each instance carries its own secant corrections and active-set guesses from its own previous
        # solve, so the two paths differ after the first update that stopped earlier
        more = int((r[:, 2] > r[:, 0]).sum())
        print(f"({name}: the looser tolerance took more iterations than the default in {more} updates)")
        if not (r[:, 6].all() and r[:, 7].all()):
            print(f"({name}: {int((r[:, 6] == 0).sum())} default and {int((r[:, 7] == 0).sum())} loose solves failed)")
        base = None
        for tol, it, t in ((default_tol, r[:, 0], r[:, 1]), (args.tol, r[:, 2], r[:, 3])):
            q = np.quantile(t, [0.5, 0.99, 0.999])
            ratio, rest = "1.00 / 1.00", "- | -"
            if base is None:
                base = (q[2], t.max())
            else:
                ratio = f"{q[2] / base[0]:.2f} / {t.max() / base[1]:.2f}"
                gap, diff = r[:, 4], r[:, 5]
                rest = (
                    f"{np.quantile(gap, 0.99):.1e} / {gap.max():.1e} | {np.quantile(diff, 0.99):.1e} / {diff.max():.1e}"
                )
            print(
                f"| {name} | {tol:g} | {it.mean():.2f} / {it.max():.0f} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} "
                f"| {t.max():.3f} | {ratio} | {rest} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
