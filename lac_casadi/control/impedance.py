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

import numpy as np
import pinocchio as pin

from ..errors import InputError
from ..robots.model import RobotModel
from ..symbolic.control_law import GAIN_SCALARS, controller_function, log3_expr

__all__ = [
    "GAIN_SCALARS",
    "ControlOutput",
    "ControllerGains",
    "ImpedanceController",
    "controller_function",
    "log3_expr",
]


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

    def __post_init__(self) -> None:
        for name in ("k_pos", "k_rot", "k_null", "k_limit", "limit_steepness", "limit_margin", "pinv_damping"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"ControllerGains.{name} = {v!r}; it must be a finite number >= 0")
        for name in ("d_pos", "d_rot", "d_null"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"ControllerGains.{name} = {v!r}; it must be None or a finite number >= 0")
        if self.projector not in ("kinematic", "dynamic"):
            raise InputError(f"ControllerGains.projector = {self.projector!r}; use 'kinematic' or 'dynamic'")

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
        filled = {"d_pos": d_pos, "d_rot": d_rot, "d_null": d_null}
        scalars = [filled[name] if name in filled else getattr(g, name) for name in GAIN_SCALARS]
        return np.concatenate([scalars, self._c1, self._c2, self._mid]).astype(float)

    def flange_poses(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
