"""The interface every solver backend implements: one numeric solve on the packed NLP vectors.

A :class:`~lac_casadi.nlp.solvers.Solver` turns a request into the packed vectors
(x0: the initial plan, p: history, targets and weights) and hands them to its
backend. In-process backends (:class:`~lac_casadi.nlp.solvers.NlpBackend`: Ipopt,
sqpmethod, SLSQP) and generated ones (``lac_casadi.codegen.solver_lib``) implement
:class:`Backend`; :class:`BackendBase` gives the defaults of its optional
capabilities.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Backend", "BackendBase", "BackendResult", "SolveStats", "WarmStart", "nlpsol_stats"]


@dataclass(frozen=True)
class WarmStart:
    """Multipliers of a previous plan, shifted by one step, for a backend that takes them.

    Attributes:
        lam_x: (n,) bound multipliers, or ``None``.
        lam_g: (n,) step-constraint multipliers, or ``None``.
    """

    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None


@dataclass(frozen=True)
class BackendResult:
    """What one backend solve returns.

    Attributes:
        x: (n,) the plan vec(q_1..q_N) (the sequential formulation: q_k) [rad].
        lam_x: (n,) bound multipliers, or ``None`` (SLSQP has none).
        lam_g: (n,) step-constraint multipliers when the backend has the step
            constraints as ``g`` (:attr:`Backend.uses_step_multipliers`), else ``None``.
        iterations: Solver iterations.
        status: The solver's status text.
        success: The returned point is usable (what counts depends on the kind).
        stats: The backend's own statistics of this call (a generated kind's
            :class:`~lac_casadi.codegen.solver_lib.LacStats` copy), or ``None``.
        limit_excess: ``(bounds, steps)``: by how much ``x`` leaves the joint bounds and the
            velocity limits [rad] (each the largest excess, 0 within them), measured by a
            backend that :attr:`Backend.checks_limits`; else ``None``.
        deadline_cut: The solve's deadline (``SolverOptions.deadline``) ended it before it
            converged: ``x`` is its last accepted iterate.
    """

    x: np.ndarray
    lam_x: np.ndarray | None
    lam_g: np.ndarray | None
    iterations: int
    status: str
    success: bool
    stats: Any = None
    limit_excess: tuple[float, float] | None = None
    deadline_cut: bool = False


@dataclass(frozen=True)
class SolveStats:
    """Where the last solve of an in-process backend spent its time.

    Attributes:
        t_eval: Seconds in the NLP's function evaluations (cost, gradient, constraints, Hessian),
            as casadi's statistics report them (SciPy SLSQP: timed around each callback) [s].
        t_solver: Seconds in the solver's own work: its QPs (sqpmethod kinds), its linear algebra
            (Ipopt, fatrop: total minus evaluations), SciPy's SLSQP iterations [s].
    """

    t_eval: float
    t_solver: float


def nlpsol_stats(stats: dict[str, Any], qp: bool) -> SolveStats:
    """The :class:`SolveStats` of a casadi nlpsol from its ``stats()``: evaluations are the
    ``t_wall_nlp_*`` entries; ``qp``: the solver's time is ``t_wall_QP`` (sqpmethod), else the
    total less the evaluations (Ipopt, fatrop)."""
    t_eval = sum(float(v) for k, v in stats.items() if k.startswith("t_wall_nlp_"))
    if qp:
        return SolveStats(t_eval, float(stats.get("t_wall_QP", 0.0)))
    return SolveStats(t_eval, max(float(stats.get("t_wall_total", 0.0)) - t_eval, 0.0))


@runtime_checkable
class Backend(Protocol):
    """One NLP behind a numeric solve call.

    Attributes:
        uses_multipliers: :meth:`solve` uses ``warm.lam_x`` (the generated gn kinds
            do not: their dual QP starts from the unconstrained step).
        uses_step_multipliers: :meth:`solve` uses ``warm.lam_g`` and returns ``lam_g``.
        checks_limits: :meth:`solve` makes any finite ``x0`` feasible itself, with the projection of
            :meth:`~lac_casadi.nlp.problem.LacProblem.feasible_plan` (so it may be given the
            unprojected guess), and returns the plan's ``limit_excess``. The
            :class:`~lac_casadi.nlp.solvers.Solver` then skips its own projection and limit
            reductions (tested to give the same plans and statuses as with them).
        params: A parameter buffer of length ``n_params`` that :meth:`solve` reads
            when it is passed as ``p`` (the caller packs into it, no copy), or ``None``.
        last_stats: The statistics of the last call (generated gn kinds: the struct the
            C library writes into, overwritten by each solve; the in-process kinds: a
            :class:`SolveStats`), or ``None`` (before the first call, or a kind that measures nothing).
    """

    uses_multipliers: bool
    uses_step_multipliers: bool
    checks_limits: bool
    params: np.ndarray | None
    last_stats: Any

    def solve(self, x0: np.ndarray, p: np.ndarray, warm: WarmStart | None = None) -> BackendResult:
        """One solve from the feasible initial guess ``x0`` with parameters ``p``."""
        ...

    def position_errors(self, x: np.ndarray) -> np.ndarray | None:
        """(N, n_arms) flange position errors of plan ``x`` [m], or ``None`` if this backend cannot tell."""
        ...


class BackendBase:
    """Defaults of the optional capabilities of :class:`Backend`: multipliers taken, no step
    multipliers, limits checked by the solver, no parameter buffer, no statistics, no position errors."""

    uses_multipliers: bool = True
    uses_step_multipliers: bool = False
    checks_limits: bool = False
    params: np.ndarray | None = None
    last_stats: Any = None

    def solve(self, x0: np.ndarray, p: np.ndarray, warm: WarmStart | None = None) -> BackendResult:
        """One solve; every backend implements it."""
        raise NotImplementedError(f"{type(self).__name__} does not implement solve()")

    def position_errors(self, x: np.ndarray) -> np.ndarray | None:
        """``None``: the solver computes the position errors itself."""
        return None
