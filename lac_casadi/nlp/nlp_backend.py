"""The in-process backends: CasADi nlpsol (Ipopt, sqpmethod + DAQP) and SciPy SLSQP.

:class:`NlpBackend` implements :class:`~lac_casadi.nlp.backend.Backend` for the
kinds ipopt, sqp, rti, slsqp and slsqp-fd on one NLP (the horizon or one step of
the sequential formulation). The option builders here are shared with the
generated kinds (``lac_casadi.codegen``), which bake the same options into C.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
from scipy.optimize import minimize

from ..errors import InputError
from ..symbolic.threads import casadi_locked
from .backend import BackendBase, BackendResult, SolveStats, WarmStart, nlpsol_stats
from .config import SolverOptions

if TYPE_CHECKING:
    from .problem import HorizonFunctions, LacProblem

__all__ = [
    "METHODS",
    "NLPSOL_METHODS",
    "QPSOL",
    "NlpBackend",
    "horizon_reference",
    "ipopt_options",
    "run_nlpsol",
    "sqp_options",
]

METHODS = ("ipopt", "sqp", "rti", "slsqp", "slsqp-fd")
# the methods solved by a CasADi nlpsol (the others by SciPy)
NLPSOL_METHODS = ("ipopt", "sqp", "rti")


def ipopt_options(options: SolverOptions, hess_lag: ca.Function | None, warm: bool) -> dict[str, Any]:
    """nlpsol options of Ipopt; ``warm`` adds the warm-start options (a start from a previous plan)."""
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
    opts: dict[str, Any] = {"ipopt": ipopt, "print_time": False, "error_on_fail": False}
    if hess_lag is not None:
        opts["hess_lag"] = hess_lag
    return opts


# The QP solver of the sqpmethod kinds (in-process and generated): DAQP, a dual active-set method,
# shipped in the casadi wheel with its headers and a static library (so the generated C links it).
# qrqp, used before, returned steps that broke the rate-limit constraints by up to 1e-5 rad while
# reporting success (and failed outright on some cold real-time iterations).
QPSOL = "daqp"


def sqp_options(options: SolverOptions, hess_lag: ca.Function, rti: bool = False) -> dict[str, Any]:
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
    cold: ca.Function,
    warm: ca.Function,
    method: str,
    options: SolverOptions,
    x0: np.ndarray,
    p: np.ndarray,
    lbx: np.ndarray,
    ubx: np.ndarray,
    lam_x0: np.ndarray | None = None,
    *,
    lbg: np.ndarray | None = None,
    ubg: np.ndarray | None = None,
    lam_g0: np.ndarray | None = None,
) -> BackendResult:
    """One call of a CasADi nlpsol.

    ``warm`` (Ipopt with its warm-start options) is used when multipliers from
    a previous plan are given (``lam_x0``); what counts as converged depends on the method.

    Args:
        cold, warm: The nlpsol without and with Ipopt's warm-start options (the same object
            for the sqpmethod kinds).
        method: ``"ipopt"``, ``"sqp"`` or ``"rti"``.
        options: Solver options (``warm_start`` enables ``warm``).
        x0, p, lbx, ubx: Initial guess, parameters and bounds of x.
        lam_x0: Bound multipliers of a previous plan, or ``None``.
        lbg, ubg: Bounds of the NLP's constraints ``g`` (e.g. :meth:`LacProblem.step_constraint_bounds`
            [rad]); give both for an NLP built with ``g``, neither for one without.
        lam_g0: Constraint multipliers of a previous plan, used with ``lam_x0`` by the warm solver.

    Returns:
        The result; ``lam_g`` is set when the NLP has ``g`` (``lbg`` given).

    Raises:
        InputError: only one of ``lbg`` and ``ubg`` is given.
    """
    if (lbg is None) != (ubg is None):
        raise InputError("run_nlpsol: give both lbg and ubg (an NLP with constraints g) or neither")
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
    return BackendResult(
        x=np.asarray(sol["x"]).ravel(),
        lam_x=np.asarray(sol["lam_x"]).ravel(),
        lam_g=None if lbg is None else np.asarray(sol["lam_g"]).ravel(),
        iterations=int(st.get("iter_count", 0)),
        status=status,
        success=converged,
        stats=nlpsol_stats(st, qp=method != "ipopt"),
    )


class NlpBackend(BackendBase):
    """One NLP (horizon or one step) solved in-process by CasADi nlpsol or SciPy SLSQP.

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
        uses_step_multipliers: :meth:`solve` takes ``warm.lam_g`` and returns ``lam_g`` (the
            constrained nlpsol kinds).

    Raises:
        InputError: only one of ``lbg`` and ``ubg``, or sqpmethod with the exact Hessian.
    """

    @casadi_locked
    def __init__(
        self,
        fns: HorizonFunctions,
        method: str,
        options: SolverOptions,
        lbx: np.ndarray,
        ubx: np.ndarray,
        name: str,
        *,
        lbg: np.ndarray | None = None,
        ubg: np.ndarray | None = None,
    ) -> None:
        if (lbg is None) != (ubg is None):
            raise InputError("NlpBackend: give both lbg and ubg (the step constraints) or neither")
        self.method, self.options, self.lbx, self.ubx = method, options, lbx, ubx
        self.lbg, self.ubg = lbg, ubg
        self.uses_step_multipliers = lbg is not None and method in NLPSOL_METHODS
        nlp = {"x": fns.x, "p": fns.p, "f": fns.cost(fns.x, fns.p)}
        if lbg is not None:
            nlp["g"] = fns.g(fns.x, fns.p)
        if method == "ipopt":
            self._build_ipopt(fns, nlp, name)
        elif method in ("sqp", "rti"):
            if options.hessian != "gauss-newton":
                raise InputError(
                    "sqpmethod is used with the Gauss-Newton Hessian only; set SolverOptions(hessian="
                    "'gauss-newton') or use method='ipopt' for the exact Hessian"
                )
            opts = sqp_options(options, fns.gn_hessian, rti=method == "rti")
            self.cold = self.warm = ca.nlpsol(f"{name}_{method}", "sqpmethod", nlp, opts)
        else:
            self._build_slsqp(fns, nlp, name)

    def _build_ipopt(self, fns: HorizonFunctions, nlp: dict, name: str) -> None:
        """Ipopt with the chosen Hessian's upper triangle, cold and (with warm_start) warm."""
        options = self.options
        full = fns.gn_hessian if options.hessian == "gauss-newton" else fns.exact_hessian
        lam = full.mx_in()[2:]
        hess = ca.Function(
            f"{name}_hess_triu",
            [fns.x, fns.p, *lam],
            [ca.triu(full(fns.x, fns.p, *lam))],
            ["x", "p", "lam_f", "lam_g"],
            ["h"],
        )
        self.cold = ca.nlpsol(f"{name}_ipopt", "ipopt", nlp, ipopt_options(options, hess, warm=False))
        self.warm = (
            ca.nlpsol(f"{name}_ipopt_warm", "ipopt", nlp, ipopt_options(options, hess, warm=True))
            if options.warm_start
            else self.cold
        )

    def _build_slsqp(self, fns: HorizonFunctions, nlp: dict, name: str) -> None:
        """The cost (and gradient) functions SLSQP calls, and the step constraints as c(x) >= 0."""
        f = fns.cost(fns.x, fns.p)
        self.fg = ca.Function(f"{name}_fg", [fns.x, fns.p], [f, ca.gradient(f, fns.x)])
        self.f = fns.cost
        # the Gauss-Newton Hessian's diagonal at x (lam_f = 1): it sets the cost's scale per solve
        lam_g = ca.MX.zeros(fns.gn_hessian.size1_in(3), fns.gn_hessian.size2_in(3))
        self.h_diag = ca.Function(f"{name}_h_diag", [fns.x, fns.p], [ca.diag(fns.gn_hessian(fns.x, fns.p, 1, lam_g))])
        if self.lbg is not None:
            # SLSQP takes c(x) >= 0: ubg - g(x) and g(x) - lbg on the rows with a finite
            # bound; g is linear in x, so its Jacobian is one constant matrix
            self.g = fns.g
            A = np.asarray(ca.Function(f"{name}_g_jac", [fns.x, fns.p], [ca.jacobian(nlp["g"], fns.x)])(0, 0))
            self._upper, self._lower = np.isfinite(self.ubg), np.isfinite(self.lbg)
            self._g_jac = np.vstack([-A[self._upper], A[self._lower]])

    @casadi_locked
    def solve(
        self,
        x0: np.ndarray,
        p: np.ndarray,
        warm: WarmStart | None = None,
        *,
        lbx: np.ndarray | None = None,
        ubx: np.ndarray | None = None,
    ) -> BackendResult:
        """One solve from ``x0`` with parameters ``p``.

        Args:
            x0: Initial guess; feasible for the bounds and the step constraints.
            p: Parameter vector.
            warm: Multipliers of a previous plan (Ipopt's warm start); ``None`` starts cold.
            lbx, ubx: Bounds of x for this call [rad] (the sequential formulation's per-step
                boxes); the constructor's if ``None``.
        """
        lbx = self.lbx if lbx is None else lbx
        ubx = self.ubx if ubx is None else ubx
        if self.method in NLPSOL_METHODS:
            result = run_nlpsol(
                self.cold,
                self.warm,
                self.method,
                self.options,
                x0,
                p,
                lbx,
                ubx,
                None if warm is None else warm.lam_x,
                lbg=self.lbg,
                ubg=self.ubg,
                lam_g0=None if warm is None else warm.lam_g,
            )
        else:
            result = self._solve_slsqp(x0, p, lbx, ubx)
        self.last_stats = result.stats
        return result

    def _slsqp_constraints(self, p: np.ndarray) -> tuple[dict, ...]:
        """SciPy's inequality constraints for the step limits (none without them)."""
        if self.lbg is None:
            return ()
        ubg, lbg = self.ubg[self._upper], self.lbg[self._lower]
        upper, lower, jac = self._upper, self._lower, self._g_jac

        def steps(x: np.ndarray) -> np.ndarray:
            g = np.asarray(self.g(x, p)).ravel()
            return np.concatenate([ubg - g[upper], g[lower] - lbg])

        return ({"type": "ineq", "fun": steps, "jac": lambda x: jac},)

    def slsqp_scaling(self, x0: np.ndarray, p: np.ndarray) -> tuple[float, float]:
        """The cost factor and the absolute ``ftol`` SciPy's SLSQP is given for a solve from ``x0``.

        SLSQP starts its quasi-Newton model from the identity. The LAC costs' curvature is set by
        the smoothing term (2 w5 / dt^6 = 2e4 per joint with the defaults) and the pose term, so
        the cost is divided by the largest diagonal entry of the Gauss-Newton Hessian at ``x0``
        (never multiplied: the factor is at most 1). The scaled model then starts close to the true
        curvature instead of taking first steps some 1e4 times too long and backtracking from them.
        SLSQP's ``ftol`` is an absolute bound on the scaled cost's decrease, so it is made
        relative: ``tol`` times the scaled cost at ``x0``. slsqp-fd uses the same factor (one
        CasADi evaluation: it only sets the scale).

        Returns:
            (factor [-], ftol in scaled cost units).
        """
        curvature = float(np.max(np.asarray(self.h_diag(x0, p))))
        scale = 1.0 / max(curvature, 1.0) if np.isfinite(curvature) else 1.0
        f0 = abs(float(self.f(x0, p))) * scale
        ftol = self.options.tol * f0 if np.isfinite(f0) and f0 > 0 else self.options.tol
        return scale, ftol

    def _solve_slsqp(self, x0: np.ndarray, p: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> BackendResult:
        """SciPy SLSQP with CasADi gradients (slsqp) or finite differences (slsqp-fd)."""
        constraints = self._slsqp_constraints(p)
        scale, ftol = self.slsqp_scaling(x0, p)
        options = {"ftol": ftol, "maxiter": self.options.max_iter}
        bounds = list(zip(lbx, ubx, strict=True))
        t_eval = [0.0]  # seconds in the cost and gradient callbacks (the step constraints are linear)

        def timed(fn: Callable[[np.ndarray], Any]) -> Callable[[np.ndarray], Any]:
            def call(x: np.ndarray) -> Any:
                t0 = time.perf_counter()
                out = fn(x)
                t_eval[0] += time.perf_counter() - t0
                return out

            return call

        if self.method == "slsqp":

            def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
                f, g = self.fg(x, p)
                return scale * float(f), scale * np.asarray(g).ravel()

            jac = True
        else:

            def fun(x: np.ndarray) -> float:
                return scale * float(self.f(x, p))

            jac = None
        t0 = time.perf_counter()
        res = minimize(timed(fun), x0, jac=jac, method="SLSQP", bounds=bounds, constraints=constraints, options=options)
        stats = SolveStats(t_eval[0], max(time.perf_counter() - t0 - t_eval[0], 0.0))
        return BackendResult(np.asarray(res.x), None, None, int(res.nit), str(res.message), bool(res.success), stats)


def horizon_reference(problem: LacProblem, options: SolverOptions, name: str = "lac_reference") -> NlpBackend:
    """In-process Ipopt on the whole-horizon NLP, joint bounds and rate limits included.

    The slow reference the generated solvers are checked against (tests, ``lac-casadi bench``):
    ``solve(x0, p)`` returns a :class:`~lac_casadi.nlp.backend.BackendResult` with ``lam_g``.
    """
    lo, hi = problem.bounds()
    lbg, ubg = problem.step_constraint_bounds()
    N = problem.horizon
    return NlpBackend(
        problem.horizon_functions(), "ipopt", options, np.tile(lo, N), np.tile(hi, N), name, lbg=lbg, ubg=ubg
    )
