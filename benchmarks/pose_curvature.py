"""The pose term's second-order part in the gn model, against the Gauss-Newton blocks alone.

The two rollouts of the bench's worst-case section (N = 10: the bench motion, and the one where joint
bounds and velocity limits bind) are driven by the gn solver built with ``-DLAC_POSE_CURV=1``, whose
stage blocks add the pose term's second-order part of each arm whose pose error is above
``POSE_CURVATURE_GATE`` (0.5 mm; gn_sqp.c's ``lac_pose_model``; dropped for the rest of a solve whose
QP finds the model indefinite). At each update the same request is solved
again by the solver as generated (the default), whose model has the Gauss-Newton blocks alone,
warm-started from its own previous plan (:func:`~lac_casadi.experiments.paired.compare_builds`).
The two take turns to solve first.

Printed per rollout: the SQP iterations and QP working-set changes per update (mean / max) of each
build; their C-measured solve times and the time in their QPs (median, p99, p99.9, max, in ms) with
the ratio of each to the Gauss-Newton build's; and the largest difference of the two plans (both
converge to the tolerance; along the flat self-motion directions the plans may differ by more).
Then each build's closed loop on ``--scenario`` (``run --mode horizon``; ``none`` skips it): SQP
iterations per update, C-measured solve times, minimum distance and largest flange position error.

    python benchmarks/pose_curvature.py [--updates 2500] [--out CACHE] [--scenario collision]
"""

from __future__ import annotations

from lac_casadi.experiments.paired import build_comparison_main


def main(argv: list[str] | None = None) -> int:
    return build_comparison_main(
        argv,
        __doc__,
        ("-DLAC_POSE_CURV=1",),
        (),
        "pose curvature",
        "Gauss-Newton",
        "the pose curvature in the model against the Gauss-Newton blocks alone",
        scenario="collision",
    )


if __name__ == "__main__":
    raise SystemExit(main())
