"""The QP's reduced start against its start on H: the gn solver on the worst case's rollouts.

The two rollouts of the bench's worst-case section (N = 10: the bench motion, and the one where joint
bounds and velocity limits bind) are driven by the generated gn solver as built, whose QP starts from
its guess of the active set by eliminating the guessed rows that fix a variable (a joint moving at its
velocity limit from q_0 on, or on a bound; gn_qp.h's ``lac_qp_fix``). At each update the same
request is solved again, from the same warm start, by the same solver built with ``-DLAC_QP_FIX=0``,
whose QP adds every guessed row to its working set one at a time. The two take turns to solve first.

Printed per rollout: the SQP iterations and QP working-set changes per update (mean / max) of each
build; their C-measured solve times and the time in their QPs (median, p99, p99.9, max, in ms) with
the ratio of each to the start on H's; and the largest difference of the two plans (both solve the
same QPs, so only rounding and the paths it opens separate them).

    python benchmarks/reduced_start.py [--updates 2500] [--out CACHE]
"""

from __future__ import annotations

import argparse

import numpy as np

from lac_casadi import load_robot
from lac_casadi.codegen import load_solver
from lac_casadi.codegen.build import NATIVE_FLAGS
from lac_casadi.experiments.bench import machine_reference_ms
from lac_casadi.experiments.bench_motion import bench_cycle_targets, binding_start_and_targets
from lac_casadi.experiments.paired import PairedSolver, PairedUpdate
from lac_casadi.experiments.worst_case import WORST_CASE_HORIZON
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions, Weights, rollout

STATS = ("t_total", "t_qp", "iterations", "qp_iterations")


def _record(u: PairedUpdate) -> tuple[float, ...]:
    (ta, qa, ia, wa), (tb, qb, ib, wb) = u.lead_stats, u.other_stats
    diff = float(np.abs(u.lead.q_traj - u.other.q_traj).max())
    return (1e3 * ta, 1e3 * qa, ia, wa, 1e3 * tb, 1e3 * qb, ib, wb, diff, u.lead.success, u.other.success)


def paired_rows(problem: LacProblem, reduced, on_h, updates: int) -> dict[str, np.ndarray]:
    """Per rollout, one row per update: the columns of :func:`_record`."""
    weights = Weights()
    out = {}
    rollouts = {"bench": bench_cycle_targets(problem), "binding": binding_start_and_targets(problem)}
    for name, (q_start, targets) in rollouts.items():
        paired = PairedSolver(reduced, on_h, weights, _record, stats=STATS, alternate=True, evaluate=False)
        rollout(problem, paired, q_start, targets, updates + 1, weights=weights)
        out[name] = np.array(paired.rows, dtype=float).reshape(-1, 11)
    return out


def _quantiles(t: np.ndarray) -> np.ndarray:
    return np.array([*np.quantile(t, [0.5, 0.99, 0.999]), t.max()])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=2500, help="warm-started updates per rollout (default 2500)")
    ap.add_argument("--out", default=None, help="cache folder of the generated solvers (default: as lac-casadi's)")
    args = ap.parse_args(argv)

    problem = LacProblem(load_robot(), ProblemConfig(horizon=WORST_CASE_HORIZON))
    reduced = load_solver(problem, "gn", out=args.out)
    on_h = load_solver(problem, "gn", SolverOptions(), out=args.out, flags=(*NATIVE_FLAGS, "-DLAC_QP_FIX=0"))
    before = machine_reference_ms()
    rows = paired_rows(problem, reduced, on_h, args.updates)
    after = machine_reference_ms()
    print(f"gn, N = {problem.horizon}, {args.updates} warm-started updates per rollout; the QP's reduced start")
    print(f"against its start on H (-DLAC_QP_FIX=0); machine reference {before:.1f} ms before, {after:.1f} ms after")
    print()
    print(
        "| rollout | QP start | iterations mean / max | QP changes mean / max | C median [ms] | p99 | p99.9 | max "
        "| ratio median / p99.9 / max | QP median [ms] | QP p99.9 | QP ratio median / p99.9 |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, r in rows.items():
        if not (r[:, 9].all() and r[:, 10].all()):
            print(f"({name}: {int((r[:, 9] == 0).sum())} reduced and {int((r[:, 10] == 0).sum())} on-H solves failed)")
        base_t, base_q = _quantiles(r[:, 4]), _quantiles(r[:, 5])
        for label, c in (("on H (baseline)", 4), ("reduced", 0)):
            t, q = _quantiles(r[:, c]), _quantiles(r[:, c + 1])
            it, qc = r[:, c + 2], r[:, c + 3]
            ratio = t / base_t
            qratio = q / base_q
            print(
                f"| {name} | {label} | {it.mean():.2f} / {it.max():.0f} | {qc.mean():.1f} / {qc.max():.0f} "
                f"| {t[0]:.3f} | {t[1]:.3f} | {t[2]:.3f} | {t[3]:.3f} "
                f"| {ratio[0]:.2f} / {ratio[2]:.2f} / {ratio[3]:.2f} "
                f"| {q[0]:.3f} | {q[2]:.3f} | {qratio[0]:.2f} / {qratio[2]:.2f} |",
                flush=True,
            )
        print(f"({name}: the two plans differ by at most {r[:, 8].max():.1e} rad)")
    print()
    print("QP changes: working-set changes of all the update's QPs, plus one per QP (lac_stats.qp_iterations)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
