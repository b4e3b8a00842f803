"""Typed results of a look-ahead update."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["LacResult", "StepMetrics"]


@dataclass(frozen=True)
class StepMetrics:
    """Exact metrics of a plan, one row per horizon step (computed in numpy, not from surrogates).

    Attributes:
        mu: (N, n_arms) manipulability sigma_min / sigma_max of each arm's
            6 x n Jacobian, from numpy's SVD (eq. 7).
        min_distance: (N,) minimum signed inter-arm capsule distance [m].
        joint_margin: (N,) smallest distance of any joint to its nearer limit [rad].
        position_error: (N, n_arms) ||x_d - x|| of each flange [m].
        orientation_error: (N, n_arms) quaternion distance 1 - (q_d . q)^2 [-].
    """

    mu: np.ndarray
    min_distance: np.ndarray
    joint_margin: np.ndarray
    position_error: np.ndarray
    orientation_error: np.ndarray


@dataclass(frozen=True)
class LacResult:
    """The outcome of one look-ahead update.

    Attributes:
        q_traj: (N, nq) planned desired configurations q_{t+1..t+N} [rad].
        success: The solver converged and the plan meets the pose tolerance.
        status: The solver's status text (plus a note when best-effort).
        best_effort: Converged, but the targets are out of reach: the plan is
            the closest the robot gets (position error above tolerance).
        iterations: Solver iterations (summed over steps for ``sequential``).
        wall_time: Seconds of the whole ``solve()`` call (checks, warm start, backend, limit
            checks and, with ``evaluate=True``, the exact evaluation), by ``time.perf_counter``.
        cost: The optimised objective J at the plan.
        terms: Weighted optimised value of each objective, summed over the horizon.
        paper_terms: Unweighted value of each objective as the method defines
            it (exact ||e|| + quaternion distance, 1/mu^2 from the SVD, eq. 9,
            eq. 10 with the hard min, jerk), summed over the horizon.
        metrics: Exact per-step metrics (``None`` when solved with ``evaluate=False``).
        stage_costs: (N,) weighted optimised cost of each step; the first is
            what executing this plan's first step costs (the closed-loop cost).
        formulation: ``"horizon"`` or ``"sequential"``.
        solver: Name of the solver that produced the plan.
        lam_x: (N, nq) bound multipliers, used to warm-start Ipopt. In the sequential
            formulation they belong to each step's box, the joint bounds and the
            velocity limits together.
        lam_g: (N, nq) multipliers of the joint velocity limits of the horizon NLP
            (the constraints q_k - q_{k-1} in [-s, s]; CasADi's sign: > 0 where the
            upper limit is active, < 0 where the lower one is), used to warm-start
            Ipopt; ``None`` for the kinds that do not return them.
        deadline_cut: The solve's deadline (``SolverOptions.deadline``, generated gn kinds) ended
            it before it converged: the plan is its last accepted iterate (within the limits, no
            costlier than its start; ``success`` says whether it is usable). The status then
            begins with ``Deadline_Reached``.
    """

    q_traj: np.ndarray
    success: bool
    status: str
    best_effort: bool
    iterations: int
    wall_time: float
    cost: float
    terms: dict[str, float]
    paper_terms: dict[str, float]
    metrics: StepMetrics | None
    stage_costs: np.ndarray | None
    formulation: str
    solver: str
    lam_x: np.ndarray | None = field(default=None, repr=False)
    lam_g: np.ndarray | None = field(default=None, repr=False)
    deadline_cut: bool = False

    def summary(self) -> str:
        """One line: status, iterations, time, and the worst exact metrics."""
        m = self.metrics
        return (
            f"{self.formulation}/{self.solver}: {self.status} ({'ok' if self.success else 'NOT OK'}), "
            f"{self.iterations} it, {1e3 * self.wall_time:.2f} ms, cost {self.cost:.6g}, "
            f"min mu {m.mu.min():.4f}, min distance {m.min_distance.min():.4f} m, "
            f"max position error {m.position_error.max():.2e} m"
        )
