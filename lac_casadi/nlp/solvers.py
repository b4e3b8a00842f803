"""Solvers for the look-ahead NLP: Ipopt, sqpmethod + qrqp (Gauss-Newton) and SciPy SLSQP.

All share one interface, :meth:`Solver.solve`, and one contract: invalid input
raises :class:`~lac_casadi.errors.LacError` before any solve; numerical trouble
never raises, it returns a result with ``success=False`` and a status text.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np
from scipy.optimize import minimize

from ..errors import LacError
from .config import SolverOptions, Weights
from .problem import LacProblem, PlanRequest
from .result import LacResult

__all__ = ["Solver", "make_solver", "shift_plan"]

METHODS = ("ipopt", "sqp", "rti", "slsqp", "slsqp-fd")
FORMULATIONS = ("horizon", "sequential")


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


def _ipopt_options(options: SolverOptions, hess_lag, warm: bool) -> dict:
    ipopt = {
        "print_level": 0,
        "sb": "yes",
        "tol": options.tol,
        "max_iter": options.max_iter,
        "acceptable_tol": max(options.tol, 1e-6),
        "bound_relax_factor": 0.0,  # q_min <= q <= q_max exactly, not relaxed by 1e-8
    }
    if warm:
        ipopt.update(
            {
                "warm_start_init_point": "yes",
                "warm_start_bound_push": 1e-9,
                "warm_start_bound_frac": 1e-9,
                "warm_start_mult_bound_push": 1e-9,
                "bound_push": 1e-9,
                "bound_frac": 1e-9,
                "mu_init": 1e-4,
            }
        )
    opts = {"ipopt": ipopt, "print_time": False, "error_on_fail": False}
    if hess_lag is not None:
        opts["hess_lag"] = hess_lag
    return opts


def sqp_options(options: SolverOptions, hess_lag, rti: bool = False) -> dict:
    """sqpmethod + qrqp options; ``rti`` takes ``options.rti_steps`` full steps (no line search)."""
    opts = {
        "qpsol": "qrqp",
        "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
        "hess_lag": hess_lag,
        "max_iter": options.max_iter,
        # sqpmethod takes the full step after max_iter_ls failed backtracks; its default of 3
        # let long horizons (N = 20) diverge from a point near the optimum
        "max_iter_ls": 10,
        "tol_pr": options.tol,
        "tol_du": options.tol,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "print_time": False,
        "error_on_fail": False,
    }
    if rti:
        opts.update({"max_iter": options.rti_steps, "max_iter_ls": 0})
    return opts


# sqpmethod statuses that mean the returned point is usable: converged, a zero
# QP step (stationary for the convex QP model with the exact gradient, so a
# KKT point to working precision), or, for a real-time iteration, the k steps done.
SQP_CONVERGED = ("Solve_Succeeded", "Search_Direction_Becomes_Too_Small")
RTI_DONE = SQP_CONVERGED + ("Maximum_Iterations_Exceeded",)


def run_nlpsol(cold, warm, method: str, options: SolverOptions, x0, p, lbx, ubx, lam_x0=None):
    """One call of a CasADi nlpsol: ``(x, lam_x, iterations, status, converged)``.

    ``warm`` (Ipopt with its warm-start options) is used when multipliers from
    a previous plan are given; what counts as converged depends on the method.
    """
    use_warm = lam_x0 is not None and method == "ipopt" and options.warm_start
    solver = warm if use_warm else cold
    args = {"x0": x0, "p": p, "lbx": lbx, "ubx": ubx}
    if use_warm:
        args["lam_x0"] = lam_x0
    sol = solver(**args)
    st = solver.stats()
    status = str(st.get("return_status", "unknown"))
    if method == "ipopt":
        converged = bool(st.get("success", False))
    else:
        converged = status in (RTI_DONE if method == "rti" else SQP_CONVERGED)
    return (
        np.asarray(sol["x"]).ravel(),
        np.asarray(sol["lam_x"]).ravel(),
        int(st.get("iter_count", 0)),
        status,
        converged,
    )


class _Backend:
    """One NLP (horizon or one step) behind a uniform numeric solve call."""

    def __init__(self, fns, method: str, options: SolverOptions, lbx: np.ndarray, ubx: np.ndarray, name: str):
        self.method, self.options, self.lbx, self.ubx = method, options, lbx, ubx
        nlp = {"x": fns.x, "p": fns.p, "f": fns.cost(fns.x, fns.p)}
        if method == "ipopt":
            full = fns.gn_hessian if options.hessian == "gauss-newton" else fns.exact_hessian
            lam = full.mx_in()[2:]
            hess = ca.Function(
                f"{name}_hess_triu",
                [fns.x, fns.p, *lam],
                [ca.triu(full(fns.x, fns.p, *lam))],
                ["x", "p", "lam_f", "lam_g"],
                ["h"],
            )
            self.cold = ca.nlpsol(f"{name}_ipopt", "ipopt", nlp, _ipopt_options(options, hess, warm=False))
            self.warm = (
                ca.nlpsol(f"{name}_ipopt_warm", "ipopt", nlp, _ipopt_options(options, hess, warm=True))
                if options.warm_start
                else self.cold
            )
        elif method in ("sqp", "rti"):
            if options.hessian != "gauss-newton":
                raise LacError(
                    "sqpmethod is used with the Gauss-Newton Hessian only; set SolverOptions(hessian="
                    "'gauss-newton') or use method='ipopt' for the exact Hessian"
                )
            opts = sqp_options(options, fns.gn_hessian, rti=method == "rti")
            self.cold = self.warm = ca.nlpsol(f"{name}_{method}", "sqpmethod", nlp, opts)
        else:
            f = fns.cost(fns.x, fns.p)
            self.fg = ca.Function(f"{name}_fg", [fns.x, fns.p], [f, ca.gradient(f, fns.x)])
            self.f = fns.cost

    def solve(self, x0, p, lam_x0=None):
        """Returns (x, lam_x, iterations, status, success)."""
        if self.method in ("ipopt", "sqp", "rti"):
            return run_nlpsol(self.cold, self.warm, self.method, self.options, x0, p, self.lbx, self.ubx, lam_x0)
        if self.method == "slsqp":

            def fun(x):
                f, g = self.fg(x, p)
                return float(f), np.asarray(g).ravel()

            res = minimize(
                fun,
                x0,
                jac=True,
                method="SLSQP",
                bounds=list(zip(self.lbx, self.ubx)),
                options={"ftol": self.options.tol, "maxiter": self.options.max_iter},
            )
        else:
            res = minimize(
                lambda x: float(self.f(x, p)),
                x0,
                method="SLSQP",
                bounds=list(zip(self.lbx, self.ubx)),
                options={"ftol": self.options.tol, "maxiter": self.options.max_iter},
            )
        return np.asarray(res.x), None, int(res.nit), str(res.message), bool(res.success)


class Solver:
    """Solves a :class:`LacProblem` with one method and one formulation.

    Use :meth:`LacProblem.solver` to make one.
    """

    def __init__(
        self,
        problem: LacProblem,
        method: str,
        formulation: str,
        options: SolverOptions,
        *,
        backend=None,
        label: str | None = None,
    ):
        self.problem, self.method, self.formulation, self.options = problem, method, formulation, options
        self.label = label or method
        self._lo, self._hi = problem.bounds()
        self._packed_weights = (None, None)  # (weights, their packed vector): the loop reuses one Weights
        if backend is not None:  # e.g. a generated solver from lac_casadi.codegen
            self._backend = backend
            return
        lo, hi = problem.bounds()
        if formulation == "horizon":
            fns = problem.horizon_functions()
            self._backend = _Backend(
                fns, method, options, np.tile(lo, problem.horizon), np.tile(hi, problem.horizon), "lac_horizon"
            )
        else:
            fns = problem.sequential_functions()
            self._backend = _Backend(fns, method, options, lo, hi, "lac_step")

    @property
    def name(self) -> str:
        """``<formulation>/<label>``."""
        return f"{self.formulation}/{self.label}"

    @property
    def last_stats(self):
        """What a generated ``gn`` / ``gn-rti`` solver measured in its last call (iterations, QP
        iterations, evaluations, seconds in evaluations, QPs and in all), or ``None`` for the others."""
        return getattr(self._backend, "last_stats", None)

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
                ``None`` starts cold from ``request.q_current``. The sequential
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
            A :class:`LacResult`; never raises on numerical failure.

        Raises:
            LacError: for an invalid request or weights, before any solve.
        """
        prob = self.problem
        if not isinstance(request, PlanRequest):
            raise LacError(f"solve() takes a PlanRequest from LacProblem.request(), got {type(request).__name__}")
        if not skip_checks:
            request = prob.request(request.q_current, request.q_commanded, request.target_p, request.target_R)
        weights = weights or Weights()
        if not isinstance(weights, Weights):
            raise LacError(f"weights must be a lac_casadi.nlp.Weights, got {type(weights).__name__}")
        N, nq = prob.horizon, prob.nq
        lo, hi = self._lo, self._hi
        # a backend that takes no multipliers (the generated gn kinds) is not given shifted ones
        wants_lam = getattr(self._backend, "uses_multipliers", True)
        if warm is not None:
            guess = shift_plan(warm.q_traj)
            np.minimum(np.maximum(guess, lo, out=guess), hi, out=guess)
            lam = shift_plan(warm.lam_x, extrapolate=False) if wants_lam and warm.lam_x is not None else None
        else:
            guess = np.tile(np.clip(request.q_current, lo, hi), (N, 1))
            lam = None
        t0 = time.perf_counter()
        try:
            if self.formulation == "horizon":
                if self._packed_weights[0] is not weights:
                    self._packed_weights = (weights, prob.pack_weights(weights))
                # a generated backend offers its own parameter buffer: packed in place, no copy
                p = prob.pack_params_with(request, self._packed_weights[1], getattr(self._backend, "params", None))
                x, lam_x, iters, status, ok = self._backend.solve(
                    guess.reshape(-1), p, None if lam is None else lam.reshape(-1)
                )
                q_traj = x.reshape(N, nq)
                lam_traj = None if lam_x is None else lam_x.reshape(N, nq)
            else:
                q_traj, lam_traj, iters, status, ok = self._solve_sequential(request, weights, guess, lam)
        except Exception as exc:  # a solver must never take the loop down
            q_traj, lam_traj, iters, status, ok = guess, None, 0, f"solver error: {exc}", False
        wall = time.perf_counter() - t0

        # one reduction covers both checks: with finite bounds (the model requires them),
        # max(lo - q, q - hi) is NaN or +inf exactly when q is not finite
        violation = float(np.max(np.maximum(lo - q_traj, q_traj - hi)))
        if not math.isfinite(violation):
            status, ok, q_traj, lam_traj = f"{status}; non-finite solution discarded", False, guess, None
            violation = float(np.max(np.maximum(lo - q_traj, q_traj - hi)))
        if violation > 1e-8:
            status, ok = f"{status}; joint bounds violated by {violation:.3g} rad", False
        if evaluate:
            cost, terms, paper, metrics, stage_costs = prob.evaluate(q_traj, request, weights)
            pos_err = metrics.position_error
        else:
            cost, terms, paper, metrics, stage_costs = float("nan"), {}, {}, None, None
            fast = getattr(self._backend, "position_errors", None) if self.formulation == "horizon" else None
            # the gn backend returns the errors its solve call computed when q_traj is its plan
            pos_err = fast(q_traj) if fast is not None else prob.position_errors(q_traj, request.target_p)
        best_effort = ok and bool(pos_err.max() > prob.config.pose_tolerance)
        if best_effort:
            status = (
                f"{status}; best effort: position error {pos_err.max():.3g} m exceeds "
                f"{prob.config.pose_tolerance:g} m (target out of reach?)"
            )
        return LacResult(
            q_traj=q_traj,
            success=ok and not best_effort,
            status=status,
            best_effort=best_effort,
            iterations=iters,
            wall_time=wall,
            cost=cost,
            terms=terms,
            paper_terms=paper,
            metrics=metrics,
            stage_costs=stage_costs,
            formulation=self.formulation,
            solver=self.label,
            lam_x=lam_traj,
        )

    def _solve_sequential(self, request: PlanRequest, weights: Weights, guess: np.ndarray, lam):
        prob = self.problem
        targets = prob.pack_targets(request)
        hist = [row for row in request.q_commanded]
        x0 = guess[0]
        q_traj, lams, iters, statuses, ok = [], [], 0, [], True
        w = prob.pack_weights(weights)
        for k in range(prob.horizon):
            p = np.concatenate([hist[-3], hist[-2], hist[-1], targets[:, k], w])
            x, lam_x, it, status, success = self._backend.solve(x0, p, None if lam is None else lam[k])
            if not np.all(np.isfinite(x)):
                x, success, status = x0, False, f"{status} (non-finite step {k})"
            q_traj.append(x)
            lams.append(lam_x)
            hist.append(x)
            x0 = x  # Algorithm 1: the next step starts from this step's optimum
            iters += it
            ok = ok and success
            if not success:
                statuses.append(f"step {k}: {status}")
        status = "; ".join(statuses) if statuses else "all steps converged"
        lam_traj = None if lams[0] is None else np.vstack(lams)
        return np.vstack(q_traj), lam_traj, iters, status, ok


def make_solver(problem: LacProblem, method: str, formulation: str, options: SolverOptions) -> Solver:
    """Check the names and build a :class:`Solver`."""
    if method not in METHODS:
        raise LacError(f"unknown solver method {method!r}; valid methods are: {', '.join(METHODS)}")
    if formulation not in FORMULATIONS:
        raise LacError(f"unknown formulation {formulation!r}; valid formulations are: {', '.join(FORMULATIONS)}")
    return Solver(problem, method, formulation, options)
