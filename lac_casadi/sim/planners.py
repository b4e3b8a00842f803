"""What computes the next q_d plan at each look-ahead update: one declared interface, three planners.

* :class:`LacPlanner`: the look-ahead NLP (any :class:`PlanSolver`: in-process or generated).
* :class:`~lac_casadi.sim.peers.MinkPlanner`: the peer baseline, one differential-IK step of mink.
* :class:`FaultyPlanner`: fault injection around either, for testing the loop's fallback.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..nlp import ProblemConfig, Weights
from ..nlp.problem import PlanRequest
from .settings import FaultInjection

__all__ = ["FaultyPlanner", "LacPlanner", "PlanInput", "PlanSolver", "Planner", "PlannerResult"]


class PlannerResult(Protocol):
    """What the loop reads of a planner's result (:class:`~lac_casadi.nlp.LacResult` is one).

    Attributes:
        q_traj: (N, nq) planned q_d at the next N updates [rad].
        success: The solve converged and the plan meets its tolerance.
        status: Why not, or the solver's status text.
        best_effort: Converged, but the targets are out of reach (the plan is applied and counted).
        wall_time: The solve's measured time [s].
        deadline_cut: The solve's deadline ended it first (the plan is its last accepted iterate).
    """

    @property
    def q_traj(self) -> np.ndarray: ...
    @property
    def success(self) -> bool: ...
    @property
    def status(self) -> str: ...
    @property
    def best_effort(self) -> bool: ...
    @property
    def wall_time(self) -> float: ...
    @property
    def deadline_cut(self) -> bool: ...


@dataclass(frozen=True)
class PlanInput:
    """The inputs of one look-ahead update.

    Attributes:
        q: (nq,) measured configuration [rad].
        history: (3, nq) the q_d of the last three updates, oldest first [rad].
        target_positions: (N, n_arms, 3) flange positions at the next N updates [m].
        target_rotations: (N, n_arms, 3, 3) flange rotations there.
        target_twists: (N, n_arms, 6) flange world twists there [m/s, rad/s].
        dt: The update period [s].
    """

    q: np.ndarray
    history: np.ndarray
    target_positions: np.ndarray
    target_rotations: np.ndarray
    target_twists: np.ndarray
    dt: float


class Planner(Protocol):
    """A look-ahead planner of the loop: ``horizon`` knots of q_d per update.

    A solve never raises on numerical trouble: it returns ``success=False`` and a status.
    """

    @property
    def horizon(self) -> int:
        """N: knots per plan, one update period apart."""
        ...

    def plan(self, inputs: PlanInput, warm: PlannerResult | None) -> PlannerResult:
        """The plan of one update; ``warm`` is the last plan the loop accepted (``None`` at first)."""
        ...


class PlanProblem(Protocol):
    """What the loop reads of a solver's problem (:class:`~lac_casadi.nlp.LacProblem` is one)."""

    @property
    def horizon(self) -> int: ...
    @property
    def config(self) -> ProblemConfig: ...


class PlanSolver(Protocol):
    """A solver of the look-ahead NLP (:class:`~lac_casadi.nlp.Solver` is one)."""

    @property
    def problem(self) -> PlanProblem: ...

    def solve(
        self,
        request: PlanRequest,
        weights: Weights | None = None,
        warm: PlannerResult | None = None,
        *,
        skip_checks: bool = False,
        evaluate: bool = True,
    ) -> PlannerResult:
        """Plan q_{t+1..t+N} for one update."""
        ...


class LacPlanner:
    """The look-ahead planner: one solve of the NLP per update.

    Args:
        solver: The NLP's solver; its problem's horizon step is the update period.
        weights: The objective weights.
    """

    def __init__(self, solver: PlanSolver, weights: Weights) -> None:
        self.solver, self.weights = solver, weights

    @property
    def horizon(self) -> int:
        """N of the solver's problem."""
        return self.solver.problem.horizon

    def plan(self, inputs: PlanInput, warm: PlannerResult | None) -> PlannerResult:
        """Solve the update's NLP, warm-started from ``warm``, without the exact metrics."""
        # The inputs are valid by construction (finite state, validated trajectory).
        request = PlanRequest(inputs.q, inputs.history, inputs.target_positions, inputs.target_rotations)
        return self.solver.solve(request, self.weights, warm=warm, skip_checks=True, evaluate=False)


class FaultyPlanner:
    """Wraps a planner and corrupts a random fraction of its results (after they are computed).

    Args:
        planner: The planner.
        faults: Which faults, how often, and their seed.
        budget_ms: The run's time budget [ms] (an overrun reports 10x it; 1 s without one).

    Attributes:
        injected: Faults injected so far.
    """

    def __init__(self, planner: Planner, faults: FaultInjection, budget_ms: float | None) -> None:
        self.planner, self.faults, self.budget_ms = planner, faults, budget_ms
        self.rng = np.random.default_rng(faults.seed)
        self.injected = 0

    @property
    def horizon(self) -> int:
        """The wrapped planner's N."""
        return self.planner.horizon

    def plan(self, inputs: PlanInput, warm: PlannerResult | None) -> PlannerResult:
        """The wrapped planner's result, or with probability ``faults.rate`` a corrupted copy of it."""
        res = self.planner.plan(inputs, warm)
        if self.rng.random() >= self.faults.rate:
            return res
        self.injected += 1
        kind = self.faults.kind
        if kind == "mixed":
            kind = ("fail", "nan", "overrun")[int(self.rng.integers(3))]
        if kind == "fail":
            return dataclasses.replace(res, success=False, status="injected fault: failed", best_effort=False)
        if kind == "nan":
            return dataclasses.replace(res, q_traj=np.full_like(res.q_traj, np.nan), success=True)
        over = 10 * self.budget_ms / 1e3 if self.budget_ms is not None else 1.0
        return dataclasses.replace(res, wall_time=max(res.wall_time, over))
