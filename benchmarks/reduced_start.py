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

from lac_casadi.experiments.paired import build_comparison_main


def main(argv: list[str] | None = None) -> int:
    return build_comparison_main(
        argv,
        __doc__,
        (),
        ("-DLAC_QP_FIX=0",),
        "reduced",
        "on H",
        "the QP's reduced start against its start on H",
    )


if __name__ == "__main__":
    raise SystemExit(main())
