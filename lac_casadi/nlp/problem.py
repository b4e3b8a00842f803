"""The look-ahead problem: inputs, the horizon and sequential NLPs in MX, and exact evaluation.

Building and solving are separate. A :class:`LacProblem` is built once from a
symbolic model and a :class:`~lac_casadi.nlp.config.ProblemConfig`; it can be
inspected (sizes, term names, the stage and horizon functions) and hands out
solvers (:meth:`LacProblem.solver`) that turn a :class:`PlanRequest` into a
:class:`~lac_casadi.nlp.result.LacResult`.

The horizon NLP is composed in MX from the SX stage function with
``Function.map(N)``: the stage code is the same whatever N is, and the horizon
never becomes one inlined SX graph.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ..geometry import matrix_to_quat, quat_to_matrix
from ..robots.model import RobotModel
from ..symbolic.kinematics import SymbolicModel
from ..symbolic.threads import CASADI_LOCK, casadi_locked
from .config import ProblemConfig, SolverOptions, Weights
from .request import PlanRequest, make_request
from .result import StepMetrics
from .solvers import Solver, make_solver
from .stages import TARGET_PER_ARM, TERM_NAMES, FusedStage, build_fused_stage, build_stage

# quat_to_matrix, matrix_to_quat: re-exported from lac_casadi.geometry (users import them from here)
__all__ = ["HorizonFunctions", "LacProblem", "PlanRequest", "quat_to_matrix", "matrix_to_quat"]


@dataclass(frozen=True)
class HorizonFunctions:
    """MX functions of the whole-horizon NLP (decision x = vec(q_1..q_N), parameters p).

    Attributes:
        cost: ``(x, p) -> f``.
        gn_hessian: ``(x, p, lam_f, lam_g) -> H``, the Gauss-Newton Hessian
            lam_f (blockdiag_k H_k + 2 w5 D^T D) (full symmetric, banded). It is
            the Hessian of the Lagrangian lam_f f + lam_g^T g that nlpsol's
            ``hess_lag`` option takes: lam_g has one entry per row of ``g``
            (N nq) and does not appear, since ``g`` is linear.
        exact_hessian: The same with the exact stage Hessians.
        terms: ``(x, p) -> (5, N)`` unweighted stage terms.
        g: ``(x, p) -> (N nq,)`` the joint steps vec(q_k - q_{k-1}), k = 1..N,
            ordered step by step like x, q_0 being the last command (the
            history's last row, p[2 nq : 3 nq]) [rad]; bounded by
            :meth:`LacProblem.step_constraint_bounds`.
    """

    x: ca.MX
    p: ca.MX
    cost: ca.Function
    gn_hessian: ca.Function
    exact_hessian: ca.Function
    terms: ca.Function
    g: ca.Function


class LacProblem:
    """The look-ahead nullspace NLP of a dual-arm robot.

    Args:
        model: A :class:`RobotModel` or an already built :class:`SymbolicModel`.
        config: Build-time settings (horizon, dt, epsilon, K, smoothing).

    Attributes:
        nq: Joints of both arms (14 on the dual iiwa).
        horizon: N.
        n_variables: nq * N decision variables of the horizon NLP.
        n_params: Length of the horizon NLP's parameter vector.
        stage: The SX stage functions (:class:`~lac_casadi.nlp.objectives.StageFunctions`).
    """

    @casadi_locked
    def __init__(self, model: RobotModel | SymbolicModel, config: ProblemConfig | None = None):
        self.sym = model if isinstance(model, SymbolicModel) else SymbolicModel(model)
        self.robot = self.sym.robot
        self.config = config or ProblemConfig()
        self.nq = self.robot.nq
        self.n_arms = len(self.robot.arms)
        self.horizon = self.config.horizon
        self.n_variables = self.nq * self.horizon
        self.n_target = TARGET_PER_ARM * self.n_arms
        self.n_params = 3 * self.nq + self.n_target * self.horizon + 10
        self.term_names = TERM_NAMES
        v = np.asarray(self.robot.velocity_limit, dtype=float)
        # computed once: feasible_plan and start_infeasibility run on every solve
        self._max_step = np.where(np.isfinite(v) & (v > 0), v, np.inf) * self.config.velocity_fraction * self.config.dt
        self.stage = build_stage(self.sym, self.config)
        self._horizon_fns: HorizonFunctions | None = None
        self._fused: FusedStage | None = None
        self._sequential_fns = None
        q = self.sym.q
        outs = []
        for arm in self.robot.arms:
            p, R = self.sym.frame_pose_expr(arm.flange_frame)
            outs += [
                p,
                ca.reshape(R, 9, 1),
                ca.reshape(self.sym.frame_jacobian_expr(arm.flange_frame, arm.joints), -1, 1),
            ]
        outs.append(self.sym.capsule_distances(q))
        self._exact = ca.Function("lac_exact_metrics", [q], [ca.vertcat(*outs)])
        self._exact_map = self._exact.map(self.horizon)
        flanges = ca.vertcat(*[self.sym.flange_pose(arm.name)(q)[0] for arm in self.robot.arms])
        self._flange_map = ca.Function("lac_flange_positions", [q], [flanges]).expand().map(self.horizon)
        self._terms_map = self.stage.terms.map(self.horizon)

    # --- inputs ---------------------------------------------------------------

    def request(
        self,
        q_current: ArrayLike,
        q_commanded: ArrayLike,
        target_p: ArrayLike,
        target_R: ArrayLike | None = None,
        *,
        target_quat: ArrayLike | None = None,
    ) -> PlanRequest:
        """Validate and package the inputs of one update (:func:`~lac_casadi.nlp.request.make_request`).

        Args:
            q_current: (nq,) measured configuration [rad].
            q_commanded: (3, nq) last three commands, oldest first; a single (nq,)
                vector means the robot was at rest there.
            target_p: (N, n_arms, 3) flange positions [m], or (n_arms, 3) held over the horizon.
            target_R: (N, n_arms, 3, 3) rotation matrices, or (n_arms, 3, 3) held.
            target_quat: Instead of ``target_R``: unit quaternions (w, x, y, z),
                shape (N, n_arms, 4) or (n_arms, 4).

        Raises:
            InputError: on a wrong shape (showing the shape given and the one
                expected), NaN or inf anywhere, or a rotation that is not orthonormal.
        """
        return make_request(
            q_current,
            q_commanded,
            target_p,
            target_R,
            target_quat=target_quat,
            horizon=self.horizon,
            nq=self.nq,
            n_arms=self.n_arms,
        )

    def pack_targets(self, request: PlanRequest) -> np.ndarray:
        """(n_target, N) target matrix: per arm position then column-major rotation."""
        N, na = self.horizon, self.n_arms
        R_cols = np.transpose(request.target_R, (0, 1, 3, 2)).reshape(N, na, 9)  # column-major vec
        return np.concatenate([request.target_p, R_cols], axis=2).reshape(N, na * TARGET_PER_ARM).T

    def pack_params(self, request: PlanRequest, weights: Weights) -> np.ndarray:
        """The horizon NLP's parameter vector: history, targets, the weights and their square roots."""
        return self.pack_params_with(request, self.pack_weights(weights))

    def pack_params_with(
        self, request: PlanRequest, packed_weights: np.ndarray, out: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`pack_params` with the weights already packed (:meth:`pack_weights`).

        ``out``: a float array of length ``n_params`` to write into (the hot loop's
        preallocated buffer); a new array if ``None``.
        """
        N, na, nq = self.horizon, self.n_arms, self.nq
        out = np.empty(self.n_params) if out is None else out
        h = 3 * nq
        out[:h] = request.q_commanded.reshape(-1)
        blocks = out[h : h + N * self.n_target].reshape(N, na, TARGET_PER_ARM)
        blocks[:, :, :3] = request.target_p
        blocks[:, :, 3:] = np.swapaxes(request.target_R, 2, 3).reshape(N, na, 9)  # column-major R
        out[h + N * self.n_target :] = packed_weights
        return out

    @staticmethod
    def pack_weights(weights: Weights) -> np.ndarray:
        """(w, sqrt(w)): the cost uses the weights, the Gauss-Newton rows their square roots."""
        w = np.asarray(weights.as_tuple(), dtype=float)
        return np.concatenate([w, np.sqrt(w)])

    # --- NLP construction ------------------------------------------------------

    def _nlp_functions(self, n_steps: int, prefix: str, step_smoothing: str = "jerk") -> HorizonFunctions:
        """Cost, Hessians and joint steps of ``n_steps`` stages after a 3-step history, in MX.

        x = vec(q_1..q_n); p = (vec(history 3 x nq), vec(targets), w, sqrt(w)). ``step_smoothing``
        ``"acceleration"`` (one step only) replaces f5 by the sequential formulation's stable term.
        """
        nq, nt = self.nq, self.n_target
        x = ca.MX.sym("x", nq * n_steps)
        p = ca.MX.sym("p", 3 * nq + nt * n_steps + 10)
        X = ca.reshape(x, nq, n_steps)
        H = ca.reshape(p[: 3 * nq], nq, 3)
        T = ca.reshape(p[3 * nq : 3 * nq + nt * n_steps], nt, n_steps)
        w = p[3 * nq + nt * n_steps : 3 * nq + nt * n_steps + 5]
        sw = p[3 * nq + nt * n_steps + 5 :]
        Q = ca.horzcat(H, X)
        n = n_steps
        args = (Q[:, 3 : n + 3], Q[:, 2 : n + 2], Q[:, 1 : n + 1], Q[:, 0:n], T)
        st = self.stage
        cost_map = st.cost.map(n) if n > 1 else st.cost
        hess_map = st.hessian.map(n) if n > 1 else st.hessian
        exact_map = st.exact_hessian.map(n) if n > 1 else st.exact_hessian
        terms_map = st.terms.map(n) if n > 1 else st.terms
        if step_smoothing == "acceleration":
            # one greedy step: f5 replaced by the acceleration term of the same Hessian (see ProblemConfig)
            dt = self.config.dt
            acc = (Q[:, 3] - 2 * Q[:, 2] + Q[:, 1]) / dt**2
            f = ca.sum2(cost_map(*args, ca.vertcat(w[:4], 0))) + w[4] / dt**2 * ca.sumsqr(acc)
        else:
            f = ca.sum2(cost_map(*args, w))
        # Gauss-Newton Hessian: a 14 x 14 block per stage, plus the jerk's
        # constant banded part 2 w5 D^T D (D: third differences of x / dt^3).
        jerk_h = w[4] * ca.DM(self._jerk_hessian(n))

        def banded(Hk):
            return ca.diagcat(*[Hk[:, k * nq : (k + 1) * nq] for k in range(n)]) + jerk_h

        # the step constraints g = vec(q_k - q_{k-1}) are linear: lam_g^T g adds nothing to the
        # Hessian of the Lagrangian, but nlpsol passes lam_g with one entry per row of g
        steps = ca.reshape(X - ca.horzcat(H[:, 2], X[:, : n - 1]), -1, 1)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", nq * n)
        hess = lam_f * banded(hess_map(X, T, sw))
        exact = lam_f * banded(exact_map(X, T, w))
        return HorizonFunctions(
            x=x,
            p=p,
            cost=ca.Function(f"{prefix}_cost", [x, p], [f], ["x", "p"], ["f"]),
            gn_hessian=ca.Function(
                f"{prefix}_gn_hessian", [x, p, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"], ["hess"]
            ),
            exact_hessian=ca.Function(
                f"{prefix}_exact_hessian", [x, p, lam_f, lam_g], [exact], ["x", "p", "lam_f", "lam_g"], ["hess"]
            ),
            terms=ca.Function(f"{prefix}_terms", [x, p], [terms_map(*args)], ["x", "p"], ["f"]),
            g=ca.Function(f"{prefix}_steps", [x, p], [steps], ["x", "p"], ["g"]),
        )

    def _jerk_hessian(self, n: int):
        """2 D^T D, D the third-difference rows of the decision variables over dt^3 (sparse DM)."""
        nq, dt3 = self.nq, self.config.dt**3
        D = np.zeros((n * nq, n * nq))
        for k in range(n):
            for lag, c in enumerate((1.0, -3.0, 3.0, -1.0)):
                if k - lag >= 0:
                    D[k * nq : (k + 1) * nq, (k - lag) * nq : (k - lag + 1) * nq] = c / dt3 * np.eye(nq)
        D = ca.sparsify(ca.DM(D))
        return 2 * ca.mtimes(D.T, D)

    @casadi_locked
    def horizon_functions(self) -> HorizonFunctions:
        """The whole-horizon NLP in MX, composed with ``map(N)`` (built once, cached)."""
        if self._horizon_fns is None:
            self._horizon_fns = self._nlp_functions(self.horizon, "lac_horizon")
        return self._horizon_fns

    @casadi_locked
    def fused_stage(self) -> FusedStage:
        """The one-pass SX stage functions of the generated Gauss-Newton solver (built once, cached)."""
        if self._fused is None:
            self._fused = build_fused_stage(self.sym, self.config)
        return self._fused

    @casadi_locked
    def sequential_functions(self) -> HorizonFunctions:
        """The one-step NLP of Algorithm 1: x = q_k, p = (3 previous q, target_k, w, sqrt(w)).

        Its smoothing term is ``config.sequential_smoothing`` (the stable acceleration term by default).
        """
        if self._sequential_fns is None:
            self._sequential_fns = self._nlp_functions(1, "lac_step", self.config.sequential_smoothing)
        return self._sequential_fns

    def solver(
        self, method: str = "ipopt", formulation: str = "horizon", options: SolverOptions | None = None
    ) -> Solver:
        """An in-process solver for this problem (:func:`lac_casadi.nlp.solvers.make_solver`).

        Generated kinds (gn, gn-rti, and the generated sqp, rti, ipopt) come from
        :func:`lac_casadi.codegen.registry.make_solver`, which makes every kind.

        Args:
            method: ``"ipopt"``, ``"sqp"`` (sqpmethod + DAQP, Gauss-Newton),
                ``"slsqp"`` (SciPy, CasADi gradients) or ``"slsqp-fd"`` (SciPy,
                finite-difference gradients).
            formulation: ``"horizon"`` (one NLP over N steps) or
                ``"sequential"`` (Algorithm 1: N one-step NLPs in turn).
            options: Solver options.

        Raises:
            InputError: an unknown method or formulation.
        """
        return make_solver(self, method, formulation, options or SolverOptions())

    # --- exact evaluation -------------------------------------------------------

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint bounds q_min, q_max [rad]."""
        return self.robot.lower.copy(), self.robot.upper.copy()

    def max_step(self) -> np.ndarray:
        """(nq,) the largest change of a joint between two horizon steps [rad]:
        ``velocity_fraction * v_max * dt``, from the robot model's velocity limits.

        A joint whose model gives no velocity limit (0, negative or not finite) has none
        here either (``inf``).
        """
        return self._max_step.copy()

    def step_constraint_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lbg, ubg), each (N nq,): -/+ :meth:`max_step` for every step of ``horizon_functions().g`` [rad].

        ``inf`` (no constraint) for a joint without a velocity limit.
        """
        ubg = np.tile(self.max_step(), self.horizon)
        return -ubg, ubg

    def feasible_plan(self, q_traj: np.ndarray, q_last: np.ndarray) -> np.ndarray:
        """``q_traj`` made to keep the joint bounds and the joint velocity limits, step by step.

        Each step is clipped into [max(q_min, q_{k-1} - s), min(q_max, q_{k-1} + s)], k = 1..N, with
        q_0 = ``q_last`` and s = :meth:`max_step`: in 1-D, clipping into the step box and then
        into the joint bounds is the projection onto their intersection. A step that already
        lies in its box is kept as it is, so a feasible plan is returned unchanged.

        If ``q_last`` lies so far outside the joint bounds that no first step reaches them
        (:meth:`start_infeasibility`), the joint bounds win: the first step is clipped into
        them and exceeds s.

        Args:
            q_traj: (N, nq) plan q_1..q_N [rad], e.g. the previous plan shifted by one step.
            q_last: (nq,) the last command q_0 [rad].

        Returns:
            (N, nq) a new array; ``q_traj`` is not changed.
        """
        lo, hi, s = self.robot.lower, self.robot.upper, self._max_step
        out = np.array(q_traj, dtype=float).reshape(self.horizon, self.nq)
        q_last = np.asarray(q_last, dtype=float)
        # one vectorised test finds the first step that needs clipping (a shifted warm plan is
        # feasible up to its extrapolated last step); only the steps from there on are visited
        prev = np.vstack([q_last, out[:-1]])
        bad = (np.abs(out - prev) > s) | (out < lo) | (out > hi)
        rows = np.flatnonzero(bad.any(axis=1))
        if rows.size == 0:
            return out
        for k in range(rows[0], self.horizon):
            before = q_last if k == 0 else out[k - 1]
            row = out[k]
            np.minimum(np.maximum(row, before - s, out=row), before + s, out=row)
            np.minimum(np.maximum(row, lo, out=row), hi, out=row)
        return out

    def start_infeasibility(self, q_last: np.ndarray) -> str | None:
        """Why no plan can start from ``q_last`` within the limits, or ``None`` if one can.

        The first step must lie in [max(q_min, q_last - s), min(q_max, q_last + s)]; that
        interval is empty when ``q_last`` lies outside the joint bounds by more than s =
        :meth:`max_step`. Vectorised over the joints: this runs once per solve.

        Returns:
            ``"infeasible: the last command lies outside the joint bounds by X rad at joint NAME, ..."``
            (NAME: the joint whose first step misses its bounds by most), or ``None``.
        """
        lo, hi, s = self.robot.lower, self.robot.upper, self._max_step
        gap = np.maximum(lo, q_last - s) - np.minimum(hi, q_last + s)
        j = int(np.argmax(gap))
        if not gap[j] > 0:
            return None
        outside = max(lo[j] - q_last[j], q_last[j] - hi[j])
        return (
            f"infeasible: the last command lies outside the joint bounds by {outside:.4g} rad at joint "
            f"{self.robot.joint_names[j]}, more than the {s[j]:.4g} rad per step its velocity limit allows back"
        )

    def stage_cost_floor(self, weights: Weights) -> float:
        """The infimum of one step's weighted cost: what no configuration can go below [-].

        f1, f3 and f5 reach 0. f2 sums tr(A) tr(A^-1) over the arms, with A the 6 x 6 matrix
        J J^T + damping I, and tr(A) tr(A^-1) >= 6^2 (Cauchy-Schwarz on the eigenvalues).
        f4's clearances saturate at ``collision_range``, so each of the n capsules in some pair
        adds at least K / (range + delta)^2, or f4 >= K / (n range^2 + delta^2) in the ``paper``
        form; 0 without a range. With the defaults this floor is most of the cost of a plan at
        rest far from every limit, so costs are compared above it.
        """
        w = weights.as_tuple()
        cfg = self.config
        f2 = 36.0 * self.n_arms
        n = sum(1 for mine in self.robot.capsule_pairs if mine)
        if not np.isfinite(cfg.collision_range) or n == 0:
            f4 = 0.0
        elif cfg.collision_form == "paper":
            f4 = cfg.collision_k / (n * cfg.collision_range**2 + cfg.distance_floor**2)
        else:
            f4 = n * cfg.collision_k / (cfg.collision_range + cfg.distance_floor) ** 2
        return float(w[1] * f2 + w[3] * f4)

    def evaluate(
        self, q_traj: np.ndarray, request: PlanRequest, weights: Weights
    ) -> tuple[float, dict[str, float], dict[str, float], StepMetrics, np.ndarray]:
        """Terms (optimised, weighted), the method's exact terms, and exact metrics of a plan.

        Returns:
            ``(cost, terms, paper_terms, metrics, stage_costs)``; ``stage_costs`` (N,)
            is the weighted cost of each step.
        """
        N, nq, na = self.horizon, self.nq, self.n_arms
        q_traj = np.asarray(q_traj, dtype=float).reshape(N, nq)
        hist = np.vstack([request.q_commanded, q_traj])
        args = (hist[3:].T, hist[2:-1].T, hist[1:-2].T, hist[:-3].T, self.pack_targets(request))
        with CASADI_LOCK:  # CasADi is not thread-safe (NumPy inputs become DM)
            f = np.asarray(self._terms_map(*args))  # (5, N) unweighted
        w = np.asarray(weights.as_tuple())
        terms = {name: float(w[i] * f[i].sum()) for i, name in enumerate(TERM_NAMES)}
        cost = float(sum(terms.values()))
        stage_costs = w @ f

        with CASADI_LOCK:  # CasADi is not thread-safe (NumPy inputs become DM)
            raw = np.asarray(self._exact_map(q_traj.T)).T  # (N, n_out)
        offs, per_arm = 0, []
        for arm in self.robot.arms:
            n = len(arm.joints)
            p = raw[:, offs : offs + 3]
            R = raw[:, offs + 3 : offs + 12].reshape(N, 3, 3).transpose(0, 2, 1)
            J = raw[:, offs + 12 : offs + 12 + 6 * n].reshape(N, n, 6).transpose(0, 2, 1)
            per_arm.append((p, R, J))
            offs += 12 + 6 * n
        d = raw[:, offs:]
        mu = np.zeros((N, na))
        pos_err = np.zeros((N, na))
        rot_err = np.zeros((N, na))
        for a, (p, R, J) in enumerate(per_arm):
            s = np.linalg.svd(J, compute_uv=False)
            mu[:, a] = s[:, -1] / s[:, 0]
            pos_err[:, a] = np.linalg.norm(request.target_p[:, a] - p, axis=1)
            for k in range(N):
                qd, qa = matrix_to_quat(request.target_R[k, a]), matrix_to_quat(R[k])
                rot_err[k, a] = 1.0 - float(qd @ qa) ** 2
        lo, hi = self.bounds()
        margin = np.minimum(q_traj - lo, hi - q_traj).min(axis=1)
        min_d = d.min(axis=1) if d.shape[1] else np.full(N, np.inf)
        paper = {
            "pose": float((pos_err + rot_err).sum()),
            "manipulability": float((1.0 / mu**2).sum()),
            "joint_limits": float(f[2].sum()),
            "collision": float(sum(self._paper_collision(dk) for dk in d)),
            "jerk": float(f[4].sum()),
        }
        metrics = StepMetrics(
            mu=mu, min_distance=min_d, joint_margin=margin, position_error=pos_err, orientation_error=rot_err
        )
        return cost, terms, paper, metrics, stage_costs

    def position_errors(self, q_traj: np.ndarray, target_p: np.ndarray) -> np.ndarray:
        """(N, n_arms) flange position errors ||x_d - x|| [m] of a plan: the cheap part of :meth:`evaluate`."""
        N, na = self.horizon, self.n_arms
        with CASADI_LOCK:  # CasADi is not thread-safe (NumPy inputs become DM)
            x = np.asarray(self._flange_map(np.asarray(q_traj, dtype=float).reshape(N, self.nq).T)).T
        return np.linalg.norm(np.asarray(target_p).reshape(N, na, 3) - x.reshape(N, na, 3), axis=2)

    def _paper_collision(self, d: np.ndarray) -> float:
        """Eq. 10 with the hard min, each capsule against the other arm, summed over both arms."""
        mins = [d[list(mine)].min() for mine in self.robot.capsule_pairs if mine]
        s = float(np.sum(np.square(mins)))
        return self.config.collision_k / s if s > 0 else float("inf")
