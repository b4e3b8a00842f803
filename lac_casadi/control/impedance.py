"""Dual-arm Cartesian impedance control with a nullspace joint impedance (the method's eq. 1-4, 11-13).

Per arm, with the world-aligned flange Jacobian J (6 x n), the pose error e
and the twist error de:

    F      = K_p e + D_p de + F_ext - c_bias Lambda (Jdot dq) + c_acc Lambda a_d   (eq. 1)
    tau    = J^T F                                                    (eq. 2)
           + P (tau_null + tau_limit)                                 (eq. 3)
           + g(q) + C(q, dq) dq          (gravity and Coriolis, from the controller's own Pinocchio model)
           + c_damp b dq                 (the model's viscous joint damping b, cancelled)
    tau_null  = K_null (q_d - q) + D_null (c_ff dq_d - dq)            (eq. 4)
    tau_limit = -K_adapt (q - q_mid) - D_adapt dq                      (eq. 11-13)
    K_adapt   = |K_m [tanh(b (q - c1)) + tanh(b (q - c2))]|,  D_adapt = 2 sqrt(K_adapt)
    Lambda    = (J M_a^-1 J^T + lambda^2 I)^-1                         (task-space inertia, M_a the arm's block)

The orientation error is the rotation vector log(R_d R^T) (SO(3), world
frame), not a difference of Euler angles. P is the dynamically consistent
I - J^T Lambda_s J M^-1 (the default; Lambda_s is Lambda damped near a singularity,
below) or the method's kinematic projector I - J^T (J^T)^+ with a damped pseudo-inverse.
The weights c_ff (``feedforward``), c_bias (``bias_compensation``), c_damp (``damping_compensation``) and c_acc
(``acceleration_feedforward``) default to 0, 1, 1 and 1: with the dynamic projector
that decouples the flanges from the nullspace motion. :meth:`ControllerGains.method`
is the method's own law (kinematic projector, every weight 0, lambda 0.02).
``Lambda Jdot dq`` is the operational-space velocity-product term: without it,
nullspace motion accelerates the flange by Jdot dq. ``Lambda a_d`` feeds the
target acceleration a_d (world frame) forward: without it the flange lags an
accelerating target by Lambda(q) a_d through the impedance, a lag that changes
as nullspace motion changes Lambda(q). Both feed-forward terms use Lambda with
extra damping as the arm nears a singularity (``singular_mu``, ``singular_damping``):
there Lambda grows without bound, and an undamped Lambda (Jdot dq) drives the
arm through the singularity. The dynamic projector uses the same Lambda_s, so that
with lambda = 0.002 the nullspace torque does not reach the flanges there either.
Torques are clipped to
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
        projector: ``"dynamic"`` (dynamically consistent, the default) or ``"kinematic"`` (the method's).
        feedforward: Weight c_ff of the desired nullspace velocity in eq. 4,
            D_null (c_ff dq_d - dq) [-]; 0 is the method's law, 1 full velocity feedforward.
        bias_compensation: Weight c_bias of the task-space velocity-product term
            F -= c_bias Lambda (Jdot dq) [-]; 0 off, 1 operational-space compensation.
        damping_compensation: Weight c_damp of tau += c_damp b dq, b the model's viscous
            joint damping (:attr:`RobotModel.joint_damping`) [-]; 0 off, 1 cancels it.
        acceleration_feedforward: Weight c_acc of the target-acceleration feed-forward
            F += c_acc Lambda a_d [-]; 0 off, 1 operational-space feed-forward.
        singular_mu: mu_0, where the feed-forward terms' Lambda starts to be damped: the
            estimate mu_est = 1 / sqrt(tr(J J^T) tr((J J^T + lambda^2 I)^-1)) (a lower bound
            of sigma_min / sigma_max, about 0.6 of it on the iiwa) below it [-]; 0 off.
        singular_damping: lam_s, the extra damping of that Lambda at a singularity: the
            feed-forward terms use (J M_a^-1 J^T + (lambda^2 + lam_s^2 f^2) I)^-1 with
            f = max(0, 1 - mu_est / mu_0), so that near a singularity, where Lambda grows
            without bound, they stay bounded [-]. The dynamic projector uses the same damped
            Lambda: with lam_s in the torques but not in the projector, the nullspace torque
            reached the flanges near a singularity and drove the arm through it.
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
    pinv_damping: float = 0.002
    projector: str = "dynamic"
    feedforward: float = 0.0
    bias_compensation: float = 1.0
    damping_compensation: float = 1.0
    acceleration_feedforward: float = 1.0
    singular_mu: float = 0.02
    singular_damping: float = 1.0

    def __post_init__(self) -> None:
        scalars = ("k_pos", "k_rot", "k_null", "k_limit", "limit_steepness", "limit_margin", "pinv_damping")
        scalars += ("singular_mu", "singular_damping")
        weights = ("feedforward", "bias_compensation", "damping_compensation", "acceleration_feedforward")
        for name in scalars + weights:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"ControllerGains.{name} = {v!r}; it must be a finite number >= 0")
        for name in ("d_pos", "d_rot", "d_null"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"ControllerGains.{name} = {v!r}; it must be None or a finite number >= 0")
        if self.projector not in ("kinematic", "dynamic"):
            raise InputError(f"ControllerGains.projector = {self.projector!r}; use 'kinematic' or 'dynamic'")

    @classmethod
    def method(cls, **overrides: float | str | None) -> ControllerGains:
        """The method's own law: the kinematic projector and no compensation or feed-forward.

        Its pseudo-inverse damping stays at 0.02, the value the law was measured with before
        the default became 0.002 (the kinematic projector has no singular damping).

        The defaults instead decouple the task from the nullspace (dynamically consistent
        projector, the task-space bias, the joint damping and the target acceleration
        compensated); docs/runtime.md gives the measurements behind that choice.
        """
        base = {
            "projector": "kinematic",
            "feedforward": 0.0,
            "bias_compensation": 0.0,
            "damping_compensation": 0.0,
            "acceleration_feedforward": 0.0,
            "pinv_damping": 0.02,
        }
        return cls(**{**base, **overrides})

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
        dq_d: np.ndarray | None = None,
        target_a: np.ndarray | None = None,
        use_nullspace: bool = True,
        gravity_only: bool = False,
    ) -> ControlOutput:
        """Torques for one control step (the module's law).

        Args:
            q, dq: Measured joint positions [rad] and velocities [rad/s] (nq,).
            target_p, target_R: Desired flange positions (n_arms, 3) and rotations (n_arms, 3, 3).
            q_d: Desired nullspace configuration (nq,) [rad].
            target_v: Desired flange twists (n_arms, 6): linear [m/s], angular [rad/s]; zero if ``None``.
            f_ext: Desired external wrenches (n_arms, 6) [N, N*m]; zero if ``None``.
            dq_d: Desired nullspace velocity (nq,) [rad/s], weighted by ``gains.feedforward``;
                zero if ``None``.
            target_a: Desired flange accelerations (n_arms, 6), the time derivative of
                ``target_v``: linear [m/s^2], angular [rad/s^2], world frame; weighted by
                ``gains.acceleration_feedforward``; zero if ``None``.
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
            M = None
            feed_a = bool(g.acceleration_feedforward) and target_a is not None
            if (g.projector == "dynamic" and use_nullspace) or g.bias_compensation or feed_a:
                M = pin.crba(model, data, q_full)
                M = np.triu(M) + np.triu(M, 1).T
                M = M[np.ix_(self._v, self._v)]
            jdot_dq = self.flange_bias(q, dq) if g.bias_compensation else None
            ff = np.zeros(self.robot.nq) if dq_d is None else g.feedforward * np.asarray(dq_d, dtype=float)
            null_des = g.k_null * (q_d - q) + self._d_null * (ff - dq) + self.limit_torque(q, dq)
            for a, (fid, sl) in enumerate(zip(self._fids, self._slices)):
                J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)[:, self._v[sl]]
                oMf = data.oMf[fid]
                e = np.concatenate([target_p[a] - oMf.translation, pin.log3(target_R[a] @ oMf.rotation.T)])
                pos_err[a], rot_err[a] = np.linalg.norm(e[:3]), np.linalg.norm(e[3:])
                twist = J @ dq[sl]
                de = (np.zeros(6) if target_v is None else target_v[a]) - twist
                F = self._K @ e + self._D @ de + (np.zeros(6) if f_ext is None else f_ext[a])
                Ma = None if M is None else M[sl, sl]
                Lam = None if Ma is None else self._task_inertia(J, Ma)  # the inertial terms' and the projector's
                if jdot_dq is not None or feed_a:
                    bias_a = None if jdot_dq is None else jdot_dq[a]
                    F = self._inertial_terms(F, Lam, bias_a, target_a[a] if feed_a else None)
                tau_task[sl] = J.T @ F
                if use_nullspace:
                    tau_ns[sl] = self._projector(J, Ma, Lam) @ null_des[sl]
        tau = tau_task + tau_ns + comp
        if g.damping_compensation:
            tau = tau + g.damping_compensation * self.robot.joint_damping * dq
        clipped_tau = np.clip(tau, -self._tau_max, self._tau_max)
        return ControlOutput(
            tau=clipped_tau,
            tau_null=tau_ns,
            clipped=bool(np.any(clipped_tau != tau)),
            position_error=pos_err,
            orientation_error=rot_err,
        )

    def _inertial_terms(
        self, F: np.ndarray, Lam: np.ndarray, jdot_dq: np.ndarray | None, a_d: np.ndarray | None
    ) -> np.ndarray:
        """F - c_bias Lambda_s (Jdot dq) + c_acc Lambda_s a_d of one arm, each term where it is given."""
        g = self.gains
        if jdot_dq is not None:
            F = F - g.bias_compensation * Lam @ jdot_dq
        if a_d is not None:
            F = F + g.acceleration_feedforward * Lam @ np.asarray(a_d, dtype=float)
        return F

    def _task_inertia(self, J: np.ndarray, Ma: np.ndarray) -> np.ndarray:
        """Lambda_s = (J M_a^-1 J^T + (lambda^2 + lam_s^2) I)^-1, the feed-forward terms' task inertia.

        lam_s = ``singular_damping`` max(0, 1 - mu_est / ``singular_mu``) grows as the arm nears
        a singularity (see :class:`ControllerGains`).
        """
        g = self.gains
        lam2 = g.pinv_damping**2
        extra = 0.0
        if g.singular_mu > 0:
            JJ = J @ J.T
            mu_est = 1.0 / math.sqrt(np.trace(JJ) * np.trace(np.linalg.inv(JJ + lam2 * np.eye(6))))
            extra = (g.singular_damping * max(0.0, 1.0 - mu_est / g.singular_mu)) ** 2
        return np.linalg.inv(J @ np.linalg.solve(Ma, J.T) + (lam2 + extra) * np.eye(6))

    def _projector(self, J: np.ndarray, Ma: np.ndarray | None, Lam: np.ndarray | None) -> np.ndarray:
        """P of eq. 3: kinematic I - J^T (J J^T + lam^2 I)^-1 J, or dynamic I - J^T Lambda_s J M_a^-1."""
        n, lam2 = J.shape[1], self.gains.pinv_damping**2
        if self.gains.projector == "kinematic":
            return np.eye(n) - J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), J)
        return np.eye(n) - J.T @ Lam @ np.linalg.solve(Ma, J.T).T  # J M_a^-1 = (M_a^-1 J^T)^T, M_a symmetric

    def flange_bias(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Per arm Jdot dq (n_arms, 6): the flange's classical acceleration at zero joint acceleration.

        Linear [m/s^2] then angular [rad/s^2], from Pinocchio. In LOCAL_WORLD_ALIGNED the classical
        acceleration is d/dt (J dq) of the world-aligned Jacobian, so at ddq = 0 it is Jdot dq. The
        pass recomputes the joint placements at the same q, so the Jacobians and frame placements
        computed before stay valid.
        """
        model, data = self.model, self.data
        v_full = np.zeros(model.nv)
        v_full[self._v] = dq
        pin.forwardKinematics(model, data, self.robot.full_q(q), v_full, np.zeros(model.nv))
        return np.array(
            [pin.getFrameClassicalAcceleration(model, data, f, pin.LOCAL_WORLD_ALIGNED).vector for f in self._fids]
        )
