"""The QP's reduced start against its start on H: the gn solver on the worst case's rollouts.

The two rollouts of the bench's worst-case section (N = 10: the bench motion, and the one where joint
bounds and velocity limits bind) are driven by the generated gn solver as built, whose QP starts from
its guess of the active set by eliminating the guessed rows that fix a variable (a joint moving at its
velocity limit from q_0 on, or on a bound; gn_qp.h's ``lac_qp_fix``). At each update the same
request is solved again by the same solver built with ``-DLAC_QP_FIX=0``, whose QP adds every
guessed row to its working set one at a time, warm-started from its own previous plan
(:func:`~lac_casadi.experiments.paired.compare_builds`). The two take turns to solve first.

Printed per rollout: the SQP iterations and QP working-set changes per update (mean / max) of each
build; their C-measured solve times and the time in their QPs (median, p99, p99.9, max, in ms) with
the ratio of each to the start on H's; and the largest difference of the two plans (both solve the
same QPs, so only rounding and the paths it opens separate them).

    python benchmarks/reduced_start.py [--updates 2500] [--out CACHE]
"""

from __future__ import annotations

import argparse

from lac_casadi import load_robot
from lac_casadi.codegen import load_solver
from lac_casadi.codegen.build import NATIVE_FLAGS
from lac_casadi.experiments.bench import machine_reference_ms
from lac_casadi.experiments.paired import build_comparison_lines, compare_builds
from lac_casadi.experiments.worst_case import WORST_CASE_HORIZON
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=2500, help="warm-started updates per rollout (default 2500)")
    ap.add_argument("--out", default=None, help="cache folder of the generated solvers (default: as lac-casadi's)")
    args = ap.parse_args(argv)

    problem = LacProblem(load_robot(), ProblemConfig(horizon=WORST_CASE_HORIZON))
    reduced = load_solver(problem, "gn", out=args.out)
    on_h = load_solver(problem, "gn", SolverOptions(), out=args.out, flags=(*NATIVE_FLAGS, "-DLAC_QP_FIX=0"))
    before = machine_reference_ms()
    rows = compare_builds(problem, reduced, on_h, args.updates)
    after = machine_reference_ms()
    print(f"gn, N = {problem.horizon}, {args.updates} warm-started updates per rollout; the QP's reduced start")
    print(f"against its start on H (-DLAC_QP_FIX=0); machine reference {before:.1f} ms before, {after:.1f} ms after")
    print()
    print("\n".join(build_comparison_lines(rows, "reduced", "on H")), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
