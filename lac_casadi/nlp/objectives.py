"""The five objectives of the look-ahead NLP as SX stage functions.

Each horizon step k contributes J_k = sum_i w_i f_i(q_k). f1, f3 and f5 are
sums of squared residuals; f2 and f4 are convex barrier-like functions of
smooth inner quantities (a mu-like conditioning measure, the capsule
clearances). Together they give the SQP solvers a generalised Gauss-Newton
Hessian 2 G^T G: the residual Jacobians for f1, f3, f5, and for f2 and f4 the
inner Jacobians scaled by the outer function's curvature. (Plain Gauss-Newton
on sqrt(f) underestimates a barrier's curvature threefold, and the SQP then
crawls.) The terms, with what the optimised form changes
relative to the method and why:

f1, pose error (eq. 5-6), per arm.
    The method's value is ||x_d - x|| + 1 - (q_d . q)^2. The position norm is
    not differentiable at zero error, where the optimum lies, so the
    optimised form squares it: ||x_d - x||^2 / l, with l =
    ``ProblemConfig.pose_length`` (equal to the norm at an error of l). The
    quaternion distance is used exactly, in rotation-matrix form:
    1 - (q_d . q)^2 = (3 - tr(R_d^T R)) / 4 = ||R - R_d||_F^2 / 8, which is free
    of the quaternion sign ambiguity. Results report the method's exact value.

f2, manipulability (eq. 7-8), per arm.
    1/mu^2 = sigma_max^2 / sigma_min^2 of the 6x7 Jacobian J needs an SVD, which
    SX lacks. The surrogate is the squared Frobenius condition number
    kappa_F^2 = tr(A) tr(A^-1), A = J J^T + delta I. With lambda_i the
    eigenvalues of A, tr(A) lies in [lambda_max, 6 lambda_max] and tr(A^-1) in
    [1/lambda_min, 6/lambda_min], so 1/mu^2 <= kappa_F^2 <= 36/mu^2 (delta = 0):
    it is smooth, bounded by the exact cost within a constant factor, and
    grows without bound at exactly the configurations where 1/mu^2 does.
    tr(A^-1) is computed as ||L^-1||_F^2 from the Cholesky factor A = L L^T.
    delta = ``ProblemConfig.jacobian_damping`` keeps it finite at singularities.

f3, joint limits (eq. 9): exactly the epsilon-band piecewise quadratic,
    ((q - (q_min + eps)) / eps)^2 below q_min + eps, ((q - (q_max - eps)) / eps)^2
    above q_max - eps, 0 between; its residual is piecewise linear.

f4, inter-arm collision (eq. 10), from clearances c_i, one per capsule of
    either arm: c_i is a smooth version of min_j d_ij over the other arm's
    capsules j:
    * the min is a soft-min, -ln(sum_j exp(-beta d_ij)) / beta, which lies in
      [min - ln(n)/beta, min]: never above the true min, so it errs on the
      safe side;
    * it is floored smoothly at 0 (softplus of width delta =
      ``distance_floor``): a penetrating pair (d <= 0) maps to a small
      positive clearance that falls as the penetration deepens;
    * it is saturated smoothly at ``collision_range``, so that capsules
      farther apart exert no pull (``math.inf`` switches this off).
    ``collision_form = "paper"`` is eq. 10 as printed: K / (sum_i c_i^2 +
    delta^2). Its derivative with respect to one capsule's clearance,
    -2 K c_i / S^2, vanishes as c_i -> 0 while the other capsules keep S large:
    it cannot push a single close pair apart, and a single penetrating pair
    raises it only slightly. The default ``"per-capsule"`` form,
    sum_i K / (c_i + delta)^2, is the behaviour the method describes (the cost
    rises steeply as any minimum distance falls): large (K / delta^2) but
    finite at and beyond contact, and convex in each clearance.

f5, jerk: ||(q_k - 3 q_{k-1} + 3 q_{k-2} - q_{k-3}) / dt^3||^2, with the last
    three commanded configurations standing in for q_{k-1..k-3} at the start
    of the horizon.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..symbolic.kinematics import SymbolicModel
from .config import ProblemConfig

__all__ = [
    "TERM_NAMES",
    "StageFunctions",
    "build_stage",
    "collision_outer",
    "cholesky_sx",
    "joint_limit_residual",
    "manipulability_surrogate",
    "smooth_clearance",
    "soft_min",
]

TERM_NAMES = ("pose", "manipulability", "joint_limits", "collision", "jerk")
TARGET_PER_ARM = 12  # position (3) and column-major rotation matrix (9)


# Divisions are written as products with one reciprocal wherever a divisor repeats (or is a
# constant): a division costs several times a multiplication, and forward derivatives of x / y
# add a division per direction. This changes results by rounding only.


def reciprocal(y):
    """1 / y, written 2 / (2 y) (bitwise the same value): CasADi rewrites x * (1 / y) back into
    x / y, but keeps a product with this."""
    return 2 / (2 * y)


def cholesky_sx(A):
    """Lower Cholesky factor of a small symmetric positive definite SX matrix, and 1 / its diagonal."""
    n = A.shape[0]
    L = [[0] * n for _ in range(n)]
    inv = [0] * n
    for j in range(n):
        s = A[j, j] - sum(L[j][k] ** 2 for k in range(j))
        L[j][j] = ca.sqrt(s)
        inv[j] = reciprocal(L[j][j])
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) * inv[j]
    return L, inv


def _inverse_lower_frobenius_sq(L, inv):
    """||L^-1||_F^2 of a lower-triangular factor (``inv``: 1 / its diagonal), by forward substitution."""
    n = len(L)
    total = 0
    for c in range(n):  # column c of L^-1 solves L x = e_c
        x = [0] * n
        for i in range(c, n):
            rhs = (1 if i == c else 0) - sum(L[i][k] * x[k] for k in range(c, i))
            x[i] = rhs * inv[i]
            total = total + x[i] ** 2
    return total


def manipulability_surrogate(J, damping: float):
    """tr(A) tr(A^-1) with A = J J^T + damping I: the squared Frobenius condition number."""
    A = ca.mtimes(J, J.T) + damping * ca.SX.eye(J.shape[0])
    return ca.trace(A) * _inverse_lower_frobenius_sq(*cholesky_sx(A))


def joint_limit_residual(q, lower, upper, eps: float):
    """Piecewise-linear residual whose square is the epsilon-band cost of eq. 9."""
    lo = ca.DM(lower) + eps
    hi = ca.DM(upper) - eps
    return (ca.fmin(q - lo, 0) + ca.fmax(q - hi, 0)) * (1 / eps)


def soft_min(d, beta: float):
    """-ln(sum exp(-beta d)) / beta, shifted by the true min for numerical range.

    Lies in [min(d) - ln(len(d)) / beta, min(d)].
    """
    m = ca.mmin(d)
    return m - ca.log(ca.sum1(ca.exp(-beta * (d - m)))) * (1 / beta)


def _softplus(x, width: float):
    """width * ln(1 + exp(x / width)), computed without overflow."""
    z = x * (1 / width)
    return width * (ca.fmax(z, 0) + ca.log1p(ca.exp(-ca.fabs(z))))


def smooth_clearance(m, floor: float, cap: float):
    """Map a (soft-min) distance to a clearance in (0, cap]: ~m between, -> 0 below 0, -> cap above."""
    c = _softplus(m, floor)
    if math.isinf(cap):
        return c
    return cap - _softplus(cap - c, floor)


def collision_outer(clearance, config: ProblemConfig):
    """f4 as a convex outer function of the clearances: ``(f4, inner, phi1, phi2)``.

    ``f4 = sum phi(inner)``; ``phi1`` and ``phi2`` are phi' and phi'' at ``inner``
    (elementwise): the gradient is J_inner' phi1, and the generalised Gauss-Newton
    Hessian uses phi2. Per capsule, phi(c) = K / (c + delta)^2 (convex for
    c > -delta, finite at c = 0). For the ``paper`` form, the inner function is
    S = sum c_i^2 and phi(S) = K / (S + delta^2).
    """
    k, delta = config.collision_k, config.distance_floor
    if config.collision_form == "paper":
        iS = reciprocal(ca.sumsqr(clearance) + delta**2)
        return k * iS, ca.sumsqr(clearance), -k * iS**2, 2 * k * iS**3
    iu = reciprocal(clearance + delta)
    iu2 = iu * iu
    return ca.sum1(k * iu2), clearance, -2 * k * iu2 * iu, 6 * k * iu2 * iu2


@dataclass(frozen=True)
class StageFunctions:
    """The SX stage functions of one horizon step.

    The inputs shared by all: ``q`` (this step), ``q1, q2, q3`` (1, 2 and 3 steps
    earlier), ``target`` (each arm's desired flange position and column-major
    rotation matrix, stacked).

    Attributes:
        cost: ``lac_stage_cost(q, q1, q2, q3, target, w) -> J``, the stage cost
            sum_i w_i f_i (the five weights ``w``).
        hessian: ``lac_stage_gn_hessian(q, target, sqrt_w) -> H``, the 14 x 14
            (generalised) Gauss-Newton Hessian 2 G^T G of every term but the
            jerk, which is linear in q and enters the horizon as a constant
            banded matrix. G stacks the residual Jacobians of f1 and f3, and
            the generalised Gauss-Newton rows of f2 (kappa = 1/u^2 of the
            mu-like u = kappa^(-1/2)) and f4 (the clearance Jacobian scaled by
            sqrt(w4 phi''/2)). ``sqrt_w``
            holds the square roots of the weights: sqrt() of a parameter inside
            the graph would give 0 * inf = NaN in mapped derivatives whenever a
            weight is exactly 0.
        exact_hessian: ``lac_stage_exact_hessian(q, target, w) -> H``, the exact
            14 x 14 Hessian of the same terms (every term but the jerk depends
            on this step's q alone).
        terms: ``lac_stage_terms(q, q1, q2, q3, target) -> f``, the five
            unweighted optimised terms (the stage cost is w . f).
        gn_rows: Rows of G per term (the jerk's are the third-difference rows).
    """

    cost: ca.Function
    hessian: ca.Function
    exact_hessian: ca.Function
    terms: ca.Function
    gn_rows: dict[str, int]


def build_stage(sym: SymbolicModel, config: ProblemConfig) -> StageFunctions:
    """Build the stage functions for a robot's symbolic model and a problem configuration.

    The stage is composed in MX from small SX functions (flange poses,
    manipulability, capsule endpoints, one capsule-pair distance mapped over
    the pairs, clearances from distances). Their derivatives are small
    functions too, so the generated C stays compact and compiles quickly;
    inlining everything into one SX graph gives single C functions of tens of
    thousands of lines, which gcc -O3 takes minutes over.
    """
    robot = sym.robot
    nq, n_arms = robot.nq, len(robot.arms)
    qs = sym.q

    # --- SX pieces, each with the Jacobian the Gauss-Newton rows need --------
    flange = []
    for arm in robot.arms:
        p, R = sym.frame_pose_expr(arm.flange_frame)
        flange += [p, ca.reshape(R, 9, 1)]
    flange = ca.vertcat(*flange)
    flange_fn = ca.Function("lac_flange_poses", [qs], [flange], ["q"], ["x"])
    flange_jac = ca.Function("lac_flange_poses_jac", [qs], [ca.jacobian(flange, qs)], ["q"], ["J"])
    kappa_s = ca.vertcat(
        *[
            manipulability_surrogate(sym.frame_jacobian_expr(arm.flange_frame, arm.joints), config.jacobian_damping)
            for arm in robot.arms
        ]
    )
    kappa_fn = ca.Function("lac_manipulability", [qs], [kappa_s], ["q"], ["kappa"])
    kappa_jac = ca.Function("lac_manipulability_jac", [qs], [ca.jacobian(kappa_s, qs)], ["q"], ["J"])
    A_s, B_s = sym.capsule_endpoints(qs)
    ends = ca.vertcat(ca.vec(A_s), ca.vec(B_s))
    ends_fn = ca.Function("lac_capsule_ends", [qs], [A_s, B_s], ["q"], ["A", "B"])
    ends_jac = ca.Function("lac_capsule_ends_jac", [qs], [ca.jacobian(ends, qs)], ["q"], ["J"])
    pd = sym.capsule_distance
    pd_args = pd.sx_in()
    pd_out = pd(*pd_args)
    pair_grad = ca.Function(
        "lac_pair_distance_grad",
        pd_args,
        [ca.gradient(pd_out, a) for a in (pd_args[0], pd_args[1], pd_args[3], pd_args[4])],
        pd.name_in(),
        ["g_a1", "g_b1", "g_a2", "g_b2"],
    )
    pairs = robot.pairs
    ds = ca.SX.sym("d", len(pairs))
    clear = []
    for mine in robot.capsule_pairs:
        if mine:
            m = soft_min(ca.vertcat(*[ds[k] for k in mine]), config.softmin_beta)
            clear.append(smooth_clearance(m, config.distance_floor, config.collision_range))
    if clear:
        f4s, inner_s, _, phi2_s = collision_outer(ca.vertcat(*clear), config)
    else:
        f4s, inner_s, phi2_s = ca.SX(0), ca.SX(0, 1), ca.SX(0, 1)
    collision_fn = ca.Function("lac_collision", [ds], [f4s], ["d"], ["f4"])
    collision_gn = ca.Function("lac_collision_gn", [ds], [phi2_s, ca.jacobian(inner_s, ds)], ["d"], ["phi2", "J"])

    # --- the MX stage --------------------------------------------------------
    q = ca.MX.sym("q", nq)
    q1, q2, q3 = (ca.MX.sym(n, nq) for n in ("q1", "q2", "q3"))
    target = ca.MX.sym("target", TARGET_PER_ARM * n_arms)
    w = ca.MX.sym("w", 5)
    sw = ca.MX.sym("sqrt_w", 5)

    scale = np.tile(np.r_[np.full(3, 1 / math.sqrt(config.pose_length)), np.full(9, 1 / math.sqrt(8.0))], n_arms)
    pose_res = ca.DM(scale) * (flange_fn(q) - target)
    f1 = ca.sumsqr(pose_res)
    kappa = kappa_fn(q)
    f2 = ca.sum1(kappa)
    band = joint_limit_residual(q, robot.lower, robot.upper, config.epsilon)
    f3 = ca.sumsqr(band)
    n_p = len(pairs)
    if pairs:
        A, B = ends_fn(q)
        i1 = [p.first for p in pairs]
        i2 = [p.second for p in pairs]
        r1 = ca.DM([[robot.capsules[i].radius for i in i1]])
        r2 = ca.DM([[robot.capsules[i].radius for i in i2]])
        pair_args = (A[:, i1], B[:, i1], r1, A[:, i2], B[:, i2], r2)
        d = pd.map(n_p)(*pair_args).T
        f4 = collision_fn(d)
        g_a1, g_b1, g_a2, g_b2 = pair_grad.map(n_p)(*pair_args)
        phi2, J_inner = collision_gn(d)
        J_ends = ends_jac(q)
        # d(d)/dq by the chain rule through the endpoints: rows of J_ends for
        # endpoint a (b) of capsule i are 3i..3i+2 (3K + 3i..).
        K = len(robot.capsules)
        sum3 = ca.sparsify(ca.DM(np.kron(np.eye(n_p), np.ones((1, 3)))))  # sums each pair's 3 rows
        dd_dq = 0
        for g, offset, idx in ((g_a1, 0, i1), (g_b1, 3 * K, i1), (g_a2, 0, i2), (g_b2, 3 * K, i2)):
            rows_sel = [offset + 3 * i + j for i in idx for j in range(3)]
            dd_dq = dd_dq + ca.mtimes(sum3, ca.vec(g) * J_ends[rows_sel, :])
    else:
        f4 = ca.MX(0)
    jerk = (q - 3 * q1 + 3 * q2 - q3) / config.dt**3
    f5 = ca.sumsqr(jerk)
    f = ca.vertcat(f1, f2, f3, f4, f5)

    rows = {
        "pose": sw[0] * ca.diag(ca.DM(scale)) @ flange_jac(q),
        # GGN on kappa = phi(u) = 1/u^2 with u = kappa^(-1/2) (mu-like, smooth):
        # rows sqrt(phi''(u)/2) grad u = -(sqrt(3)/2) kappa^(-1/2) grad kappa.
        "manipulability": sw[1] * (math.sqrt(3.0) / 2) * ca.diag(1 / ca.sqrt(kappa)) @ kappa_jac(q),
        "joint_limits": sw[2] * ca.jacobian(band, q),
    }
    if pairs:
        rows["collision"] = sw[3] * ca.diag(ca.sqrt(phi2 / 2)) @ ca.mtimes(J_inner, dd_dq)
    G = ca.vertcat(*rows.values())
    H = 2 * ca.mtimes(G.T, G)
    names = ["q", "q1", "q2", "q3", "target"]
    gn_rows = {k: int(v.shape[0]) for k, v in rows.items()}
    gn_rows["jerk"] = nq
    return StageFunctions(
        cost=ca.Function("lac_stage_cost", [q, q1, q2, q3, target, w], [ca.dot(w, f)], names + ["w"], ["J"]),
        hessian=ca.Function("lac_stage_gn_hessian", [q, target, sw], [H], ["q", "target", "sqrt_w"], ["H"]),
        exact_hessian=ca.Function(
            "lac_stage_exact_hessian",
            [q, target, w],
            [ca.hessian(ca.dot(w[:4], f[:4]), q)[0]],
            ["q", "target", "w"],
            ["H"],
        ),
        terms=ca.Function("lac_stage_terms", [q, q1, q2, q3, target], [f], names, ["f"]),
        gn_rows=gn_rows,
    )


@dataclass(frozen=True)
class FusedStage:
    """One-pass SX stage functions for the generated Gauss-Newton solver (every term but the jerk).

    Attributes:
        evaluate: ``lac_stage_eval(q, target, w, sqrt_w) -> (f, g, H)``: the stage
            cost sum_{i<5} w_i f_i, its gradient (nq) and the lower triangle of
            its generalised Gauss-Newton Hessian (the same matrix as
            :attr:`StageFunctions.hessian`), from one forward pass.
        value: ``lac_stage_value(q, target, w) -> f``, the cost alone (line search).
    """

    evaluate: ca.Function
    value: ca.Function


def build_fused_stage(sym: SymbolicModel, config: ProblemConfig) -> FusedStage:
    """The stage cost, gradient and Gauss-Newton Hessian as one SX graph per stage.

    Derivatives are formed from forward Jacobians of the small inner maps
    (flange poses, the manipulability surrogate, capsule endpoints), never by
    reverse sweeps through the whole stage. The capsule distances use their
    closed-form gradient: with closest-point parameters (s, t) and unit gap
    direction n, d(d)/d(a1, b1, a2, b2) = ((1 - s) n, s n, -(1 - t) n, -t n)
    (the parameters are minimisers, so their own variation does not enter),
    chained through the endpoint Jacobians. This is what keeps the stage a few
    tens of thousands of operations instead of the hundred thousand that
    differentiating through the clamped closest-point algorithm costs.
    """
    from ..symbolic.kinematics import _NORM_EPS, segment_closest_parameters

    robot = sym.robot
    n_arms = len(robot.arms)
    q = sym.q
    target = ca.SX.sym("target", TARGET_PER_ARM * n_arms)
    w = ca.SX.sym("w", 5)
    sw = ca.SX.sym("sqrt_w", 5)

    flange = []
    for arm in robot.arms:
        p, R = sym.frame_pose_expr(arm.flange_frame)
        flange += [p, ca.reshape(R, 9, 1)]
    flange = ca.vertcat(*flange)
    scale = np.tile(np.r_[np.full(3, 1 / math.sqrt(config.pose_length)), np.full(9, 1 / math.sqrt(8.0))], n_arms)
    r1 = ca.DM(scale) * (flange - target)
    J1 = ca.diag(ca.DM(scale)) @ ca.jacobian(flange, q)
    f1 = ca.sumsqr(r1)
    g1 = 2 * ca.mtimes(J1.T, r1)

    kappa = ca.vertcat(
        *[
            manipulability_surrogate(sym.frame_jacobian_expr(arm.flange_frame, arm.joints), config.jacobian_damping)
            for arm in robot.arms
        ]
    )
    Jk = ca.jacobian(kappa, q)
    f2 = ca.sum1(kappa)
    g2 = ca.sum1(Jk).T
    G2 = (math.sqrt(3.0) / 2) * ca.diag(1 / ca.sqrt(kappa)) @ Jk

    band = joint_limit_residual(q, robot.lower, robot.upper, config.epsilon)
    J3 = ca.jacobian(band, q)
    f3 = ca.sumsqr(band)
    g3 = 2 * ca.mtimes(J3.T, band)

    rows = [sw[0] * J1, sw[1] * G2, sw[2] * J3]
    f = w[0] * f1 + w[1] * f2 + w[2] * f3
    g = w[0] * g1 + w[1] * g2 + w[2] * g3
    value = f
    pairs = robot.pairs
    if pairs:
        A, B = sym.capsule_endpoints(q)
        J_A = [ca.jacobian(A[:, i], q) for i in range(A.shape[1])]
        J_B = [ca.jacobian(B[:, i], q) for i in range(B.shape[1])]
        # squared segment lengths are constants of the rigid capsules
        length_sq = [float(np.sum((np.array(c.b) - np.array(c.a)) ** 2)) for c in robot.capsules]
        d_list, grad_list = [], []
        for pair in pairs:
            i, j = pair.first, pair.second
            a1, b1, a2, b2 = A[:, i], B[:, i], A[:, j], B[:, j]
            s, t = segment_closest_parameters(a1, b1, a2, b2, (length_sq[i], length_sq[j]))
            gap = (a1 + s * (b1 - a1)) - (a2 + t * (b2 - a2))
            norm = ca.sqrt(ca.dot(gap, gap) + _NORM_EPS)
            d_list.append(norm - robot.capsules[i].radius - robot.capsules[j].radius)
            n = gap * reciprocal(norm)
            grad_list.append(
                (1 - s) * ca.mtimes(n.T, J_A[i])
                + s * ca.mtimes(n.T, J_B[i])
                - (1 - t) * ca.mtimes(n.T, J_A[j])
                - t * ca.mtimes(n.T, J_B[j])
            )
        d = ca.vertcat(*d_list)
        dd_dq = ca.vertcat(*grad_list)
        ds = ca.SX.sym("d", len(pairs))
        clear = []
        for mine in robot.capsule_pairs:
            if mine:
                m = soft_min(ca.vertcat(*[ds[k] for k in mine]), config.softmin_beta)
                clear.append(smooth_clearance(m, config.distance_floor, config.collision_range))
        f4s, inner_s, phi1_s, phi2_s = collision_outer(ca.vertcat(*clear), config)
        outer = ca.Function("lac_collision_outer", [ds], [f4s, phi1_s, phi2_s, ca.jacobian(inner_s, ds)])
        f4, phi1, phi2, J_inner = outer(d)
        # the inner functions' Jacobian in q serves both the gradient (J' phi') and the GN rows
        J_in_q = ca.mtimes(J_inner, dd_dq)
        f = f + w[3] * f4
        g = g + w[3] * ca.mtimes(J_in_q.T, phi1)
        rows.append(sw[3] * ca.diag(ca.sqrt(0.5 * phi2)) @ J_in_q)
        value = value + w[3] * f4  # the value function keeps only what f4 needs: the distances
    G = ca.vertcat(*rows)
    H = ca.densify(ca.tril(2 * ca.mtimes(G.T, G)))  # dense column-major, upper part zero
    # common subexpressions shared by the terms (rotations, endpoint Jacobians) are merged: ~17 % fewer operations
    evaluate = ca.Function(
        "lac_stage_eval", [q, target, w, sw], ca.cse([f, g, H]), ["q", "target", "w", "sqrt_w"], ["f", "g", "H"]
    )
    value_fn = ca.Function("lac_stage_value", [q, target, w], ca.cse([value]), ["q", "target", "w"], ["f"])
    return FusedStage(evaluate, value_fn)
