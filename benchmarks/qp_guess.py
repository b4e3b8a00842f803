"""How good the guess is that each QP of the gn solver starts from (its active set before it).

Each QP of an SQP iteration starts from the active set of the QP before it (the first QP of a
solve: the previous solve's last, shifted by one step; ``gn_sqp.c``). This script builds the N = 10
gn solver with ``-DLAC_TRACE`` (which prints one line per QP: the rows guessed, how many of them
are active at the QP's solution, how many are active, the working-set changes, the starts (one
factorisation each: a guessed row that fixes a variable but turns out wrong costs a second start)
and the rows the reduced start fixed), runs the
worst-case section's two rollouts (:func:`~lac_casadi.experiments.worst_case.worst_case`: the
bench motion, and the one where joint bounds and velocity limits bind), and prints the means per
QP, over all QPs and over those with at least 15 constraints active, and how many QPs took one,
two or three starts.
``benchmarks/qp_active_set.py`` times the QP from a guess like these.

    python benchmarks/qp_guess.py [--updates 1500]
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile

import numpy as np

from lac_casadi.codegen import load_solver
from lac_casadi.codegen.build import NATIVE_FLAGS
from lac_casadi.experiments.bench_motion import bench_cycle_targets, binding_start_and_targets
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights, rollout
from lac_casadi.paths import cache_dir
from lac_casadi.robots import load_robot

LINE = re.compile(r"qp guess (\d+) right (\d+) active (\d+) changes (\d+) status (\d+) starts (\d+) fixed (\d+)")


def traced_rollout(solver, problem: LacProblem, start_and_targets, updates: int) -> np.ndarray:
    """(QPs, 7): guessed, right, active, changes, status, starts (factorisations) and rows fixed by the
    reduced start, of every QP of ``updates`` warm-started updates."""
    q_start, targets = start_and_targets
    with tempfile.TemporaryFile() as err:
        saved = os.dup(2)
        os.dup2(err.fileno(), 2)  # the C library's fprintf(stderr, ...)
        try:
            rollout(problem, solver, q_start, targets, updates + 1, weights=Weights())
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        err.seek(0)
        rows = [tuple(map(int, m.groups())) for m in LINE.finditer(err.read().decode())]
    return np.array(rows, dtype=int).reshape(-1, 7)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--updates", type=int, default=1500)
    args = ap.parse_args()
    problem = LacProblem(load_robot(), ProblemConfig(horizon=10))
    solver = load_solver(problem, "gn", SolverOptions(), out=cache_dir(None), flags=(*NATIVE_FLAGS, "-DLAC_TRACE"))
    print(f"N = 10 gn, {args.updates + 1} updates of each rollout (the first cold); means per QP")
    print()
    print(
        "| rollout | QPs | active at least | QPs there | rows guessed | of them active | active | changes "
        "| fixed | one start | two | three |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, start in (("bench", bench_cycle_targets(problem)), ("binding", binding_start_and_targets(problem))):
        qp = traced_rollout(solver, problem, start, args.updates)
        qp = qp[qp[:, 4] == 0]  # optimal QPs (the others end no SQP step)
        for least in (0, 15):
            sel = qp[qp[:, 2] >= least]
            guessed, right, active, changes = sel[:, :4].mean(axis=0)
            starts = [int((sel[:, 5] == k).sum()) for k in (1, 2, 3)]
            print(
                f"| {name} | {len(qp)} | {least} | {len(sel)} | {guessed:.1f} | {right:.1f} | {active:.1f} "
                f"| {changes:.1f} | {sel[:, 6].mean():.1f} | {starts[0]} | {starts[1]} | {starts[2]} |"
            )


if __name__ == "__main__":
    main()
