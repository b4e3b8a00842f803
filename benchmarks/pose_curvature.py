"""The pose term's second-order part in the gn model, against the Gauss-Newton blocks alone.

The two rollouts of the bench's worst-case section (N = 10: the bench motion, and the one where joint
bounds and velocity limits bind) are driven by the generated gn solver as built, whose stage blocks
add the pose term's second-order part (gn_sqp.c's ``lac_pose_model``; dropped for the rest of a
solve whose QP finds the model indefinite). At each update the same request is solved again by the
same solver built with ``-DLAC_POSE_CURV=0``, whose model has the Gauss-Newton blocks alone,
warm-started from its own previous plan (:func:`~lac_casadi.experiments.paired.compare_builds`).
The two take turns to solve first.

Printed per rollout: the SQP iterations and QP working-set changes per update (mean / max) of each
build; their C-measured solve times and the time in their QPs (median, p99, p99.9, max, in ms) with
the ratio of each to the Gauss-Newton build's; and the largest difference of the two plans (both
converge to the tolerance; along the flat self-motion directions the plans may differ by more).

    python benchmarks/pose_curvature.py [--updates 2500] [--out CACHE]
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
    curvature = load_solver(problem, "gn", out=args.out)
    gauss_newton = load_solver(problem, "gn", SolverOptions(), out=args.out, flags=(*NATIVE_FLAGS, "-DLAC_POSE_CURV=0"))
    before = machine_reference_ms()
    rows = compare_builds(problem, curvature, gauss_newton, args.updates)
    after = machine_reference_ms()
    print(f"gn, N = {problem.horizon}, {args.updates} warm-started updates per rollout; the pose curvature in the")
    print(f"model against the Gauss-Newton blocks alone (-DLAC_POSE_CURV=0); machine reference {before:.1f} ms")
    print(f"before, {after:.1f} ms after")
    print()
    print("\n".join(build_comparison_lines(rows, "pose curvature", "Gauss-Newton")), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
