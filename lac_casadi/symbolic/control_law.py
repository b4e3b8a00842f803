"""The SX control law of the compiled loop: the impedance law of eq. 1-4, 11-13 as one CasADi function.

It is the symbolic twin of the numeric
:class:`~lac_casadi.control.impedance.ImpedanceController` (tested against it)
and the function that codegen generates as C for the fast closed loop.
"""

from __future__ import annotations

import casadi as ca

from ..errors import InputError
from ..robots.model import RobotModel
from .kinematics import SymbolicModel, mass_matrix_function, nonlinear_effects_function

__all__ = ["GAIN_SCALARS", "controller_function", "log3_expr"]


# Layout of the gain vector of controller_function: these 9 scalars, then c1, c2 and q_mid (nq each).
GAIN_SCALARS = ("k_pos", "k_rot", "d_pos", "d_rot", "k_null", "d_null", "k_limit", "limit_steepness", "pinv_damping")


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


def controller_function(robot: RobotModel, projector: str = "kinematic") -> ca.Function:
    """The control law of the impedance controller with the given projector, as one SX function.

    ``lac_control(q, dq, q_d, target, target_v, gains) -> (tau, tau_null, pos_err, rot_err, J)``:
    ``target`` is, per arm, the flange position then its rotation column-major
    (12 per arm); ``target_v`` the flange twists (6 per arm); ``gains`` the
    :data:`GAIN_SCALARS` then c1, c2 and q_mid (see
    :meth:`~lac_casadi.control.impedance.ImpedanceController.gain_vector`).
    ``tau`` is before clipping; ``J`` is 6 x nq, the arms' flange Jacobians side by
    side. It is the generated controller of the fast closed loop, tested against
    :meth:`~lac_casadi.control.impedance.ImpedanceController.compute`.
    """
    if projector not in ("kinematic", "dynamic"):
        raise InputError(f"projector = {projector!r}; use 'kinematic' or 'dynamic'")
    sym = SymbolicModel(robot)
    nq, na = robot.nq, len(robot.arms)
    q = sym.q
    dq, q_d = ca.SX.sym("dq", nq), ca.SX.sym("q_d", nq)
    target, target_v = ca.SX.sym("target", 12 * na), ca.SX.sym("target_v", 6 * na)
    gains = ca.SX.sym("gains", len(GAIN_SCALARS) + 3 * nq)
    k_pos, k_rot, d_pos, d_rot, k_null, d_null, k_m, b, lam = (gains[i] for i in range(len(GAIN_SCALARS)))
    g0 = len(GAIN_SCALARS)
    c1, c2, mid = gains[g0 : g0 + nq], gains[g0 + nq : g0 + 2 * nq], gains[g0 + 2 * nq :]
    k_lim = ca.fabs(k_m * (ca.tanh(b * (q - c1)) + ca.tanh(b * (q - c2))))
    null_des = k_null * (q_d - q) - d_null * dq - k_lim * (q - mid) - 2 * ca.sqrt(k_lim) * dq
    nle = nonlinear_effects_function(robot)(q, dq)
    M = mass_matrix_function(robot)(q) if projector == "dynamic" else None
    tau_task, tau_ns, pos_err, rot_err, jacs = [], [], [], [], []
    for a, arm in enumerate(robot.arms):
        sl = robot.arm_slice(arm.name)
        p, R = sym.frame_pose_expr(arm.flange_frame)
        J = sym.frame_jacobian_expr(arm.flange_frame, arm.joints)
        p_d = target[12 * a : 12 * a + 3]
        R_d = ca.reshape(target[12 * a + 3 : 12 * a + 12], 3, 3)
        e_p, e_r = p_d - p, log3_expr(ca.mtimes(R_d, R.T))
        twist = ca.mtimes(J, dq[sl])
        de = target_v[6 * a : 6 * a + 6] - twist
        F = ca.vertcat(k_pos * e_p + d_pos * de[:3], k_rot * e_r + d_rot * de[3:])
        tau_task.append(ca.mtimes(J.T, F))
        nd = null_des[sl]
        if M is None:  # P = I - J^T (J J^T + lam^2 I)^-1 J
            A = ca.mtimes(J, J.T) + lam**2 * ca.SX.eye(6)
            tau_ns.append(nd - ca.mtimes(J.T, _spd_solve(A, ca.mtimes(J, nd))))
        else:  # P = I - J^T (J M^-1 J^T + lam^2 I)^-1 J M^-1, with the arm's own block of M
            Ma = M[sl, sl]
            A = ca.mtimes(J, _spd_solve(Ma, J.T)) + lam**2 * ca.SX.eye(6)
            tau_ns.append(nd - ca.mtimes(J.T, _spd_solve(A, ca.mtimes(J, _spd_solve(Ma, nd)))))
        pos_err.append(ca.norm_2(e_p))
        rot_err.append(ca.norm_2(e_r))
        jacs.append(J)
    tau_ns = ca.vertcat(*tau_ns)
    tau = ca.vertcat(*tau_task) + tau_ns + nle
    outs = [tau, tau_ns, ca.vertcat(*pos_err), ca.vertcat(*rot_err), ca.horzcat(*jacs)]
    return ca.Function(
        "lac_control",
        [q, dq, q_d, target, target_v, gains],
        outs,
        ["q", "dq", "q_d", "target", "target_v", "gains"],
        ["tau", "tau_null", "pos_err", "rot_err", "J"],
        {"cse": True},
    )
