"""What a solve deadline gives up: the optimality of the solves it cuts.

The worst case's two rollouts of the bench (N = 10: the bench motion, and the one where joint bounds
and velocity limits bind) are driven by the generated gn solver without a deadline. At each update
the same request is solved again, from the same warm start, by a second instance of the same library
with ``SolverOptions(deadline=...)``. For every solve the deadline cut (status ``Deadline_Reached``)
the script prints the share of the available decrease it left undone,
(f_cut - f*) / (f0 - f*), with f* the cost of the solve without a deadline and f0 the cost of the
(feasible) start both solves began from; 0 is a cut that reached the optimum anyway, 1 a cut that
took no step. Which solves are cut depends on the machine's speed at the time; the printout says how
many were cut. The instance with the deadline starts from the other's plan, so it reuses none of its
own previous evaluations (gn_sqp.c's lac_record): it is cut somewhat more often than in a loop of
its own, and the shares measured here err on the side of the cut.

    python benchmarks/deadline_cut.py [--updates 2500] [--deadline-ms 0.8] [--out CACHE]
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
from lac_casadi.nlp.solvers import shift_plan


def cut_summary(problem: LacProblem, free, cut, updates: int, weights: Weights | None = None) -> dict[str, dict]:
    """Per rollout: the updates counted, the solves cut, those cut before any step, and the share
    of the available decrease each cut solve left undone (an array)."""
    weights = weights or Weights()
    out = {}
    rollouts = {"bench": bench_cycle_targets(problem), "binding": binding_start_and_targets(problem)}
    for name, (q_start, targets) in rollouts.items():

        def record(u: PairedUpdate) -> tuple | None:
            if not u.lead.success:
                return None
            start = problem.feasible_plan(shift_plan(u.warm.q_traj), u.request.q_commanded[-1])
            f0 = problem.evaluate(start, u.request, weights)[0]
            return (u.other.deadline_cut, u.other_stats[0], f0, u.lead.cost, u.other.cost)

        paired = PairedSolver(free, cut, weights, record, stats=("iterations",))
        rollout(problem, paired, q_start, targets, updates + 1, weights=weights)
        rows = np.array(paired.rows, dtype=float).reshape(-1, 5)
        was_cut = rows[:, 0] > 0
        f0, f_free, f_cut = rows[:, 2], rows[:, 3], rows[:, 4]
        span = np.maximum(f0 - f_free, 1e-12 * np.maximum(np.abs(f_free), 1.0))
        out[name] = {
            "updates": len(rows),
            "cut": int(was_cut.sum()),
            "cut_before_any_step": int((was_cut & (rows[:, 1] == 0)).sum()),
            "undone": ((f_cut - f_free) / span)[was_cut],
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=2500, help="warm-started updates per rollout (default 2500)")
    ap.add_argument("--deadline-ms", type=float, default=0.8, help="the deadline [ms] (default 0.8)")
    ap.add_argument("--out", default=None, help="cache folder of the generated solver (default: as lac-casadi's)")
    args = ap.parse_args(argv)

    problem = LacProblem(load_robot(), ProblemConfig(horizon=WORST_CASE_HORIZON))
    free = load_solver(problem, "gn", out=args.out)
    cut = load_solver(problem, "gn", SolverOptions(deadline=1e-3 * args.deadline_ms), out=args.out)
    print(f"deadline {args.deadline_ms:g} ms, N = {problem.horizon}, {args.updates} warm-started updates per rollout")
    print()
    print("| rollout | updates | cut | cut before any step | left undone, median | p90 | max | cut leaving > 10 % |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, r in cut_summary(problem, free, cut, args.updates).items():
        undone = r["undone"]
        cells = ["-", "-", "-"]
        if undone.size:
            cells = [f"{np.median(undone):.3g}", f"{np.quantile(undone, 0.9):.3g}", f"{undone.max():.3g}"]
        print(
            f"| {name} | {r['updates']} | {r['cut']} | {r['cut_before_any_step']} | "
            + " | ".join(cells)
            + f" | {int((undone > 0.1).sum())} |"
        )
    print()
    print("left undone: (f_cut - f*) / (f0 - f*) of the cut solves; f* without the deadline, f0 the start's")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
