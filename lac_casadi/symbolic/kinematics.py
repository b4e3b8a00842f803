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
import numpy as np
import pinocchio as pin

from ..errors import LacError
from ..robots.model import RobotModel

__all__ = [
    "SymbolicModel",
    "capsule_distance_function",
    "mass_matrix_function",
    "nonlinear_effects_function",
    "rnea_expr",
    "segment_closest_parameters",
]

# Squared segment length below which a capsule is treated as a sphere [m^2].
_POINT_EPS = 1e-12
# Segments count as parallel when sin^2 of their angle is below this.
_PARALLEL_EPS = 1e-12
# Added under the square root of the squared segment distance so that the
# gradient stays finite when the segments touch or cross [m^2]. It moves the
# distance by at most 1e-10 m, and only when the segments meet.
_NORM_EPS = 1e-20
# Placement entries smaller than this are round-off of sin(pi), cos(pi/2):
# snapping them to zero keeps the SX graphs (and the generated C) small.
_SNAP = 1e-14


def _snap(m: np.ndarray) -> np.ndarray:
    m = np.array(m, dtype=float)
    m[np.abs(m) < _SNAP] = 0.0
    return m


def _compose(R1, p1, R2, p2):
    return ca.mtimes(R1, R2), ca.mtimes(R1, p2) + p1


def _axis_rotation(axis: tuple[float, float, float], angle):
    """Rotation by ``angle`` about a unit ``axis`` as a 3x3 SX matrix."""
    c, s = ca.cos(angle), ca.sin(angle)
    if axis == (1.0, 0.0, 0.0):
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if axis == (0.0, 1.0, 0.0):
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    if axis == (0.0, 0.0, 1.0):
        return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
    x, y, z = axis
    K = ca.DM([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return ca.DM.eye(3) + s * K + (1 - c) * ca.DM(np.outer(axis, axis) - np.eye(3))


def _clamp01(x):
    return ca.fmin(ca.fmax(x, 0), 1)


def segment_closest_parameters(p1, q1, p2, q2, lengths_sq=None):
    """Parameters ``(s, t)`` of the closest points ``p1 + s(q1-p1)``, ``p2 + t(q2-p2)``.

    The branch-free SX form of the standard clamped closest-point algorithm
    for two segments. It handles zero-length segments (points) and parallel
    segments; every division is guarded, so no branch produces inf or NaN.

    ``lengths_sq``: the two squared segment lengths, when they are known
    numbers (the segments of rigid capsules): the algorithm then uses them
    instead of computing them, and drops the branches they decide (about a
    quarter of the operations). They must equal ``|q1 - p1|^2`` and
    ``|q2 - p2|^2``.
    """
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    if lengths_sq is None:
        a, e = ca.dot(d1, d1), ca.dot(d2, d2)
        a_ok, e_ok = a > _POINT_EPS, e > _POINT_EPS
        a_s, e_s = ca.if_else(a_ok, a, 1), ca.if_else(e_ok, e, 1)
    else:
        a, e = (float(v) for v in lengths_sq)
        a_ok, e_ok = a > _POINT_EPS, e > _POINT_EPS  # Python bools: the branches fold away
        a_s, e_s = (a if a_ok else 1.0), (e if e_ok else 1.0)
    b, c, f = ca.dot(d1, d2), ca.dot(d1, r), ca.dot(d2, r)
    denom = a * e - b * b
    parallel = denom <= _PARALLEL_EPS * a_s * e_s
    # General case: the closest point of the infinite lines on segment 1
    # (any point when parallel), then the closest point on segment 2, then
    # segment 1 again if segment 2's parameter had to be clamped.
    inv_a, inv_e = 1 / a_s, 1 / e_s  # constants when the lengths are known
    s = ca.if_else(parallel, 0, _clamp01((b * f - c * e) / ca.if_else(parallel, 1, denom)))
    t = (b * s + f) * inv_e
    s = ca.if_else(t < 0, _clamp01(-c * inv_a), ca.if_else(t > 1, _clamp01((b - c) * inv_a), s))
    t = _clamp01(t)
    s = _select(a_ok, _select(e_ok, s, _clamp01(-c * inv_a)), 0)
    t = _select(e_ok, _select(a_ok, t, _clamp01(f * inv_e)), 0)
    return s, t


def _select(cond, a, b):
    """``if_else`` that folds a condition known in Python (a bool) at build time."""
    if isinstance(cond, bool):
        return a if cond else b
    return ca.if_else(cond, a, b)


def capsule_distance_function() -> ca.Function:
    """``capsule_distance(a1, b1, r1, a2, b2, r2) -> d``: signed distance of two capsules [m].

    ``d`` is the segment-to-segment distance minus both radii: positive when
    apart, zero when touching, negative when penetrating (then ``-d`` is the
    penetration depth along the segments' closest-point line).
    """
    a1, b1, a2, b2 = (ca.SX.sym(n, 3) for n in ("a1", "b1", "a2", "b2"))
    r1, r2 = ca.SX.sym("r1"), ca.SX.sym("r2")
    s, t = segment_closest_parameters(a1, b1, a2, b2)
    gap = (a1 + s * (b1 - a1)) - (a2 + t * (b2 - a2))
    d = ca.sqrt(ca.dot(gap, gap) + _NORM_EPS) - r1 - r2
    return ca.Function(
        "capsule_distance",
        [a1, b1, r1, a2, b2, r2],
        [d],
        ["a1", "b1", "r1", "a2", "b2", "r2"],
        ["d"],
    )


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

    def _joint_pose(self, jid: int):
        """(R, p) of joint frame ``jid`` in the world, as SX (cached)."""
        if jid in self._joint_cache:
            return self._joint_cache[jid]
        model = self.robot.pin_model
        R_par, p_par = self._joint_pose(model.parents[jid])
        k = self._arm_of_joint.get(jid)
        if k is None:
            # Not an arm joint: held at q_reference, so its motion is a constant.
            M = self._data.liMi[jid]
            R, p = _compose(R_par, p_par, ca.DM(_snap(M.rotation)), ca.DM(_snap(M.translation)))
        else:
            place = model.jointPlacements[jid]
            R, p = _compose(R_par, p_par, ca.DM(_snap(place.rotation)), ca.DM(_snap(place.translation)))
            kind = self.robot.joint_kinds[k]
            if kind.kind == "revolute":
                R = ca.mtimes(R, _axis_rotation(kind.axis, self.q[k]))
            else:
                p = p + ca.mtimes(R, ca.DM(kind.axis)) * self.q[k]
        self._joint_cache[jid] = (R, p)
        return R, p

    def frame_pose_expr(self, frame: str):
        """World position ``p`` (3x1) and rotation ``R`` (3x3) of ``frame`` as SX in :attr:`q`."""
        f = self.robot.pin_model.frames[self.robot.frame_id(frame)]
        R_j, p_j = self._joint_pose(f.parentJoint)
        R, p = _compose(R_j, p_j, ca.DM(_snap(f.placement.rotation)), ca.DM(_snap(f.placement.translation)))
        return p, R

    def frame_jacobian_expr(self, frame: str, joints: tuple[str, ...] | None = None):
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
                raise LacError(f"unknown arm joint '{jn}'; valid arm joints are: {', '.join(robot.joint_names)}")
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

    def fk(self, frame: str) -> ca.Function:
        """``fk_<frame>: q -> (p, R)``, the world pose of ``frame``.

        Raises:
            LacError: for an unknown frame, listing the valid names.
        """
        if frame not in self._fk:
            p, R = self.frame_pose_expr(frame)
            self._fk[frame] = ca.Function(f"fk_{_c_name(frame)}", [self.q], [p, R], ["q"], ["p", "R"])
        return self._fk[frame]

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


def rnea_expr(robot: RobotModel, q, dq, ddq=None, gravity: bool = True):
    """Joint torques of the arm joints by the recursive Newton-Euler algorithm, as SX.

    Over Pinocchio's whole tree: ``tau = M(q) ddq + C(q, dq) dq + g(q)`` without the
    armature term (``ddq = None``: zero acceleration). Joints that belong to no arm
    are held at ``q_reference`` at rest; their bodies still load the arm joints.
    Spatial quantities are in each joint's frame, linear part first.
    """
    model = robot.pin_model
    data = model.createData()
    pin.forwardKinematics(model, data, robot.q_reference)
    arm_of = {jid: k for k, jid in enumerate(robot.joint_ids)}
    n = model.njoints
    # Forward pass: velocity v, angular velocity w, spatial acceleration (a, al) of every joint frame.
    v, w, a, al = [None] * n, [None] * n, [None] * n, [None] * n
    v[0], w[0] = ca.SX.zeros(3, 1), ca.SX.zeros(3, 1)
    a[0] = ca.DM(-np.asarray(model.gravity.linear)) if gravity else ca.SX.zeros(3, 1)
    al[0] = ca.SX.zeros(3, 1)
    place: list = [None] * n
    for j in range(1, n):
        par = model.parents[j]
        k = arm_of.get(j)
        if k is None:
            M = data.liMi[j]
            R, p = ca.DM(_snap(M.rotation)), ca.DM(_snap(M.translation))
        else:
            M = model.jointPlacements[j]
            R, p = ca.DM(_snap(M.rotation)), ca.DM(_snap(M.translation))
            kind = robot.joint_kinds[k]
            if kind.kind == "revolute":
                R = ca.mtimes(R, _axis_rotation(kind.axis, q[k]))
            else:
                p = p + ca.mtimes(R, ca.DM(kind.axis)) * q[k]
        place[j] = (R, p)
        Rt = R.T
        w_j = ca.mtimes(Rt, w[par])
        v_j = ca.mtimes(Rt, v[par] + ca.cross(w[par], p))
        al_j = ca.mtimes(Rt, al[par])
        a_j = ca.mtimes(Rt, a[par] + ca.cross(al[par], p))
        if k is not None:
            s = ca.DM(robot.joint_kinds[k].axis)
            acc = 0 if ddq is None else s * ddq[k]
            if robot.joint_kinds[k].kind == "revolute":
                w_j = w_j + s * dq[k]
                # (v, w) x (0, s dq) = (v x s dq, w x s dq)
                a_j = a_j + ca.cross(v_j, s * dq[k])
                al_j = al_j + ca.cross(w_j, s * dq[k]) + acc
            else:
                v_j = v_j + s * dq[k]
                a_j = a_j + ca.cross(w_j, s * dq[k]) + acc
        v[j], w[j], a[j], al[j] = v_j, w_j, a_j, al_j
    # Body forces f = I a + v x* (I v), then the backward pass.
    f_lin, f_ang = [None] * n, [None] * n
    for j in range(1, n):
        inert = model.inertias[j]
        m, c, Ic = float(inert.mass), ca.DM(inert.lever), ca.DM(np.asarray(inert.inertia))

        def times_inertia(lin, ang, m=m, c=c, Ic=Ic):
            h = m * (lin - ca.cross(c, ang))
            return h, ca.mtimes(Ic, ang) + ca.cross(c, h)

        ha, hal = times_inertia(a[j], al[j])
        hv, hw = times_inertia(v[j], w[j])
        f_lin[j] = ha + ca.cross(w[j], hv)
        f_ang[j] = hal + ca.cross(w[j], hw) + ca.cross(v[j], hv)
    tau = [None] * robot.nq
    for j in range(n - 1, 0, -1):
        k = arm_of.get(j)
        if k is not None:
            s = ca.DM(robot.joint_kinds[k].axis)
            tau[k] = ca.dot(s, f_ang[j] if robot.joint_kinds[k].kind == "revolute" else f_lin[j])
        par = model.parents[j]
        if par > 0:
            R, p = place[j]
            fl = ca.mtimes(R, f_lin[j])
            f_lin[par] = f_lin[par] + fl
            f_ang[par] = f_ang[par] + ca.mtimes(R, f_ang[j]) + ca.cross(p, fl)
    return ca.vertcat(*tau)


def nonlinear_effects_function(robot: RobotModel) -> ca.Function:
    """``nonlinear_effects: (q, dq) -> tau``: gravity, Coriolis and centrifugal torques of the arm joints.

    The same as the arm rows of ``pinocchio.nonLinearEffects`` (:func:`rnea_expr` at zero acceleration).
    """
    q, dq = ca.SX.sym("q", robot.nq), ca.SX.sym("dq", robot.nq)
    return ca.Function("nonlinear_effects", [q, dq], [rnea_expr(robot, q, dq)], ["q", "dq"], ["tau"])


def mass_matrix_function(robot: RobotModel) -> ca.Function:
    """``mass_matrix: q -> M``: the arm joints' joint-space inertia, armature included (``pinocchio.crba``)."""
    q, ddq = ca.SX.sym("q", robot.nq), ca.SX.sym("ddq", robot.nq)
    tau = rnea_expr(robot, q, ca.SX.zeros(robot.nq), ddq, gravity=False)
    armature = np.asarray(robot.pin_model.armature)[robot.v_index]
    M = ca.jacobian(tau, ddq) + ca.diag(ca.DM(armature))
    return ca.Function("mass_matrix", [q], [M], ["q"], ["M"])
