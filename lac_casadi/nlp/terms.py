"""The five objective terms of the look-ahead NLP, each defined once.

Every function here takes CasADi expressions (SX or MX where the operations
allow) and returns the term's residual, value or Gauss-Newton rows; the MX
stage and the fused SX stage of :mod:`~lac_casadi.nlp.stages` are both
assembled from them.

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

import casadi as ca
import numpy as np

from ..symbolic.kinematics import SymbolicModel
from ..symbolic.linalg import cholesky_sx, inverse_lower_frobenius_sq, reciprocal
from .config import ProblemConfig

__all__ = [
    "TARGET_PER_ARM",
    "TERM_NAMES",
    "capsule_clearances",
    "collision_gn_rows",
    "collision_outer",
    "flange_pose_stack",
    "jerk_residual",
    "joint_limit_residual",
    "manipulability_gn_rows",
    "manipulability_stack",
    "manipulability_surrogate",
    "pose_jacobian",
    "pose_residual",
    "pose_scale",
    "smooth_clearance",
    "soft_min",
]

TERM_NAMES = ("pose", "manipulability", "joint_limits", "collision", "jerk")
TARGET_PER_ARM = 12  # position (3) and column-major rotation matrix (9)

Expr = ca.SX | ca.MX

# --- f1, pose error ------------------------------------------------------------


def flange_pose_stack(sym: SymbolicModel) -> ca.SX:
    """Every arm's flange position then column-major rotation, stacked (12 per arm), as SX in ``sym.q``."""
    flange = []
    for arm in sym.robot.arms:
        p, R = sym.frame_pose_expr(arm.flange_frame)
        flange += [p, ca.reshape(R, 9, 1)]
    return ca.vertcat(*flange)


def pose_scale(n_arms: int, pose_length: float) -> np.ndarray:
    """Residual scale per stacked pose entry: 1/sqrt(l) for positions [1/sqrt(m)], 1/sqrt(8) for rotations.

    With it, ||scale * (x - x_d)||^2 = ||p - p_d||^2 / l + ||R - R_d||_F^2 / 8 per arm.
    """
    return np.tile(np.r_[np.full(3, 1 / math.sqrt(pose_length)), np.full(9, 1 / math.sqrt(8.0))], n_arms)


def pose_residual(flange: Expr, target: Expr, scale: np.ndarray) -> Expr:
    """r1 = scale * (x - x_d); f1 = ||r1||^2."""
    return ca.DM(scale) * (flange - target)


def pose_jacobian(flange_jacobian: Expr, scale: np.ndarray) -> Expr:
    """d r1 / dq = diag(scale) dx/dq, the Gauss-Newton rows of f1."""
    return ca.diag(ca.DM(scale)) @ flange_jacobian


# --- f2, manipulability --------------------------------------------------------


def manipulability_surrogate(J: ca.SX, damping: float) -> ca.SX:
    """tr(A) tr(A^-1) with A = J J^T + damping I: the squared Frobenius condition number."""
    A = ca.mtimes(J, J.T) + damping * ca.SX.eye(J.shape[0])
    return ca.trace(A) * inverse_lower_frobenius_sq(*cholesky_sx(A))


def manipulability_stack(sym: SymbolicModel, damping: float) -> ca.SX:
    """The surrogate kappa of every arm's flange Jacobian, stacked (one per arm), as SX in ``sym.q``."""
    return ca.vertcat(
        *[
            manipulability_surrogate(sym.frame_jacobian_expr(arm.flange_frame, arm.joints), damping)
            for arm in sym.robot.arms
        ]
    )


def manipulability_gn_rows(kappa: Expr, kappa_jacobian: Expr) -> Expr:
    """Generalised Gauss-Newton rows of f2 = sum kappa.

    With kappa = phi(u) = 1/u^2 of the mu-like, smooth u = kappa^(-1/2), the rows
    sqrt(phi''(u)/2) grad u are -(sqrt(3)/2) kappa^(-1/2) grad kappa (the sign
    drops out of G^T G).
    """
    return (math.sqrt(3.0) / 2) * ca.diag(1 / ca.sqrt(kappa)) @ kappa_jacobian


# --- f3, joint limits ------------------------------------------------------------


def joint_limit_residual(q: Expr, lower: np.ndarray, upper: np.ndarray, eps: float) -> Expr:
    """Piecewise-linear residual whose square is the epsilon-band cost of eq. 9 (``eps`` [rad])."""
    lo = ca.DM(lower) + eps
    hi = ca.DM(upper) - eps
    return (ca.fmin(q - lo, 0) + ca.fmax(q - hi, 0)) * (1 / eps)


# --- f4, collision --------------------------------------------------------------


def soft_min(d: Expr, beta: float) -> Expr:
    """-ln(sum exp(-beta d)) / beta, shifted by the true min for numerical range.

    Lies in [min(d) - ln(len(d)) / beta, min(d)].
    """
    m = ca.mmin(d)
    return m - ca.log(ca.sum1(ca.exp(-beta * (d - m)))) * (1 / beta)


def _softplus(x: Expr, width: float) -> Expr:
    """width * ln(1 + exp(x / width)), computed without overflow."""
    z = x * (1 / width)
    return width * (ca.fmax(z, 0) + ca.log1p(ca.exp(-ca.fabs(z))))


def smooth_clearance(m: Expr, floor: float, cap: float) -> Expr:
    """Map a (soft-min) distance to a clearance in (0, cap]: ~m between, -> 0 below 0, -> cap above."""
    c = _softplus(m, floor)
    if math.isinf(cap):
        return c
    return cap - _softplus(cap - c, floor)


def capsule_clearances(
    distances: ca.SX, capsule_pairs: tuple[tuple[int, ...], ...], config: ProblemConfig
) -> list[ca.SX]:
    """The clearance c_i of every capsule that is in some pair, from the pair distances [m].

    ``capsule_pairs[i]`` lists the pairs (indices into ``distances``) of capsule i;
    c_i is the smooth clearance of the soft-min of those distances.
    """
    clear = []
    for mine in capsule_pairs:
        if mine:
            m = soft_min(ca.vertcat(*[distances[k] for k in mine]), config.softmin_beta)
            clear.append(smooth_clearance(m, config.distance_floor, config.collision_range))
    return clear


def collision_outer(clearance: Expr, config: ProblemConfig) -> tuple[Expr, Expr, Expr, Expr]:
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


def collision_gn_rows(phi2: Expr, inner_jacobian: Expr, sqrt_weight: Expr) -> Expr:
    """Weighted generalised Gauss-Newton rows of w4 f4: sqrt(w4) diag(sqrt(phi''/2)) d(inner)/dq."""
    return sqrt_weight * ca.diag(ca.sqrt(0.5 * phi2)) @ inner_jacobian


# --- f5, jerk --------------------------------------------------------------------


def jerk_residual(q: Expr, q1: Expr, q2: Expr, q3: Expr, dt: float) -> Expr:
    """(q_k - 3 q_{k-1} + 3 q_{k-2} - q_{k-3}) / dt^3 [rad/s^3]; f5 = its squared norm."""
    return (q - 3 * q1 + 3 * q2 - q3) / dt**3
