"""The Solver of the look-ahead NLP: one interface over every backend.

All kinds share one interface, :meth:`Solver.solve`, and one contract: invalid input
raises :class:`~lac_casadi.errors.LacError` before any solve; numerical trouble
never raises, it returns a result with ``success=False`` and a status text.

Every kind keeps the joint velocity limits |q_k - q_{k-1}| <= s (s =
:meth:`LacProblem.max_step`, q_0 the last command) as hard constraints: the
horizon NLP as the linear constraints ``g`` of
:meth:`LacProblem.horizon_functions` (nlpsol ``lbg``/``ubg``; SLSQP linear
inequalities), the sequential formulation as per-step bounds on q_k. Whatever
the kind, a plan that breaks them by more than 1e-8 rad is not a success (a QP
solver's tolerance, or a single rti step with no later iteration to repair it,
would otherwise pass it on).

The in-process backends live in :mod:`lac_casadi.nlp.nlp_backend` (re-exported here);
generated ones in :mod:`lac_casadi.codegen`. One factory for every kind:
:func:`lac_casadi.codegen.registry.make_solver`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputError
from .backend import Backend, SolveStats, WarmStart
from .config import SolverOptions, Weights, deadline_refused
from .lifted import LIFTED_METHODS, LiftedBackend
from .nlp_backend import (
    METHODS,
    NLPSOL_METHODS,
    QPSOL,
    RTI_DONE,
    SQP_CONVERGED,
    NlpBackend,
    horizon_reference,
    ipopt_options,
    run_nlpsol,
    sqp_options,
)
from .request import PlanRequest
from .result import LacResult

if TYPE_CHECKING:
    from .problem import LacProblem

__all__ = [
    "FORMULATIONS",
    "METHODS",
    "NLPSOL_METHODS",
    "QPSOL",
    "RTI_DONE",
    "SQP_CONVERGED",
    "NlpBackend",
    "Solver",
    "horizon_reference",
    "ipopt_options",
    "make_solver",
    "run_nlpsol",
    "shift_plan",
    "sqp_options",
]

FORMULATIONS = ("horizon", "sequential")
# A plan beyond the joint bounds or the velocity limits by more than this is not a success [rad]
LIMIT_TOL = 1e-8


def shift_plan(q_traj: np.ndarray, extrapolate: bool = True) -> np.ndarray:
    """Shift a plan one step forward (the warm start between updates).

    The new last step continues the plan with zero jerk, q_{N+1} = 3 q_N - 3 q_{N-1} + q_{N-2}
    (linear with two steps, repeated with one). Repeating q_N instead would stop the plan dead
    in one step, whose jerk the next solve must first undo: at N = 40 that step alone was
    most of the warm start's cost. ``extrapolate=False`` repeats q_N (for multipliers).
    """
    q_traj = np.asarray(q_traj, dtype=float)
    n = len(q_traj)
    out = np.empty_like(q_traj)
    out[:-1] = q_traj[1:]
    if not extrapolate or n == 1:
        out[-1] = q_traj[-1]
    elif n == 2:
        np.subtract(2 * q_traj[-1], q_traj[-2], out=out[-1])
    else:
        np.add(3 * (q_traj[-1] - q_traj[-2]), q_traj[-3], out=out[-1])
    return out


@dataclass
class _Plan:
    """A plan as the backend call(s) left it, before the limit checks."""

    q_traj: np.ndarray
    lam_x: np.ndarray | None
    lam_g: np.ndarray | None
    iterations: int
    status: str
    ok: bool
    limit_excess: tuple[float, float] | None = None  # (bounds, steps) [rad], from a backend that checks_limits
    deadline_cut: bool = False  # the backend's deadline ended the solve (BackendResult.deadline_cut)


class Solver:
    """Solves a :class:`LacProblem` with one method and one formulation.

    Use :meth:`LacProblem.solver` (in-process kinds) or
    :func:`lac_casadi.codegen.registry.make_solver` (every kind) to make one.

    Args:
        problem: The problem.
        method: The solver kind (``"ipopt"``, ``"sqp"``, ..., or a generated kind's name).
        formulation: ``"horizon"`` or ``"sequential"``.
        options: Solver options.
        backend: The backend that solves (e.g. a generated solver from
            :mod:`lac_casadi.codegen`); an in-process :class:`NlpBackend` if ``None``.
        label: The solver's name in results (default ``method``).

    Attributes:
        build: The cache entry (:class:`~lac_casadi.codegen.build.BuildInfo`) of a generated
            solver, or ``None``.
    """

    def __init__(
        self,
        problem: LacProblem,
        method: str,
        formulation: str,
        options: SolverOptions,
        *,
        backend: Backend | None = None,
        label: str | None = None,
    ) -> None:
        self.problem, self.method, self.formulation, self.options = problem, method, formulation, options
        self.label = label or method
        self.build: Any = None
        self._lo, self._hi = problem.bounds()
        self._max_step = problem.max_step()
        self._packed_weights = (None, None)  # (weights, their packed vector): the loop reuses one Weights
        if backend is not None and not isinstance(backend, Backend):
            raise InputError(
                f"backend {type(backend).__name__} does not implement lac_casadi.nlp.backend.Backend "
                "(subclass BackendBase and implement solve)"
            )
        if method in LIFTED_METHODS and formulation != "horizon":
            raise InputError(f"solver method {method!r} solves the horizon formulation only (its state-lifted form)")
        self._sequential_stats: SolveStats | None = None  # the sum over the last sequential solve's steps
        if backend is not None and formulation != "horizon":
            raise InputError("a given backend solves the horizon formulation only; use formulation='horizon'")
        self._backend: Backend = backend if backend is not None else self._in_process_backend()

    def _in_process_backend(self) -> Backend:
        problem, lo, hi = self.problem, self._lo, self._hi
        if self.method in LIFTED_METHODS:  # make_solver admits them for the horizon formulation only
            return LiftedBackend(problem, self.method, self.options)
        if self.formulation == "horizon":
            lbg, ubg = problem.step_constraint_bounds()
            N = problem.horizon
            fns = problem.horizon_functions()
            return NlpBackend(
                fns, self.method, self.options, np.tile(lo, N), np.tile(hi, N), "lac_horizon", lbg=lbg, ubg=ubg
            )
        return NlpBackend(problem.sequential_functions(), self.method, self.options, lo, hi, "lac_step")

    @property
    def name(self) -> str:
        """``<formulation>/<label>``."""
        return f"{self.formulation}/{self.label}"

    @property
    def backend(self) -> Backend:
        """The backend that solves (:class:`~lac_casadi.nlp.backend.Backend`)."""
        return self._backend

    @property
    def last_stats(self) -> Any:
        """What the backend measured in its last call: a generated gn solver the C library's ``lac_stats``
        (iterations, QP iterations, evaluations, seconds in evaluations, QPs and in all), the in-process
        kinds a :class:`~lac_casadi.nlp.backend.SolveStats` (the sequential formulation: summed over the
        plan's steps), the generated sqp and rti kinds ``None``."""
        return self._sequential_stats if self.formulation == "sequential" else self._backend.last_stats

    def solve(
        self,
        request: PlanRequest,
        weights: Weights | None = None,
        warm: LacResult | None = None,
        *,
        skip_checks: bool = False,
        evaluate: bool = True,
    ) -> LacResult:
        """Plan q_{t+1..t+N} for one update.

        Args:
            request: The validated inputs (:meth:`LacProblem.request`).
            weights: Objective weights; the defaults if ``None``.
            warm: The previous update's result. Its plan, shifted by one step,
                is the initial guess (and its multipliers warm-start Ipopt).
                ``None`` starts cold from ``request.q_current``. Either guess is first
                made feasible (:meth:`LacProblem.feasible_plan`). The sequential
                formulation follows Algorithm 1: each step starts from the one
                before, the first from the shifted plan's first step.
            skip_checks: Skip re-validating ``request`` (for a hot loop whose
                requests come from :meth:`LacProblem.request`).
            evaluate: Evaluate the plan exactly (:meth:`LacProblem.evaluate`: the
                terms, the method's terms and the metrics). ``False`` is the control
                loop's fast path: only the flange position errors are computed (for
                the best-effort check), and ``cost``, ``terms``, ``paper_terms``,
                ``metrics`` and ``stage_costs`` are NaN, empty or ``None``.

        Returns:
            A :class:`LacResult`; never raises on numerical failure. It is not a success when
            the last command lies too far outside the joint bounds for any plan to keep the
            velocity limits (status ``"infeasible: ..."``; no solver runs), or when the plan
            leaves the joint bounds or a step exceeds :meth:`LacProblem.max_step`, by more than
            1e-8 rad (the status says by how much).

        Raises:
            InputError: for an invalid request or weights, before any solve.
            Exception: any exception of the backend other than ``RuntimeError`` (a programming
                error), unchanged.
        """
        t0 = time.perf_counter()  # wall_time is the whole call: checks, warm start, solve, limits, result
        request, weights = self._checked(request, weights, skip_checks)
        q_last = request.q_commanded[-1]
        # checked once here: no solver runs when no first step can reach the bounds
        infeasible = self.problem.start_infeasibility(q_last)
        # a backend that checks the limits itself is given the unprojected guess (it projects it
        # as feasible_plan does) and reports the plan's excess; the projected guess is then made
        # only where a failed plan falls back to it
        in_backend = infeasible is None and self._backend.checks_limits and self.formulation == "horizon"
        raw, lam, lam_g = self._initial_guess(request, warm)
        guess = None if in_backend else self.problem.feasible_plan(raw, q_last)
        if infeasible is not None:
            plan = _Plan(guess, None, None, 0, infeasible, False)
        else:
            try:
                plan = self._run(request, weights, raw if in_backend else guess, lam, lam_g)
            except RuntimeError as exc:
                # CasADi reports a numerical failure inside a solve (an evaluation that fails, a
                # factorisation) as RuntimeError: a failed solve, with its text. Any other
                # exception is a programming error and propagates, never disguised as a failure.
                guess = self.problem.feasible_plan(raw, q_last) if guess is None else guess
                plan = _Plan(guess, None, None, 0, f"solver error: {exc}", False)
        if plan.limit_excess is not None and np.isfinite(plan.q_traj).all():
            self._judge_excess(plan, *plan.limit_excess)
        else:  # measured here; a non-finite plan is replaced by the projected guess
            guess = self.problem.feasible_plan(raw, q_last) if guess is None else guess
            self._check_limits(plan, guess, q_last, check_steps=infeasible is None)
        return self._result(plan, request, weights, t0, evaluate)

    def _checked(self, request: PlanRequest, weights: Weights | None, skip_checks: bool) -> tuple[PlanRequest, Weights]:
        """The request (re-validated unless ``skip_checks``) and the weights (the defaults for ``None``)."""
        if not isinstance(request, PlanRequest):
            raise InputError(f"solve() takes a PlanRequest from LacProblem.request(), got {type(request).__name__}")
        if not skip_checks:
            request = self.problem.request(request.q_current, request.q_commanded, request.target_p, request.target_R)
        weights = weights or Weights()
        if not isinstance(weights, Weights):
            raise InputError(f"weights must be a lac_casadi.nlp.Weights, got {type(weights).__name__}")
        return request, weights

    def _check_limits(self, plan: _Plan, guess: np.ndarray, q_last: np.ndarray, *, check_steps: bool) -> None:
        """Fail a plan (in place) that is not finite or leaves the joint bounds or velocity limits."""
        lo, hi = self._lo, self._hi
        # one reduction covers both checks: with finite bounds (the model requires them),
        # max(lo - q, q - hi) is NaN or +inf exactly when q is not finite
        violation = float(np.max(np.maximum(lo - plan.q_traj, plan.q_traj - hi)))
        if not math.isfinite(violation):
            plan.status, plan.ok = f"{plan.status}; non-finite solution discarded", False
            plan.q_traj, plan.lam_x, plan.lam_g = guess, None, None
            violation = float(np.max(np.maximum(lo - plan.q_traj, plan.q_traj - hi)))
        excess = -math.inf
        if check_steps:  # an infeasible start's status already says why its plan cannot keep them
            # one reduction over all N steps, the first against the last command; -inf where unlimited
            steps = np.abs(np.diff(plan.q_traj, axis=0, prepend=q_last[None]))
            excess = float(np.max(steps - self._max_step))
        self._judge_excess(plan, violation, excess)

    @staticmethod
    def _judge_excess(plan: _Plan, bounds: float, steps: float) -> None:
        """Fail a plan (in place) whose joint-bound or velocity-limit excess [rad] is beyond LIMIT_TOL."""
        if bounds > LIMIT_TOL:
            plan.status, plan.ok = f"{plan.status}; joint bounds violated by {bounds:.3g} rad", False
        if steps > LIMIT_TOL:
            plan.status = f"{plan.status}; joint velocity limits violated by {steps:.3g} rad per step"
            plan.ok = False

    def _position_errors(self, q_traj: np.ndarray, request: PlanRequest) -> np.ndarray:
        """(N, n_arms) flange position errors [m]: the backend's if it has them, else the problem's."""
        # the gn backend returns the errors its solve call computed when q_traj is its plan
        fast = self._backend.position_errors(q_traj) if self.formulation == "horizon" else None
        return fast if fast is not None else self.problem.position_errors(q_traj, request.target_p)

    def _result(self, plan: _Plan, request: PlanRequest, weights: Weights, t0: float, evaluate: bool) -> LacResult:
        """The typed result: the exact evaluation (or only the position errors) and the best-effort check;
        its wall time runs from ``t0`` (``time.perf_counter``) to just before the result is made."""
        prob = self.problem
        if evaluate:
            cost, terms, paper, metrics, stage_costs = prob.evaluate(plan.q_traj, request, weights)
            pos_err = metrics.position_error
        else:
            cost, terms, paper, metrics, stage_costs = float("nan"), {}, {}, None, None
            pos_err = self._position_errors(plan.q_traj, request)
        status, ok = plan.status, plan.ok
        best_effort = ok and bool(pos_err.max() > prob.config.pose_tolerance)
        if best_effort:
            status = (
                f"{status}; best effort: position error {pos_err.max():.3g} m exceeds "
                f"{prob.config.pose_tolerance:g} m (target out of reach?)"
            )
        return LacResult(
            q_traj=plan.q_traj,
            success=ok and not best_effort,
            status=status,
            best_effort=best_effort,
            iterations=plan.iterations,
            wall_time=time.perf_counter() - t0,
            cost=cost,
            terms=terms,
            paper_terms=paper,
            metrics=metrics,
            stage_costs=stage_costs,
            formulation=self.formulation,
            solver=self.label,
            lam_x=plan.lam_x,
            lam_g=plan.lam_g,
            deadline_cut=plan.deadline_cut,
        )

    def _initial_guess(
        self, request: PlanRequest, warm: LacResult | None
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """(N, nq) initial plan (not yet made feasible: :meth:`LacProblem.feasible_plan`), and the
        shifted multipliers (lam_x, lam_g) or ``None``."""
        N = self.problem.horizon
        # a backend that takes no multipliers (the generated gn kinds) is not given shifted ones
        lam = lam_g = None
        if warm is not None:
            guess = shift_plan(warm.q_traj)
            if self._backend.uses_multipliers and warm.lam_x is not None:
                lam = shift_plan(warm.lam_x, extrapolate=False)
            if self._backend.uses_step_multipliers and warm.lam_g is not None:
                lam_g = shift_plan(warm.lam_g, extrapolate=False)
        else:
            guess = np.tile(request.q_current, (N, 1))
        # the shifted plan's extrapolated last step, or a cold start away from the last command,
        # may break the velocity limits: every kind starts from a feasible point (solve projects
        # it, or the backend does: Backend.checks_limits)
        return guess, lam, lam_g

    def _run(
        self,
        request: PlanRequest,
        weights: Weights,
        guess: np.ndarray,
        lam: np.ndarray | None,
        lam_g: np.ndarray | None,
    ) -> _Plan:
        """The backend call(s) of one update."""
        prob = self.problem
        if self.formulation != "horizon":
            return self._solve_sequential(request, weights, guess, lam)
        N, nq = prob.horizon, prob.nq
        if self._packed_weights[0] is not weights:
            self._packed_weights = (weights, prob.pack_weights(weights))
        # a generated backend offers its own parameter buffer: packed in place, no copy
        p = prob.pack_params_with(request, self._packed_weights[1], self._backend.params)
        lam_g0 = lam_g.reshape(-1) if lam_g is not None and self._backend.uses_step_multipliers else None
        start = None
        if lam is not None or lam_g0 is not None:
            start = WarmStart(lam_x=None if lam is None else lam.reshape(-1), lam_g=lam_g0)
        out = self._backend.solve(guess.reshape(-1), p, start)
        return _Plan(
            out.x.reshape(N, nq),
            None if out.lam_x is None else out.lam_x.reshape(N, nq),
            None if out.lam_g is None else np.asarray(out.lam_g).reshape(N, nq),
            out.iterations,
            out.status,
            out.success,
            out.limit_excess if self._backend.checks_limits else None,
            out.deadline_cut,
        )

    def _solve_sequential(
        self, request: PlanRequest, weights: Weights, guess: np.ndarray, lam: np.ndarray | None
    ) -> _Plan:
        """Algorithm 1: one NLP per step, each with the box [max(lo, q_{k-1} - s), min(hi, q_{k-1} + s)]."""
        prob = self.problem
        backend = self._backend  # an NlpBackend: the constructor built it (it takes per-step bounds)
        targets = prob.pack_targets(request)
        hist = [row for row in request.q_commanded]
        x0 = guess[0]
        q_traj, lams, iters, statuses, ok = [], [], 0, [], True
        t_eval = t_solver = 0.0
        self._sequential_stats = None
        w = prob.pack_weights(weights)
        lo, hi, s = self._lo, self._hi, self._max_step
        for k in range(prob.horizon):
            lbx, ubx = np.maximum(lo, hist[-1] - s), np.minimum(hi, hist[-1] + s)
            if np.any(lbx > ubx):
                # only after a step that left the bounds by more than s (the start was checked):
                # no later step can keep both, so the plan holds that step
                statuses.append(f"step {k}: no step keeps the joint bounds and the velocity limits")
                q_traj += [hist[-1]] * (prob.horizon - k)
                lams += [None] * (prob.horizon - k)
                ok = False
                break
            p = np.concatenate([hist[-3], hist[-2], hist[-1], targets[:, k], w])
            start = None if lam is None else WarmStart(lam_x=lam[k])
            out = backend.solve(x0, p, start, lbx=lbx, ubx=ubx)
            x, success, status = out.x, out.success, out.status
            if isinstance(out.stats, SolveStats):
                t_eval, t_solver = t_eval + out.stats.t_eval, t_solver + out.stats.t_solver
                self._sequential_stats = SolveStats(t_eval, t_solver)
            if not np.all(np.isfinite(x)):
                x, success, status = x0, False, f"{status} (non-finite step {k})"
            q_traj.append(x)
            lams.append(out.lam_x)
            hist.append(x)
            x0 = x  # Algorithm 1: the next step starts from this step's optimum
            iters += out.iterations
            ok = ok and success
            if not success:
                statuses.append(f"step {k}: {status}")
        status = "; ".join(statuses) if statuses else "all steps converged"
        lam_traj = None if any(row is None for row in lams) else np.vstack(lams)
        return _Plan(np.vstack(q_traj), lam_traj, None, iters, status, ok)


def make_solver(
    problem: LacProblem, method: str, formulation: str = "horizon", options: SolverOptions | None = None
) -> Solver:
    """An in-process :class:`Solver` after checking the names (what :meth:`LacProblem.solver` calls).

    Every kind, generated ones included, comes from :func:`lac_casadi.codegen.registry.make_solver`,
    which calls this one for the in-process kinds.

    Raises:
        InputError: an unknown method or formulation (the message lists the valid ones).
    """
    if method not in METHODS + LIFTED_METHODS:
        valid = ", ".join(METHODS + LIFTED_METHODS)
        raise InputError(f"unknown solver method {method!r}; valid methods are: {valid}")
    if method in LIFTED_METHODS and formulation != "horizon":
        raise InputError(f"solver method {method!r} solves the horizon formulation only (its state-lifted form)")
    if formulation not in FORMULATIONS:
        raise InputError(f"unknown formulation {formulation!r}; valid formulations are: {', '.join(FORMULATIONS)}")
    if options is not None and options.deadline is not None:
        raise deadline_refused(f"the in-process {method!r}")
    return Solver(problem, method, formulation, options or SolverOptions())
