"""Dual-arm Cartesian impedance control with a nullspace joint impedance (the method's eq. 1-4, 11-13).

Per arm, with the world-aligned flange Jacobian J (6 x n), the pose error e
and the twist error de:

    F      = K_p e + D_p de + F_ext                                  (eq. 1)
    tau    = J^T F                                                    (eq. 2)
           + P (tau_null + tau_limit)                                 (eq. 3)
           + g(q) + C(q, dq) dq          (gravity and Coriolis, from the controller's own Pinocchio model)
    tau_null  = K_null (q_d - q) - D_null dq                          (eq. 4)
    tau_limit = -K_adapt (q - q_mid) - D_adapt dq                      (eq. 11-13)
    K_adapt   = |K_m [tanh(b (q - c1)) + tanh(b (q - c2))]|,  D_adapt = 2 sqrt(K_adapt)

The orientation error is the rotation vector log(R_d R^T) (SO(3), world
frame), not a difference of Euler angles. P is the kinematic projector
I - J^T (J^T)^+ with a damped pseudo-inverse, or, as an option, the
dynamically consistent I - J^T (J M^-1 J^T)^-1 J M^-1. Torques are clipped to
the actuator limits and each clipped step is counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from ..errors import LacError
from ..robots.model import RobotModel

__all__ = ["ControllerGains", "ControlOutput", "ImpedanceController", "controller_function"]


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the dual-arm impedance controller, the same for both arms.

    Attributes:
        k_pos: Translational Cartesian stiffness K_p [N/m].
        k_rot: Rotational Cartesian stiffness [N*m/rad].
        d_pos: Translational damping [N*s/m]; ``None`` for 2 sqrt(k_pos).
        d_rot: Rotational damping [N*m*s/rad]; ``None`` for 2 sqrt(k_rot).
        k_null: Nullspace joint stiffness K_null [N*m/rad].
        d_null: Nullspace joint damping D_null [N*m*s/rad]; ``None`` for 2 sqrt(k_null).
        k_limit: K_m, the largest adaptive joint-limit stiffness is 2 K_m [N*m/rad].
        limit_steepness: b of eq. 11 [1/rad].
        limit_margin: c1 = q_min + margin and c2 = q_max - margin [rad].
        pinv_damping: Damping lambda of the pseudo-inverse (J J^T + lambda^2 I)^-1 [-].
        projector: ``"kinematic"`` (the method's) or ``"dynamic"`` (dynamically consistent).
    """

    k_pos: float = 1500.0
    k_rot: float = 150.0
    d_pos: float | None = None
    d_rot: float | None = None
    k_null: float = 30.0
    d_null: float | None = None
    k_limit: float = 40.0
    limit_steepness: float = 20.0
    limit_margin: float = math.radians(12.0)
    pinv_damping: float = 0.02
    projector: str = "kinematic"

    def __post_init__(self):
        for name in ("k_pos", "k_rot", "k_null", "k_limit", "limit_steepness", "limit_margin", "pinv_damping"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise LacError(f"ControllerGains.{name} = {v!r}; it must be a finite number >= 0")
        for name in ("d_pos", "d_rot", "d_null"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise LacError(f"ControllerGains.{name} = {v!r}; it must be None or a finite number >= 0")
        if self.projector not in ("kinematic", "dynamic"):
            raise LacError(f"ControllerGains.projector = {self.projector!r}; use 'kinematic' or 'dynamic'")

    def damping(self) -> tuple[float, float, float]:
        """(d_pos, d_rot, d_null) with the critical-damping defaults filled in."""
        return (
            2 * math.sqrt(self.k_pos) if self.d_pos is None else self.d_pos,
            2 * math.sqrt(self.k_rot) if self.d_rot is None else self.d_rot,
            2 * math.sqrt(self.k_null) if self.d_null is None else self.d_null,
        )


@dataclass(frozen=True)
class ControlOutput:
    """One control step's torques and what went into them."""

    tau: np.ndarray  # (nq,) commanded, after clipping [N*m]
    tau_null: np.ndarray  # (nq,) projected nullspace + joint-limit torques [N*m]
    clipped: bool  # some joint hit its torque limit this step
    position_error: np.ndarray  # (n_arms,) ||x_d - x|| [m]
    orientation_error: np.ndarray  # (n_arms,) ||log(R_d R^T)|| [rad]


class ImpedanceController:
    """The torque controller, computed from the controller's own Pinocchio model.

    Args:
        robot: The robot (its Pinocchio model, with armature, is the controller's model).
        gains: Controller gains.
    """

    def __init__(self, robot: RobotModel, gains: ControllerGains | None = None):
        self.robot = robot
        self.gains = gains or ControllerGains()
        self.model = robot.pin_model
        self.data = self.model.createData()
        self._fids = [robot.frame_id(a.flange_frame) for a in robot.arms]
        self._slices = [robot.arm_slice(a.name) for a in robot.arms]
        self._v = robot.v_index
        lo, hi = robot.lower, robot.upper
        self._mid = 0.5 * (lo + hi)
        self._c1 = lo + self.gains.limit_margin
        self._c2 = hi - self.gains.limit_margin
        self._tau_max = robot.effort_limit.copy()
        d_pos, d_rot, self._d_null = self.gains.damping()
        g = self.gains
        self._K = np.diag([g.k_pos] * 3 + [g.k_rot] * 3)
        self._D = np.diag([d_pos] * 3 + [d_rot] * 3)

    def gain_vector(self) -> np.ndarray:
        """The ``gains`` input of :func:`controller_function` for these gains and this robot."""
        g = self.gains
        d_pos, d_rot, d_null = g.damping()
        scalars = [g.k_pos, g.k_rot, d_pos, d_rot, g.k_null, d_null, g.k_limit, g.limit_steepness, g.pinv_damping]
        return np.concatenate([scalars, self._c1, self._c2, self._mid]).astype(float)

    def flange_poses(self, q: np.ndarray):
        """World positions (n_arms, 3) and rotations (n_arms, 3, 3) of the flanges."""
        pin.framesForwardKinematics(self.model, self.data, self.robot.full_q(q))
        return (
            np.array([self.data.oMf[f].translation for f in self._fids]),
            np.array([self.data.oMf[f].rotation for f in self._fids]),
        )

    def limit_torque(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """The adaptive joint-limit torque of eq. 11-13."""
        g = self.gains
        k = np.abs(
            g.k_limit * (np.tanh(g.limit_steepness * (q - self._c1)) + np.tanh(g.limit_steepness * (q - self._c2)))
        )
        return -k * (q - self._mid) - 2 * np.sqrt(k) * dq

    def compute(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        target_p: np.ndarray,
        target_R: np.ndarray,
        q_d: np.ndarray,
        target_v: np.ndarray | None = None,
        f_ext: np.ndarray | None = None,
        *,
        use_nullspace: bool = True,
        gravity_only: bool = False,
    ) -> ControlOutput:
        """Torques for one control step.

        Args:
            q, dq: Measured joint positions [rad] and velocities [rad/s] (nq,).
            target_p, target_R: Desired flange positions (n_arms, 3) and rotations (n_arms, 3, 3).
            q_d: Desired nullspace configuration (nq,) [rad].
            target_v: Desired flange twists (n_arms, 6): linear [m/s], angular [rad/s]; zero if ``None``.
            f_ext: Desired external wrenches (n_arms, 6) [N, N*m]; zero if ``None``.
            use_nullspace: Add the projected nullspace and joint-limit torques.
            gravity_only: Only gravity and Coriolis compensation (for checks).
        """
        model, data, g = self.model, self.data, self.gains
        q_full = self.robot.full_q(q)
        v_full = np.zeros(model.nv)
        v_full[self._v] = dq
        pin.computeJointJacobians(model, data, q_full)  # also the joint placements
        pin.updateFramePlacements(model, data)
        comp = pin.nonLinearEffects(model, data, q_full, v_full)[self._v]
        n_arms = len(self._fids)
        pos_err, rot_err = np.zeros(n_arms), np.zeros(n_arms)
        tau_task = np.zeros(self.robot.nq)
        tau_ns = np.zeros(self.robot.nq)
        if not gravity_only:
            K, D, d_null = self._K, self._D, self._d_null
            M = None
            if g.projector == "dynamic" and use_nullspace:
                M = pin.crba(model, data, q_full)
                M = np.triu(M) + np.triu(M, 1).T
                M = M[np.ix_(self._v, self._v)]
            null_des = g.k_null * (q_d - q) - d_null * dq + self.limit_torque(q, dq)
            for a, (fid, sl) in enumerate(zip(self._fids, self._slices)):
                J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)[:, self._v[sl]]
                oMf = data.oMf[fid]
                e = np.concatenate([target_p[a] - oMf.translation, pin.log3(target_R[a] @ oMf.rotation.T)])
                pos_err[a], rot_err[a] = np.linalg.norm(e[:3]), np.linalg.norm(e[3:])
                twist = J @ dq[sl]
                de = (np.zeros(6) if target_v is None else target_v[a]) - twist
                F = K @ e + D @ de + (np.zeros(6) if f_ext is None else f_ext[a])
                tau_task[sl] = J.T @ F
                if use_nullspace:
                    n = J.shape[1]
                    if M is None:
                        JJt = J @ J.T + g.pinv_damping**2 * np.eye(6)
                        P = np.eye(n) - J.T @ np.linalg.solve(JJt, J)
                    else:
                        Minv = np.linalg.inv(M[sl, sl])
                        Lam = np.linalg.inv(J @ Minv @ J.T + g.pinv_damping**2 * np.eye(6))
                        P = np.eye(n) - J.T @ Lam @ J @ Minv
                    tau_ns[sl] = P @ null_des[sl]
        tau = tau_task + tau_ns + comp
        clipped_tau = np.clip(tau, -self._tau_max, self._tau_max)
        return ControlOutput(
            tau=clipped_tau,
            tau_null=tau_ns,
            clipped=bool(np.any(clipped_tau != tau)),
            position_error=pos_err,
            orientation_error=rot_err,
        )


# Layout of the gain vector of controller_function: these 9 scalars, then c1, c2 and q_mid (nq each).
GAIN_SCALARS = ("k_pos", "k_rot", "d_pos", "d_rot", "k_null", "d_null", "k_limit", "limit_steepness", "pinv_damping")


def _skew_vee(M):
    """vee((M - M^T) / 2)."""
    return 0.5 * ca.vertcat(M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1])


def log3_expr(R):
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


def _spd_solve(A, b):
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
    """The control law of :class:`ImpedanceController` with the given projector as one SX function.

    ``lac_control(q, dq, q_d, target, target_v, gains) -> (tau, tau_null, pos_err, rot_err, J)``:
    ``target`` is, per arm, the flange position then its rotation column-major
    (12 per arm); ``target_v`` the flange twists (6 per arm); ``gains`` the
    :data:`GAIN_SCALARS` then c1, c2 and q_mid (see :meth:`ImpedanceController.gain_vector`).
    ``tau`` is before clipping; ``J`` is 6 x nq, the arms' flange Jacobians side by
    side. It is the generated controller of the fast closed loop, tested against
    :meth:`ImpedanceController.compute`.
    """
    from ..symbolic.kinematics import SymbolicModel, mass_matrix_function, nonlinear_effects_function

    if projector not in ("kinematic", "dynamic"):
        raise LacError(f"projector = {projector!r}; use 'kinematic' or 'dynamic'")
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
