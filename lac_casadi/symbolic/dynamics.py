"""Rigid-body dynamics of a :class:`~lac_casadi.robots.model.RobotModel` in CasADi SX.

The recursive Newton-Euler algorithm over Pinocchio's model tree, written in
SX (the PyPI ``pin`` wheel has no ``pinocchio.casadi``), and the two named
functions built on it:

* ``nonlinear_effects``: ``(q, dq) -> tau``, gravity, Coriolis and centrifugal torques.
* ``mass_matrix``: ``q -> M``, the joint-space inertia, armature included.

Both are tested against Pinocchio (``nonLinearEffects``, ``crba``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin

from ..robots.model import RobotModel
from .linalg import joint_motion, snap
from .threads import casadi_locked

__all__ = ["mass_matrix_function", "nonlinear_effects_function", "rnea_expr"]


def rnea_expr(robot: RobotModel, q: ca.SX, dq: ca.SX, ddq: ca.SX | None = None, gravity: bool = True) -> ca.SX:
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
        # a joint of no arm is held at q_reference: its whole placement is a constant
        M = data.liMi[j] if k is None else model.jointPlacements[j]
        R, p = ca.DM(snap(M.rotation)), ca.DM(snap(M.translation))
        if k is not None:
            R, p = joint_motion(R, p, robot.joint_kinds[k], q[k])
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


@casadi_locked
def nonlinear_effects_function(robot: RobotModel) -> ca.Function:
    """``nonlinear_effects: (q, dq) -> tau``: gravity, Coriolis and centrifugal torques of the arm joints.

    The same as the arm rows of ``pinocchio.nonLinearEffects`` (:func:`rnea_expr` at zero acceleration).
    """
    q, dq = ca.SX.sym("q", robot.nq), ca.SX.sym("dq", robot.nq)
    return ca.Function("nonlinear_effects", [q, dq], [rnea_expr(robot, q, dq)], ["q", "dq"], ["tau"])


@casadi_locked
def mass_matrix_function(robot: RobotModel) -> ca.Function:
    """``mass_matrix: q -> M``: the arm joints' joint-space inertia, armature included (``pinocchio.crba``)."""
    q, ddq = ca.SX.sym("q", robot.nq), ca.SX.sym("ddq", robot.nq)
    tau = rnea_expr(robot, q, ca.SX.zeros(robot.nq), ddq, gravity=False)
    armature = np.asarray(robot.pin_model.armature)[robot.v_index]
    M = ca.jacobian(tau, ddq) + ca.diag(ca.DM(armature))
    return ca.Function("mass_matrix", [q], [M], ["q"], ["M"])
