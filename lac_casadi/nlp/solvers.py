"""Solvers for the look-ahead NLP: Ipopt, sqpmethod + DAQP (Gauss-Newton) and SciPy SLSQP.

All share one interface, :meth:`Solver.solve`, and one contract: invalid input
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

__all__ = ["Solver", "horizon_reference", "make_solver", "shift_plan"]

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


# The QP solver of the sqpmethod kinds (in-process and generated): DAQP, a dual active-set method,
# shipped in the casadi wheel with its headers and a static library (so the generated C links it).
# qrqp, used before, returned steps that broke the rate-limit constraints by up to 1e-5 rad while
# reporting success (and failed outright on some cold real-time iterations).
QPSOL = "daqp"


def sqp_options(options: SolverOptions, hess_lag, rti: bool = False) -> dict:
    """sqpmethod + DAQP options; ``rti`` takes ``options.rti_steps`` full steps (no line search)."""
    opts = {
        "qpsol": QPSOL,
        # DAQP's default primal tolerance (1e-6) let rate-limited steps overshoot by 1e-7 rad
        "qpsol_options": {"error_on_fail": False, "daqp": {"primal_tol": 1e-11, "dual_tol": 1e-11}},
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


def run_nlpsol(
    cold, warm, method: str, options: SolverOptions, x0, p, lbx, ubx, lam_x0=None, *, lbg=None, ubg=None, lam_g0=None
):
    """One call of a CasADi nlpsol: ``(x, lam_x, iterations, status, converged)``, then ``lam_g`` if constrained.

    ``warm`` (Ipopt with its warm-start options) is used when multipliers from
    a previous plan are given (``lam_x0``); what counts as converged depends on the method.

    Args:
        lbg, ubg: Bounds of the NLP's constraints ``g`` (e.g. :meth:`LacProblem.step_constraint_bounds`
            [rad]); give both for an NLP built with ``g``, neither for one without.
        lam_g0: Constraint multipliers of a previous plan, used with ``lam_x0`` by the warm solver.

    Returns:
        ``(x, lam_x, iterations, status, converged)`` without ``lbg``; with it, the constraint
        multipliers ``lam_g`` follow as a sixth element.
    """
    if (lbg is None) != (ubg is None):
        raise LacError("run_nlpsol: give both lbg and ubg (an NLP with constraints g) or neither")
    use_warm = lam_x0 is not None and method == "ipopt" and options.warm_start
    solver = warm if use_warm else cold
    args = {"x0": x0, "p": p, "lbx": lbx, "ubx": ubx}
    if lbg is not None:
        args["lbg"], args["ubg"] = lbg, ubg
    if use_warm:
        args["lam_x0"] = lam_x0
        if lam_g0 is not None and lbg is not None:
            args["lam_g0"] = lam_g0
    sol = solver(**args)
    st = solver.stats()
    status = str(st.get("return_status", "unknown"))
    if method == "ipopt":
        converged = bool(st.get("success", False))
    else:
        converged = status in (RTI_DONE if method == "rti" else SQP_CONVERGED)
    out = (
        np.asarray(sol["x"]).ravel(),
        np.asarray(sol["lam_x"]).ravel(),
        int(st.get("iter_count", 0)),
        status,
        converged,
    )
    return out if lbg is None else (*out, np.asarray(sol["lam_g"]).ravel())


class _Backend:
    """One NLP (horizon or one step) behind a uniform numeric solve call.

    Args:
        fns: The NLP's functions (:meth:`LacProblem.horizon_functions` or
            :meth:`LacProblem.sequential_functions`).
        method: One of :data:`METHODS`.
        options: Solver options.
        lbx, ubx: Default bounds of x [rad]; :meth:`solve` may replace them per call.
        name: Base name of the CasADi functions.
        lbg, ubg: Bounds of ``fns.g`` (the joint steps) [rad]: the NLP gets the step
            constraints when both are given, none when neither is.

    Attributes:
        uses_step_multipliers: :meth:`solve` takes ``lam_g0`` and returns ``lam_g`` (the
            constrained nlpsol kinds).
    """

    def __init__(
        self,
        fns,
        method: str,
        options: SolverOptions,
        lbx: np.ndarray,
        ubx: np.ndarray,
        name: str,
        *,
        lbg: np.ndarray | None = None,
        ubg: np.ndarray | None = None,
    ):
        if (lbg is None) != (ubg is None):
            raise LacError("_Backend: give both lbg and ubg (the step constraints) or neither")
        self.method, self.options, self.lbx, self.ubx = method, options, lbx, ubx
        self.lbg, self.ubg = lbg, ubg
        self.uses_step_multipliers = lbg is not None and method in ("ipopt", "sqp", "rti")
        nlp = {"x": fns.x, "p": fns.p, "f": fns.cost(fns.x, fns.p)}
        if lbg is not None:
            nlp["g"] = fns.g(fns.x, fns.p)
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
            if lbg is not None:
                # SLSQP takes c(x) >= 0: ubg - g(x) and g(x) - lbg on the rows with a finite
                # bound; g is linear in x, so its Jacobian is one constant matrix
                self.g = fns.g
                A = np.asarray(ca.Function(f"{name}_g_jac", [fns.x, fns.p], [ca.jacobian(nlp["g"], fns.x)])(0, 0))
                self._upper, self._lower = np.isfinite(ubg), np.isfinite(lbg)
                self._g_jac = np.vstack([-A[self._upper], A[self._lower]])

    def solve(self, x0, p, lam_x0=None, *, lbx=None, ubx=None, lam_g0=None):
        """One solve from ``x0`` with parameters ``p``.

        Args:
            x0: Initial guess; feasible for the bounds and the step constraints.
            p: Parameter vector.
            lam_x0: Bound multipliers of a previous plan (Ipopt's warm start).
            lbx, ubx: Bounds of x for this call [rad] (the sequential formulation's per-step
                boxes); the constructor's if ``None``.
            lam_g0: Step-constraint multipliers of a previous plan (Ipopt's warm start).

        Returns:
            ``(x, lam_x, iterations, status, success)``, then ``lam_g`` when
            ``uses_step_multipliers``.
        """
        lbx = self.lbx if lbx is None else lbx
        ubx = self.ubx if ubx is None else ubx
        if self.method in ("ipopt", "sqp", "rti"):
            return run_nlpsol(
                self.cold,
                self.warm,
                self.method,
                self.options,
                x0,
                p,
                lbx,
                ubx,
                lam_x0,
                lbg=self.lbg,
                ubg=self.ubg,
                lam_g0=lam_g0,
            )
        constraints = ()
        if self.lbg is not None:
            ubg, lbg = self.ubg[self._upper], self.lbg[self._lower]
            upper, lower, jac = self._upper, self._lower, self._g_jac

            def steps(x):
                g = np.asarray(self.g(x, p)).ravel()
                return np.concatenate([ubg - g[upper], g[lower] - lbg])

            constraints = ({"type": "ineq", "fun": steps, "jac": lambda x: jac},)
        # Ipopt's gradient-based scaling (nlp_scaling_max_gradient = 100): SLSQP's line search
        # failed on the step-limited horizon NLP, whose gradients reach 1e3-1e4, and
        # converged once the cost was scaled so; ftol then applies to the scaled cost. The
        # factor comes from one CasADi gradient at x0 for slsqp-fd too: it only sets the scale.
        scale = 100.0 / max(float(np.max(np.abs(np.asarray(self.fg(x0, p)[1])))), 100.0)
        options = {"ftol": self.options.tol, "maxiter": self.options.max_iter}
        if self.method == "slsqp":

            def fun(x):
                f, g = self.fg(x, p)
                return scale * float(f), scale * np.asarray(g).ravel()

            res = minimize(
                fun, x0, jac=True, method="SLSQP", bounds=list(zip(lbx, ubx)), constraints=constraints, options=options
            )
        else:
            res = minimize(
                lambda x: scale * float(self.f(x, p)),
                x0,
                method="SLSQP",
                bounds=list(zip(lbx, ubx)),
                constraints=constraints,
                options=options,
            )
        return np.asarray(res.x), None, int(res.nit), str(res.message), bool(res.success)


def horizon_reference(problem: LacProblem, options: SolverOptions, name: str = "lac_reference") -> _Backend:
    """In-process Ipopt on the whole-horizon NLP, joint bounds and rate limits included.

    The slow reference the generated solvers are checked against (tests, ``lac-casadi bench``):
    its ``solve(x0, p)`` returns ``(x, lam_x, iterations, status, success, lam_g)``.
    """
    lo, hi = problem.bounds()
    lbg, ubg = problem.step_constraint_bounds()
    N = problem.horizon
    return _Backend(
        problem.horizon_functions(), "ipopt", options, np.tile(lo, N), np.tile(hi, N), name, lbg=lbg, ubg=ubg
    )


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
        self._max_step = problem.max_step()
        self._packed_weights = (None, None)  # (weights, their packed vector): the loop reuses one Weights
        if backend is not None:  # e.g. a generated solver from lac_casadi.codegen
            self._backend = backend
            return
        lo, hi = problem.bounds()
        if formulation == "horizon":
            fns = problem.horizon_functions()
            lbg, ubg = problem.step_constraint_bounds()
            self._backend = _Backend(
                fns,
                method,
                options,
                np.tile(lo, problem.horizon),
                np.tile(hi, problem.horizon),
                "lac_horizon",
                lbg=lbg,
                ubg=ubg,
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
        lo, hi = self._lo, self._hi
        q_last = request.q_commanded[-1]
        guess, lam, lam_g = self._initial_guess(request, warm)
        # checked once here: no solver runs when no first step can reach the bounds
        infeasible = prob.start_infeasibility(q_last)
        t0 = time.perf_counter()
        if infeasible is not None:
            q_traj, lam_traj, lam_g_traj, iters, status, ok = guess, None, None, 0, infeasible, False
        else:
            try:
                q_traj, lam_traj, lam_g_traj, iters, status, ok = self._run(request, weights, guess, lam, lam_g)
            except Exception as exc:  # a solver must never take the loop down
                q_traj, lam_traj, lam_g_traj, iters, status, ok = guess, None, None, 0, f"solver error: {exc}", False
        wall = time.perf_counter() - t0

        # one reduction covers both checks: with finite bounds (the model requires them),
        # max(lo - q, q - hi) is NaN or +inf exactly when q is not finite
        violation = float(np.max(np.maximum(lo - q_traj, q_traj - hi)))
        if not math.isfinite(violation):
            status, ok = f"{status}; non-finite solution discarded", False
            q_traj, lam_traj, lam_g_traj = guess, None, None
            violation = float(np.max(np.maximum(lo - q_traj, q_traj - hi)))
        if violation > 1e-8:
            status, ok = f"{status}; joint bounds violated by {violation:.3g} rad", False
        if infeasible is None:  # an infeasible start's status already says why its plan cannot keep them
            # one reduction over all N steps, the first against the last command; -inf where unlimited
            excess = float(np.max(np.abs(np.diff(q_traj, axis=0, prepend=q_last[None])) - self._max_step))
            if excess > 1e-8:
                status, ok = f"{status}; joint velocity limits violated by {excess:.3g} rad per step", False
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
            lam_g=lam_g_traj,
        )

    def _initial_guess(self, request: PlanRequest, warm: LacResult | None):
        """(N, nq) feasible initial plan, and the shifted multipliers (lam_x, lam_g) or ``None``."""
        prob, N = self.problem, self.problem.horizon
        # a backend that takes no multipliers (the generated gn kinds) is not given shifted ones
        wants_lam = getattr(self._backend, "uses_multipliers", True)
        wants_lam_g = getattr(self._backend, "uses_step_multipliers", False)
        lam = lam_g = None
        if warm is not None:
            guess = shift_plan(warm.q_traj)
            if wants_lam and warm.lam_x is not None:
                lam = shift_plan(warm.lam_x, extrapolate=False)
            if wants_lam_g and warm.lam_g is not None:
                lam_g = shift_plan(warm.lam_g, extrapolate=False)
        else:
            guess = np.tile(request.q_current, (N, 1))
        # the shifted plan's extrapolated last step, or a cold start away from the last command,
        # may break the velocity limits: every kind starts from a feasible point
        return prob.feasible_plan(guess, request.q_commanded[-1]), lam, lam_g

    def _run(self, request: PlanRequest, weights: Weights, guess: np.ndarray, lam, lam_g):
        """The backend call(s): ``(q_traj, lam_x, lam_g, iterations, status, converged)``."""
        prob = self.problem
        if self.formulation != "horizon":
            return self._solve_sequential(request, weights, guess, lam)
        N, nq = prob.horizon, prob.nq
        if self._packed_weights[0] is not weights:
            self._packed_weights = (weights, prob.pack_weights(weights))
        # a generated backend offers its own parameter buffer: packed in place, no copy
        p = prob.pack_params_with(request, self._packed_weights[1], getattr(self._backend, "params", None))
        lam_x0 = None if lam is None else lam.reshape(-1)
        if getattr(self._backend, "uses_step_multipliers", False):
            out = self._backend.solve(guess.reshape(-1), p, lam_x0, lam_g0=None if lam_g is None else lam_g.reshape(-1))
        else:
            out = self._backend.solve(guess.reshape(-1), p, lam_x0)
        # a backend returns lam_g after the five common results when it has the step constraints
        x, lam_x, iters, status, ok, *rest = out
        lam_g_out = rest[0] if rest else None
        return (
            x.reshape(N, nq),
            None if lam_x is None else lam_x.reshape(N, nq),
            None if lam_g_out is None else np.asarray(lam_g_out).reshape(N, nq),
            iters,
            status,
            ok,
        )

    def _solve_sequential(self, request: PlanRequest, weights: Weights, guess: np.ndarray, lam):
        """Algorithm 1: one NLP per step, each with the box [max(lo, q_{k-1} - s), min(hi, q_{k-1} + s)]."""
        prob = self.problem
        targets = prob.pack_targets(request)
        hist = [row for row in request.q_commanded]
        x0 = guess[0]
        q_traj, lams, iters, statuses, ok = [], [], 0, [], True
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
            x, lam_x, it, status, success = self._backend.solve(
                x0, p, None if lam is None else lam[k], lbx=lbx, ubx=ubx
            )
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
        lam_traj = None if any(row is None for row in lams) else np.vstack(lams)
        return np.vstack(q_traj), lam_traj, None, iters, status, ok


def make_solver(problem: LacProblem, method: str, formulation: str, options: SolverOptions) -> Solver:
    """Check the names and build a :class:`Solver`."""
    if method not in METHODS:
        raise LacError(f"unknown solver method {method!r}; valid methods are: {', '.join(METHODS)}")
    if formulation not in FORMULATIONS:
        raise LacError(f"unknown formulation {formulation!r}; valid formulations are: {', '.join(FORMULATIONS)}")
    return Solver(problem, method, formulation, options)
