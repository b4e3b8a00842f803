"""The library peers: the horizon NLP in its state-lifted form, solved by casadi's structure-exploiting solvers.

The horizon NLP over q_1..q_N becomes an optimal control problem with the state
x_k = (q_k, q_{k-1}, q_{k-2}) (k = 0..N, x_0 fixed by the last three commands), the control
u_k = q_{k+1} (k = 0..N-1), the dynamics x_{k+1} = (u_k, q_k, q_{k-1}), the joint bounds on
u_k and the velocity limits |u_k - q_k| <= s as stage constraints. The stage cost is the
horizon NLP's, so the optimum is the same plan. Two solvers of the casadi wheel exploit that
stage structure:

* ``fatrop``: casadi's fatrop (an interior-point method for optimal control) with the exact
  Hessian; it accepts no user Hessian, so no Gauss-Newton model;
* ``sqp-hpipm``: ``sqpmethod`` with HPIPM (a Riccati-based interior-point QP solver) and the
  same generalised Gauss-Newton Hessian the ``gn`` and ``sqp`` kinds use.

Both are bench peers of the generated ``gn`` solver (``lac-casadi bench``): the same NLP, the
same packed parameters, behind the :class:`~lac_casadi.nlp.backend.Backend` protocol.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from ..errors import InputError
from ..symbolic.threads import casadi_locked
from .backend import BackendBase, BackendResult, WarmStart, nlpsol_stats
from .config import SolverOptions
from .nlp_backend import sqp_options

if TYPE_CHECKING:
    from .problem import LacProblem

__all__ = ["LIFTED_METHODS", "LiftedBackend", "lift", "unlift"]

LIFTED_METHODS = ("fatrop", "sqp-hpipm")
# sqpmethod statuses that mean the returned point is usable (as for the sqp kind)
_SQP_CONVERGED = ("Solve_Succeeded", "Search_Direction_Becomes_Too_Small")
# fatrop's return codes, by name where the name is known
_FATROP_STATUS = {"0": "Solve_Succeeded", "1": "Maximum_Iterations_Exceeded"}


class LiftedBackend(BackendBase):
    """The horizon NLP of ``problem`` in its state-lifted form, solved by ``method``.

    Its :meth:`solve` takes and returns the horizon NLP's vectors (x = vec(q_1..q_N), the packed
    parameters of :meth:`LacProblem.pack_params`), so a :class:`~lac_casadi.nlp.solvers.Solver`
    drives it like any other backend.

    Args:
        problem: The problem (its horizon, stage functions, bounds and velocity limits).
        method: ``"fatrop"`` or ``"sqp-hpipm"``.
        options: ``tol`` and ``max_iter`` are used.

    Raises:
        InputError: an unknown method.
    """

    uses_multipliers = False

    @casadi_locked
    def __init__(self, problem: LacProblem, method: str, options: SolverOptions | None = None) -> None:
        if method not in LIFTED_METHODS:
            raise InputError(f"unknown lifted method {method!r}; use one of: {', '.join(LIFTED_METHODS)}")
        self.method, self.options = method, options or SolverOptions()
        self.nq, self.N = problem.nq, problem.horizon
        # fatrop takes x_0 = (q_0, q_{-1}, q_{-2}) as an equality of stage 0; HPIPM as equal bounds on x_0
        self._x0_as_bounds = method == "sqp-hpipm"
        nlp, hess = _lifted_nlp(problem, initial_constraint=not self._x0_as_bounds)
        self._lbx, self._ubx, self._lbg, self._ubg = _lifted_bounds(problem, not self._x0_as_bounds)
        if method == "fatrop":
            opts = _fatrop_options(self.options, list(self._lbg == self._ubg))
        else:
            opts = _hpipm_options(self.options, hess, problem)
        plugin = "fatrop" if method == "fatrop" else "sqpmethod"
        self._solver = ca.nlpsol(f"lac_lifted_{method.replace('-', '_')}", plugin, nlp, opts)

    @casadi_locked
    def solve(self, x0: np.ndarray, p: np.ndarray, warm: WarmStart | None = None) -> BackendResult:
        """One solve from the plan ``x0`` (vec(q_1..q_N)); the lifted initial guess comes from it and ``p``."""
        nq, N = self.nq, self.N
        plan = np.asarray(x0, dtype=float).reshape(N, nq)
        hist = np.asarray(p[: 3 * nq], dtype=float).reshape(3, nq)  # oldest first: q_{-2}, q_{-1}, q_0
        lbx, ubx = self._lbx, self._ubx
        if self._x0_as_bounds:
            x_init = np.concatenate([hist[2], hist[1], hist[0]])
            lbx, ubx = lbx.copy(), ubx.copy()
            lbx[: 3 * nq] = ubx[: 3 * nq] = x_init
        sol = self._solver(x0=lift(hist, plan), p=p, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg)
        st = self._solver.stats()
        self.last_stats = nlpsol_stats(st, qp=self.method == "sqp-hpipm")
        status = str(st.get("return_status", "unknown"))
        if self.method == "fatrop":  # fatrop's return_status is its integer code: 0 converged, 1 the cap
            success = bool(st.get("success", False))
            status = _FATROP_STATUS.get(status, f"fatrop_failed (return code {status})")
            status = "Solve_Succeeded" if success else status
        else:
            success = status in _SQP_CONVERGED
        return BackendResult(
            x=unlift(np.asarray(sol["x"]).ravel(), nq, N).ravel(),
            lam_x=None,
            lam_g=None,
            iterations=int(st.get("iter_count", 0)),
            status=status,
            success=success,
        )


def lift(hist: np.ndarray, plan: np.ndarray) -> np.ndarray:
    """The lifted vector (x_0, u_0, x_1, ..., x_N) of a plan (N, nq) after the history (3, nq), oldest first."""
    path = np.vstack([hist, plan])  # q_{-2}, q_{-1}, q_0, q_1, ..., q_N
    N = plan.shape[0]
    parts = []
    for k in range(N + 1):
        parts.append(np.concatenate([path[k + 2], path[k + 1], path[k]]))  # x_k = (q_k, q_{k-1}, q_{k-2})
        if k < N:
            parts.append(plan[k])  # u_k = q_{k+1}
    return np.concatenate(parts)


def unlift(z: np.ndarray, nq: int, N: int) -> np.ndarray:
    """The plan (N, nq), the controls u_0..u_{N-1}, of a lifted vector."""
    stride = 4 * nq  # x_k (3 nq) then u_k (nq)
    return np.array([z[k * stride + 3 * nq : (k + 1) * stride] for k in range(N)])


def _lifted_nlp(problem: LacProblem, initial_constraint: bool) -> tuple[dict[str, ca.MX], ca.Function]:
    """The lifted NLP (x, p, f, g) and its generalised Gauss-Newton Hessian of the Lagrangian.

    g is ordered as HPIPM reads it, per stage k: the gap (u_k, q_k, q_{k-1}) - x_{k+1}, then the
    velocity rows u_k - q_k; with ``initial_constraint`` stage 0 also has x_0 - (q_0, q_{-1}, q_{-2}).
    """
    nq, N, nt, st = problem.nq, problem.horizon, problem.n_target, problem.stage
    p = ca.MX.sym("p", problem.n_params)
    hist = ca.reshape(p[: 3 * nq], nq, 3)
    T = ca.reshape(p[3 * nq : 3 * nq + nt * N], nt, N)
    w, sw = p[3 * nq + nt * N : 3 * nq + nt * N + 5], p[3 * nq + nt * N + 5 :]
    X = [ca.MX.sym(f"x{k}", 3 * nq) for k in range(N + 1)]
    U = [ca.MX.sym(f"u{k}", nq) for k in range(N)]
    order, g, f, blocks = [], [], 0, []
    dt3 = problem.config.dt**3
    jerk_c = ca.DM([-3.0, 3.0, -1.0, 1.0]) / dt3  # on (q_k, q_{k-1}, q_{k-2}, u_k)
    jerk_block = ca.kron(ca.mtimes(jerk_c, jerk_c.T), ca.DM.eye(nq))
    for k in range(N):
        q, q1, q2 = X[k][:nq], X[k][nq : 2 * nq], X[k][2 * nq :]
        order += [X[k], U[k]]
        gap = ca.vertcat(U[k], q, q1) - X[k + 1]
        g.append(gap if not initial_constraint else -gap)  # HPIPM: A x_k + B u_k - x_{k+1}; fatrop the other sign
        if k == 0 and initial_constraint:
            g.append(X[0] - ca.vertcat(hist[:, 2], hist[:, 1], hist[:, 0]))
        g.append(U[k] - q)
        f += st.cost(U[k], q, q1, q2, T[:, k], w)
        H_u = st.hessian(U[k], T[:, k], sw)
        blocks.append(2 * w[4] * jerk_block + ca.diagcat(ca.MX(3 * nq, 3 * nq), H_u))
    order.append(X[N])
    blocks.append(ca.MX(3 * nq, 3 * nq))
    z = ca.vertcat(*order)
    # The cost divided by the jerk term's Hessian diagonal 2 w5 / dt^6 (at least 1): the solvers'
    # tolerances on the gradient then mean a step of about that size in rad (the unscaled Hessian's
    # diagonal runs to 1e5-1e6, so tol 1e-8 would ask for steps of 1e-13 rad)
    scale = ca.fmax(1.0, 2 * w[4] / problem.config.dt**6)
    nlp = {"x": z, "p": p, "f": f / scale, "g": ca.vertcat(*g)}
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", nlp["g"].shape[0])
    H = lam_f / scale * ca.diagcat(*blocks)
    hess = ca.Function(
        "lac_lifted_gn_hessian", [z, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"], ["hess"]
    ).expand()  # fmt: skip (SX: evaluated as fast as the expanded NLP)
    return nlp, hess


def _lifted_bounds(problem: LacProblem, initial_constraint: bool) -> tuple[np.ndarray, ...]:
    """(lbx, ubx, lbg, ubg) of the lifted NLP: joint bounds on the controls, the velocity limits as g."""
    nq, N = problem.nq, problem.horizon
    lo, hi = problem.bounds()
    s = problem.max_step()
    free = np.full(3 * nq, np.inf)
    lbx = np.concatenate([np.concatenate([-free, lo]) for _ in range(N)] + [-free])
    ubx = np.concatenate([np.concatenate([free, hi]) for _ in range(N)] + [free])
    lbg, ubg = [], []
    for k in range(N):
        initial = [np.zeros(3 * nq)] if k == 0 and initial_constraint else []
        lbg += [np.zeros(3 * nq), *initial, -s]
        ubg += [np.zeros(3 * nq), *initial, s]
    return lbx, ubx, np.concatenate(lbg), np.concatenate(ubg)


def _fatrop_options(options: SolverOptions, equality: list[bool]) -> dict:
    """fatrop with structure detection (``equality``: which rows of g are equalities), the exact
    Hessian (it takes no other), quiet."""
    return {
        "structure_detection": "auto",
        "equality": [bool(e) for e in equality],
        "expand": True,
        "print_time": False,
        "error_on_fail": False,
        "fatrop": {"print_level": 0, "tol": options.tol, "max_iter": options.max_iter},
    }


def _hpipm_options(options: SolverOptions, hess: ca.Function, problem: LacProblem) -> dict:
    """The sqp kind's sqpmethod options (:func:`~lac_casadi.nlp.nlp_backend.sqp_options`) with HPIPM on the
    stage structure (given: N, nx, nu, ng) instead of DAQP, and the expanded NLP."""
    nq, N = problem.nq, problem.horizon
    structure = {"N": N, "nx": [3 * nq] * (N + 1), "nu": [nq] * N + [0], "ng": [nq] * N + [0]}
    opts = sqp_options(options, hess)
    opts.update(
        {"qpsol": "hpipm", "qpsol_options": {"error_on_fail": False, "hpipm": {"iter_max": 100}, **structure},
         "expand": True}
    )  # fmt: skip
    return opts
