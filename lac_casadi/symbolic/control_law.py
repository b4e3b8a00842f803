"""The SX control law of the compiled loop: the impedance law of eq. 1-4, 11-13 as one CasADi function.

It is the symbolic twin of the numeric
:class:`~lac_casadi.control.impedance.ImpedanceController` (tested against it)
and the function that codegen generates as C for the fast closed loop.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import InputError
from ..robots.model import RobotModel
from .kinematics import SymbolicModel, mass_matrix_function, nonlinear_effects_function
from .threads import casadi_locked

__all__ = ["GAIN_SCALARS", "controller_function", "flange_bias_function", "log3_expr"]


# Layout of the gain vector of controller_function: these 15 scalars, then c1, c2 and q_mid (nq each).
# The last four are 0/1-style weights of optional terms, so one compiled law serves every setting.
GAIN_SCALARS = (
    "k_pos",
    "k_rot",
    "d_pos",
    "d_rot",
    "k_null",
    "d_null",
    "k_limit",
    "limit_steepness",
    "pinv_damping",
    "feedforward",
    "bias_compensation",
    "damping_compensation",
    "acceleration_feedforward",
    "singular_mu",
    "singular_damping",
)


def _skew_vee(M: ca.SX) -> ca.SX:
    """vee((M - M^T) / 2)."""
    return 0.5 * ca.vertcat(M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1])


def log3_expr(R: ca.SX) -> ca.SX:
    """The rotation vector of a 3x3 SX rotation matrix (SO(3) logarithm), accurate near 0 and pi.

    theta = atan2(|w|, (tr R - 1) / 2) with w = vee(R - R^T) / 2 = sin(theta) axis.
    Away from pi the result is theta / sin(theta) w (1 + theta^2 / 6 near 0). Near
    pi, w is too small to carry the axis: the axis comes from the symmetric part
    R + R^T = 2 cos(theta) I + 2 (1 - cos(theta)) a a^T, pivoting on its largest
    diagonal entry, with the sign that aligns it with w.
    """
    w = _skew_vee(R)
    c = ca.fmin(ca.fmax(0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0), -1.0), 1.0)
    s = ca.norm_2(w)
    theta = ca.atan2(s, c)
    general = ca.if_else(s < 1e-8, 1.0 + theta**2 / 6.0, theta / ca.if_else(s < 1e-8, 1.0, s)) * w
    one_c = ca.fmax(1.0 - c, 1e-12)
    S = 0.5 * (R + R.T)
    axes = []
    for k in range(3):
        ak = ca.sqrt(ca.fmax((S[k, k] - c) / one_c, 1e-24))
        col = [S[i, k] / (one_c * ak) if i != k else ak for i in range(3)]
        axes.append(ca.vertcat(*col))
    d0, d1, d2 = S[0, 0], S[1, 1], S[2, 2]
    axis = ca.if_else(ca.logic_and(d0 >= d1, d0 >= d2), axes[0], ca.if_else(d1 >= d2, axes[1], axes[2]))
    axis = ca.if_else(ca.dot(axis, w) < 0, -axis, axis)
    return ca.if_else(c < -0.9, theta * axis, general)


def _spd_solve(A: ca.SX, b: ca.SX) -> ca.SX:
    """X = A^-1 B for a small symmetric positive definite SX matrix A, by an explicit Cholesky."""
    if b.shape[1] > 1:
        return ca.horzcat(*[_spd_solve(A, b[:, j]) for j in range(b.shape[1])])
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = A[j, j] - sum(L[j][k] ** 2 for k in range(j))
        L[j][j] = ca.sqrt(d)
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return ca.vertcat(*x)


def _jdot_dq(twist: ca.SX, q: ca.SX, dq: ca.SX) -> ca.SX:
    """Jdot dq = d(J(q) dq)/dq . dq: the flange's classical acceleration at zero joint acceleration.

    ``twist`` is J(q) dq with dq a symbol independent of q, so its directional derivative in q
    along dq is sum_i (dJ/dq_i) dq_i dq (``jtimes``, forward mode).
    """
    return ca.jtimes(twist, q, dq)


@casadi_locked
def flange_bias_function(robot: RobotModel) -> ca.Function:
    """``flange_bias: (q, dq) -> jdot_dq``: per arm Jdot dq (6 each, linear then angular) [m/s^2, rad/s^2].

    The velocity-product part of the flange acceleration x_dd = J ddq + Jdot dq, with J the
    world-aligned flange Jacobian: the expression the control law's ``bias_compensation`` uses.
    """
    sym = SymbolicModel(robot)
    dq = ca.SX.sym("dq", robot.nq)
    parts = []
    for arm in robot.arms:
        J = sym.frame_jacobian_expr(arm.flange_frame, arm.joints)
        parts.append(_jdot_dq(ca.mtimes(J, dq[robot.arm_slice(arm.name)]), sym.q, dq))
    return ca.Function("flange_bias", [sym.q, dq], [ca.vertcat(*parts)], ["q", "dq"], ["jdot_dq"])


def manipulability_estimate_expr(J: ca.SX, lam: ca.SX) -> ca.SX:
    """1 / sqrt(tr(J J^T) tr((J J^T + lam^2 I)^-1)), a lower bound of sigma_min / sigma_max of J [-]."""
    Ak = ca.mtimes(J, J.T) + lam**2 * ca.SX.eye(6)
    inv = _spd_solve(Ak, ca.SX.eye(6))
    return 1.0 / ca.sqrt(ca.trace(ca.mtimes(J, J.T)) * ca.trace(inv))


def singular_damping_expr(J: ca.SX, g: dict[str, ca.SX]) -> ca.SX:
    """lam_s max(0, 1 - mu_est / mu_0): zero away from singularities, lam_s at one (0 for mu_0 = 0)."""
    mu_0 = g["singular_mu"]
    mu_est = manipulability_estimate_expr(J, g["pinv_damping"])
    fade = ca.fmax(0.0, 1.0 - mu_est / ca.fmax(mu_0, 1e-12))
    return ca.if_else(mu_0 > 0, g["singular_damping"] * fade, 0.0)


def _arm_law(
    sym: SymbolicModel,
    arm_index: int,
    sl: slice,
    frame: str,
    joints: tuple[str, ...],
    ins: dict[str, ca.SX],
    M: ca.SX,
    projector: str,
) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """One arm's (J^T F, projected nullspace torque, position error, rotation error, J).

    F = K_p e + D_p de - c_bias Lambda_s (Jdot dq) + c_acc Lambda_s a_d with Lambda_s = (J M_a^-1 J^T +
    (lam^2 + lam_s^2) I)^-1, M_a the arm's block of M, lam_s from :func:`singular_damping_expr`;
    Jdot dq is the derivative of J(q) dq along dq (``jtimes``),
    the classical flange acceleration at zero joint acceleration; a_d the target acceleration.
    """
    a, q, dq, g = arm_index, ins["q"], ins["dq"], ins["g"]
    p, R = sym.frame_pose_expr(frame)
    J = sym.frame_jacobian_expr(frame, joints)
    target, target_v = ins["target"], ins["target_v"]
    p_d = target[12 * a : 12 * a + 3]
    R_d = ca.reshape(target[12 * a + 3 : 12 * a + 12], 3, 3)
    e_p, e_r = p_d - p, log3_expr(ca.mtimes(R_d, R.T))
    twist = ca.mtimes(J, dq[sl])
    de = target_v[6 * a : 6 * a + 6] - twist
    F = ca.vertcat(g["k_pos"] * e_p + g["d_pos"] * de[:3], g["k_rot"] * e_r + g["d_rot"] * de[3:])
    Ma = M[sl, sl]  # the arms are independent chains on a fixed base: M is block diagonal
    A = ca.mtimes(J, _spd_solve(Ma, J.T)) + g["pinv_damping"] ** 2 * ca.SX.eye(6)  # Lambda^-1
    # The feed-forward terms use Lambda with the extra damping of the arm's nearness to a singularity
    A_ff = A + singular_damping_expr(J, g) ** 2 * ca.SX.eye(6)
    jdot_dq = _jdot_dq(twist, q, dq)
    F = F - g["bias_compensation"] * _spd_solve(A_ff, jdot_dq)
    # A separate term, switched off exactly at c_acc = 0 (if_else, C's ?:: a non-finite a_d does
    # not reach F): the law without it to the last bit, for any c_bias.
    c_acc = g["acceleration_feedforward"]
    feed_a = c_acc * _spd_solve(A_ff, ins["target_a"][6 * a : 6 * a + 6])
    F = ca.if_else(c_acc != 0, F + feed_a, F)
    nd = ins["null_des"][sl]
    if projector == "kinematic":  # P = I - J^T (J J^T + lam^2 I)^-1 J
        Ak = ca.mtimes(J, J.T) + g["pinv_damping"] ** 2 * ca.SX.eye(6)
        ns = nd - ca.mtimes(J.T, _spd_solve(Ak, ca.mtimes(J, nd)))
    else:  # P = I - J^T Lambda_s J M_a^-1, damped like the feed-forward terms (docs/runtime.md)
        ns = nd - ca.mtimes(J.T, _spd_solve(A_ff, ca.mtimes(J, _spd_solve(Ma, nd))))
    return ca.mtimes(J.T, F), ns, ca.norm_2(e_p), ca.norm_2(e_r), J


@casadi_locked
def controller_function(robot: RobotModel, projector: str = "kinematic") -> ca.Function:
    """The control law of the impedance controller with the given projector, as one SX function.

    ``lac_control(q, dq, q_d, dq_d, target, target_v, target_a, gains) -> (tau, tau_null, pos_err, rot_err, J)``:
    ``dq_d`` is the desired nullspace velocity [rad/s] (the finite difference of the applied
    q_d); ``target`` is, per arm, the flange position then its rotation column-major
    (12 per arm); ``target_v`` the flange twists (6 per arm: [m/s], [rad/s], world frame);
    ``target_a`` their time derivatives, the target accelerations (6 per arm: [m/s^2],
    [rad/s^2], world frame); ``gains`` the
    :data:`GAIN_SCALARS` then c1, c2 and q_mid (see
    :meth:`~lac_casadi.control.impedance.ImpedanceController.gain_vector`).

    The law (the method's eq. 1-4, 11-13, with four switchable terms, each 0 by default)::

        tau_null = K_null (q_d - q) + D_null (c_ff dq_d - dq) + tau_limit          (eq. 4)
        F        = K_p e + D_p de - c_bias Lambda (Jdot dq) + c_acc Lambda a_d     (eq. 1)
        tau      = J^T F + P tau_null + g + C dq + c_damp b dq                     (eq. 2-3)

    with c_ff, c_bias, c_damp, c_acc the gains ``feedforward``, ``bias_compensation``,
    ``damping_compensation`` and ``acceleration_feedforward``, Lambda = (J M_a^-1 J^T +
    lam^2 I)^-1 per arm, a_d = ``target_a``, and b the model's viscous joint damping
    (:attr:`~lac_casadi.robots.model.RobotModel.joint_damping`). ``tau`` is before clipping;
    ``J`` is 6 x nq, the arms' flange Jacobians side by side. It is the generated controller
    of the fast closed loop, tested against
    :meth:`~lac_casadi.control.impedance.ImpedanceController.compute`.
    """
    if projector not in ("kinematic", "dynamic"):
        raise InputError(f"projector = {projector!r}; use 'kinematic' or 'dynamic'")
    sym = SymbolicModel(robot)
    nq, na = robot.nq, len(robot.arms)
    q = sym.q
    dq, q_d, dq_d = ca.SX.sym("dq", nq), ca.SX.sym("q_d", nq), ca.SX.sym("dq_d", nq)
    target, target_v = ca.SX.sym("target", 12 * na), ca.SX.sym("target_v", 6 * na)
    target_a = ca.SX.sym("target_a", 6 * na)
    gains = ca.SX.sym("gains", len(GAIN_SCALARS) + 3 * nq)
    g = {name: gains[i] for i, name in enumerate(GAIN_SCALARS)}
    g0 = len(GAIN_SCALARS)
    c1, c2, mid = gains[g0 : g0 + nq], gains[g0 + nq : g0 + 2 * nq], gains[g0 + 2 * nq :]
    k_lim = ca.fabs(
        g["k_limit"] * (ca.tanh(g["limit_steepness"] * (q - c1)) + ca.tanh(g["limit_steepness"] * (q - c2)))
    )
    null_des = (
        g["k_null"] * (q_d - q)
        + g["d_null"] * (g["feedforward"] * dq_d - dq)
        - k_lim * (q - mid)
        - 2 * ca.sqrt(k_lim) * dq
    )
    nle = nonlinear_effects_function(robot)(q, dq)
    M = mass_matrix_function(robot)(q)
    ins = {"q": q, "dq": dq, "g": g, "target": target, "target_v": target_v, "target_a": target_a}
    ins["null_des"] = null_des
    parts = [
        _arm_law(sym, a, robot.arm_slice(arm.name), arm.flange_frame, arm.joints, ins, M, projector)
        for a, arm in enumerate(robot.arms)
    ]
    tau_ns = ca.vertcat(*[pt[1] for pt in parts])
    damping = ca.DM(np.asarray(robot.joint_damping, dtype=float))
    tau = ca.vertcat(*[pt[0] for pt in parts]) + tau_ns + nle + g["damping_compensation"] * damping * dq
    outs = [tau, tau_ns, ca.vertcat(*[pt[2] for pt in parts]), ca.vertcat(*[pt[3] for pt in parts])]
    outs.append(ca.horzcat(*[pt[4] for pt in parts]))
    return ca.Function(
        "lac_control",
        [q, dq, q_d, dq_d, target, target_v, target_a, gains],
        outs,
        ["q", "dq", "q_d", "dq_d", "target", "target_v", "target_a", "gains"],
        ["tau", "tau_null", "pos_err", "rot_err", "J"],
        {"cse": True},
    )
