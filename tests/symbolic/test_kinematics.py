"""Symbolic FK and Jacobians against Pinocchio, finite differences and MuJoCo."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from conftest import mj_index

N_CONFIGS = 100


def _frames(robot):
    names = [f"{arm.name}_link_{i}" for arm in robot.arms for i in range(8)]
    return names + [arm.flange_frame for arm in robot.arms]


def test_fk_matches_pinocchio(robot, sym, rng):
    model, data = robot.pin_model, robot.pin_model.createData()
    frames = _frames(robot)
    fk = {f: sym.fk(f) for f in frames}
    worst = 0.0
    for _ in range(N_CONFIGS):
        q = robot.random_q(rng)
        pin.framesForwardKinematics(model, data, robot.full_q(q))
        for f in frames:
            p, R = fk[f](q)
            ref = data.oMf[robot.frame_id(f)]
            worst = max(worst, np.abs(np.asarray(p).ravel() - ref.translation).max())
            worst = max(worst, np.abs(np.asarray(R) - ref.rotation).max())
    print(f"FK worst error over {N_CONFIGS} configs x {len(frames)} frames: {worst:.2e}")
    assert worst < 1e-10


def test_jacobian_matches_pinocchio_and_finite_differences(robot, sym, rng):
    model, data = robot.pin_model, robot.pin_model.createData()
    worst_pin, worst_fd = 0.0, 0.0
    h = 1e-6
    for _ in range(N_CONFIGS):
        q = robot.random_q(rng)
        for arm in robot.arms:
            sl = robot.arm_slice(arm.name)
            J = np.asarray(sym.jacobian(arm.name)(q))
            assert J.shape == (6, len(arm.joints))
            fid = robot.frame_id(arm.flange_frame)
            ref = pin.computeFrameJacobian(model, data, robot.full_q(q), fid, pin.LOCAL_WORLD_ALIGNED)
            worst_pin = max(worst_pin, np.abs(J - ref[:, robot.v_index[sl]]).max())

            # Finite differences: the linear part is dp/dq; the angular part is
            # the axial vector of dR/dq R^T.
            fk = sym.fk(arm.flange_frame)
            J_fd = np.zeros_like(J)
            for c, k in enumerate(range(sl.start, sl.stop)):
                dq = np.zeros(robot.nq)
                dq[k] = h
                p1, R1 = (np.asarray(x) for x in fk(q + dq))
                p0, R0 = (np.asarray(x) for x in fk(q - dq))
                _, R = (np.asarray(x) for x in fk(q))
                J_fd[:3, c] = (p1 - p0).ravel() / (2 * h)
                W = (R1 - R0) / (2 * h) @ R.T
                J_fd[3:, c] = [W[2, 1], W[0, 2], W[1, 0]]
            worst_fd = max(worst_fd, np.abs(J - J_fd).max())
    print(f"Jacobian worst error: vs Pinocchio {worst_pin:.2e}, vs central FD {worst_fd:.2e}")
    assert worst_pin < 1e-10
    assert worst_fd < 1e-6


def test_jacobian_of_one_arm_ignores_the_other(robot, sym, rng):
    """Moving the right arm must not change the left flange pose (no cross-coupling)."""
    q = robot.random_q(rng)
    q2 = q.copy()
    q2[robot.arm_slice("right")] = robot.random_q(rng)[robot.arm_slice("right")]
    p_a, R_a = (np.asarray(m) for m in sym.flange_pose("left")(q))
    p_b, R_b = (np.asarray(m) for m in sym.flange_pose("left")(q2))
    assert np.allclose(p_a, p_b, atol=1e-14) and np.allclose(R_a, R_b, atol=1e-14)
    assert not np.allclose(np.asarray(sym.flange_pose("right")(q)[0]), np.asarray(sym.flange_pose("right")(q2)[0]))


def test_mujoco_body_poses_match_pinocchio(robot, mj_model, rng):
    model, data = robot.pin_model, robot.pin_model.createData()
    mj_data = mujoco.MjData(mj_model)
    qadr, _ = mj_index(mj_model, robot)
    worst = 0.0
    frames = _frames(robot)
    for _ in range(N_CONFIGS):
        q = robot.random_q(rng)
        mj_data.qpos[qadr] = q
        mujoco.mj_kinematics(mj_model, mj_data)
        pin.framesForwardKinematics(model, data, robot.full_q(q))
        for f in frames:
            b = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, f)
            assert b >= 0, f"body {f} missing from the MJCF"
            ref = data.oMf[robot.frame_id(f)]
            worst = max(worst, np.abs(mj_data.xpos[b] - ref.translation).max())
            worst = max(worst, np.abs(mj_data.xmat[b].reshape(3, 3) - ref.rotation).max())
    print(f"MuJoCo vs Pinocchio body pose worst error: {worst:.2e}")
    assert worst < 1e-9


def test_mujoco_mass_matrix_matches_pinocchio(robot, mj_model, rng):
    model, data = robot.pin_model, robot.pin_model.createData()
    mj_data = mujoco.MjData(mj_model)
    qadr, dadr = mj_index(mj_model, robot)
    M_full = np.zeros((mj_model.nv, mj_model.nv))
    worst = 0.0
    for _ in range(50):
        q = robot.random_q(rng)
        mj_data.qpos[qadr] = q
        mujoco.mj_forward(mj_model, mj_data)
        mujoco.mj_fullM(mj_model, mj_data, M_full)
        M_mj = M_full[np.ix_(dadr, dadr)]
        M_pin = pin.crba(model, data, robot.full_q(q))
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        M_pin = M_pin[np.ix_(robot.v_index, robot.v_index)]
        worst = max(worst, np.abs(M_mj - M_pin).max() / np.abs(M_pin).max())
    print(f"mass matrix worst relative error: {worst:.2e}")
    assert worst < 1e-6


def test_mass_matrix_includes_armature(robot):
    """The controller model carries the MJCF's armature; without it the matrices would differ."""
    arm = np.asarray(robot.pin_model.armature)[robot.v_index]
    assert np.all(arm > 0)
    assert arm[0] == pytest.approx(0.3) and arm[6] == pytest.approx(0.05)
