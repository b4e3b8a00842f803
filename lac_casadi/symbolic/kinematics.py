"""Symbolic kinematics and capsule distances of a :class:`~lac_casadi.robots.model.RobotModel` in CasADi SX.

The PyPI ``pin`` wheel has no ``pinocchio.casadi``, so the expressions are built
here by walking Pinocchio's model tree: for every joint ``j``,

    T_world_j(q) = T_world_parent(j)(q) * jointPlacements[j] * M_j(q_j)

where ``M_j`` is a rotation about (revolute) or a translation along
(prismatic) the joint axis. Joints that belong to no arm are held at the
model's ``q_reference`` and enter as constants; fixed joints are Pinocchio
frames with a constant placement on their parent joint.

Every output is a named :class:`casadi.Function` with named inputs and
outputs, so it can be mapped over a horizon and generated as C:

* ``fk_<frame>``: ``q -> (p, R)``, the frame's world position [m] and rotation.
* ``jacobian_<arm>``: ``q -> J``, the 6 x n_arm geometric Jacobian of the arm's
  flange, world-aligned (Pinocchio's LOCAL_WORLD_ALIGNED: rows are the linear
  velocity of the frame origin, then the angular velocity, both in world axes).
* ``capsule_endpoints``: ``q -> (A, B)``, 3 x K world endpoints of every capsule.
* ``capsule_distance``: ``(a1, b1, r1, a2, b2, r2) -> d``, signed capsule distance.
* ``capsule_distances``: ``q -> d``, the distance of every inter-arm pair.
"""

from __future__ import annotations

import re

import casadi as ca
import pinocchio as pin

from ..errors import InputError
from ..robots.model import RobotModel
from .dynamics import mass_matrix_function, nonlinear_effects_function, rnea_expr
from .linalg import capsule_distance_function, compose, joint_motion, segment_closest_parameters, snap
from .threads import casadi_locked

# mass_matrix_function, nonlinear_effects_function, rnea_expr (dynamics) and
# capsule_distance_function, segment_closest_parameters (linalg) are re-exported
# for the imports of the flat layout (``lac_casadi.symbolic_model``).
__all__ = [
    "SymbolicModel",
    "capsule_distance_function",
    "mass_matrix_function",
    "nonlinear_effects_function",
    "rnea_expr",
    "segment_closest_parameters",
]


def _c_name(name: str) -> str:
    return re.sub(r"\W", "_", name)


class SymbolicModel:
    """CasADi SX kinematics and capsule distances of a robot model.

    Args:
        robot: The loaded robot and its arm specs.

    Attributes:
        q: The ``(robot.nq, 1)`` SX symbol every function takes (joint order:
            the arms in spec order, each in chain order).
        capsule_distance: The generic two-capsule distance function.
        capsule_endpoints: World endpoints of every capsule.
        capsule_distances: Distances of the inter-arm pairs ``robot.pairs``.
    """

    @casadi_locked
    def __init__(self, robot: RobotModel):
        self.robot = robot
        model = robot.pin_model
        self.q = ca.SX.sym("q", robot.nq)
        self._data = model.createData()
        pin.forwardKinematics(model, self._data, robot.q_reference)
        self._arm_of_joint = {jid: k for k, jid in enumerate(robot.joint_ids)}
        self._joint_cache: dict[int, tuple] = {0: (ca.SX.eye(3), ca.SX.zeros(3, 1))}
        self._fk: dict[str, ca.Function] = {}
        self._jac: dict[str, ca.Function] = {}

        self.capsule_distance = capsule_distance_function()
        A, B = [], []
        for cap in robot.capsules:
            p, R = self.frame_pose_expr(cap.link)
            A.append(ca.mtimes(R, ca.DM(cap.a)) + p)
            B.append(ca.mtimes(R, ca.DM(cap.b)) + p)
        A = ca.horzcat(*A) if A else ca.SX(3, 0)
        B = ca.horzcat(*B) if B else ca.SX(3, 0)
        self.capsule_endpoints = ca.Function("capsule_endpoints", [self.q], [A, B], ["q"], ["A", "B"])
        d = [
            self.capsule_distance(
                A[:, p.first],
                B[:, p.first],
                robot.capsules[p.first].radius,
                A[:, p.second],
                B[:, p.second],
                robot.capsules[p.second].radius,
            )
            for p in robot.pairs
        ]
        self.capsule_distances = ca.Function(
            "capsule_distances", [self.q], [ca.vertcat(*d) if d else ca.SX(0, 1)], ["q"], ["d"]
        )

    # --- the tree walk -----------------------------------------------------

    def _joint_pose(self, jid: int) -> tuple[ca.SX, ca.SX]:
        """(R, p) of joint frame ``jid`` in the world, as SX (cached)."""
        if jid in self._joint_cache:
            return self._joint_cache[jid]
        model = self.robot.pin_model
        R_par, p_par = self._joint_pose(model.parents[jid])
        k = self._arm_of_joint.get(jid)
        # Not an arm joint: held at q_reference, so its whole placement is a constant.
        M = self._data.liMi[jid] if k is None else model.jointPlacements[jid]
        R, p = compose(R_par, p_par, ca.DM(snap(M.rotation)), ca.DM(snap(M.translation)))
        if k is not None:
            R, p = joint_motion(R, p, self.robot.joint_kinds[k], self.q[k])
        self._joint_cache[jid] = (R, p)
        return R, p

    def frame_pose_expr(self, frame: str) -> tuple[ca.SX, ca.SX]:
        """World position ``p`` (3x1) and rotation ``R`` (3x3) of ``frame`` as SX in :attr:`q`."""
        f = self.robot.pin_model.frames[self.robot.frame_id(frame)]
        R_j, p_j = self._joint_pose(f.parentJoint)
        R, p = compose(R_j, p_j, ca.DM(snap(f.placement.rotation)), ca.DM(snap(f.placement.translation)))
        return p, R

    def frame_jacobian_expr(self, frame: str, joints: tuple[str, ...] | None = None) -> ca.SX:
        """World-aligned 6 x n Jacobian of ``frame`` w.r.t. ``joints`` (default: all arm joints).

        Column of revolute joint j with world axis z_j at origin o_j:
        ``[z_j x (p - o_j); z_j]``; of prismatic joint j: ``[z_j; 0]``. A joint
        that does not move the frame gives a zero column.
        """
        robot = self.robot
        joints = robot.joint_names if joints is None else joints
        p, _ = self.frame_pose_expr(frame)
        f = robot.pin_model.frames[robot.frame_id(frame)]
        ancestors = robot.joint_ancestors(f.parentJoint)
        cols = []
        for jn in joints:
            if jn not in robot.joint_names:
                raise InputError(f"unknown arm joint '{jn}'; valid arm joints are: {', '.join(robot.joint_names)}")
            k = robot.joint_names.index(jn)
            jid = robot.joint_ids[k]
            if jid not in ancestors:
                cols.append(ca.SX.zeros(6, 1))
                continue
            R_j, o_j = self._joint_pose(jid)
            z = ca.mtimes(R_j, ca.DM(robot.joint_kinds[k].axis))
            if robot.joint_kinds[k].kind == "revolute":
                cols.append(ca.vertcat(ca.cross(z, p - o_j), z))
            else:
                cols.append(ca.vertcat(z, ca.SX.zeros(3, 1)))
        return ca.horzcat(*cols)

    # --- named functions ---------------------------------------------------

    @casadi_locked
    def fk(self, frame: str) -> ca.Function:
        """``fk_<frame>: q -> (p, R)``, the world pose of ``frame``.

        Raises:
            LacError: for an unknown frame, listing the valid names.
        """
        if frame not in self._fk:
            p, R = self.frame_pose_expr(frame)
            self._fk[frame] = ca.Function(f"fk_{_c_name(frame)}", [self.q], [p, R], ["q"], ["p", "R"])
        return self._fk[frame]

    @casadi_locked
    def jacobian(self, arm: str) -> ca.Function:
        """``jacobian_<arm>: q -> J``, the 6 x n_arm world-aligned Jacobian of the arm's flange."""
        if arm not in self._jac:
            spec = self.robot.arm(arm)
            J = self.frame_jacobian_expr(spec.flange_frame, spec.joints)
            self._jac[arm] = ca.Function(f"jacobian_{_c_name(arm)}", [self.q], [J], ["q"], ["J"])
        return self._jac[arm]

    def flange_pose(self, arm: str) -> ca.Function:
        """The ``fk_<flange>`` function of ``arm``."""
        return self.fk(self.robot.arm(arm).flange_frame)
