"""The impedance controller against the simulated robot: gravity compensation, compliance, joint-limit torques."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from conftest import HOME, mirrored, mj_index

from lac_casadi import LacError
from lac_casadi.control.impedance import ControllerGains, ImpedanceController


@pytest.fixture
def sim(robot, mj_model):
    data = mujoco.MjData(mj_model)
    qa, va = mj_index(mj_model, robot)
    act = np.array([mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in robot.joint_names])
    return mj_model, data, qa, va, act


def _run(robot, sim, q0, steps, **kw):
    m, d, qa, va, act = sim
    force = kw.pop("force", None)
    ctrl = ImpedanceController(robot)
    mujoco.mj_resetData(m, d)
    d.qpos[qa] = q0
    mujoco.mj_forward(m, d)
    p0, R0 = ctrl.flange_poses(q0)
    drift = 0.0
    flange = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.arms[0].flange_frame)
    for k in range(steps):
        out = ctrl.compute(d.qpos[qa].copy(), d.qvel[va].copy(), p0, R0, q0, **kw)
        d.ctrl[act] = out.tau
        d.xfrc_applied[:] = 0
        if force is not None and k >= force[0]:
            d.xfrc_applied[flange, :3] = force[1]
        mujoco.mj_step(m, d)
        drift = max(drift, np.abs(ctrl.flange_poses(d.qpos[qa])[0] - p0).max())
    return ctrl.flange_poses(d.qpos[qa])[0] - p0, drift


def test_gravity_compensation_alone_holds_the_arms(robot, sim):
    """The controller's Pinocchio model is the simulated robot: g(q) alone holds still within 1 mm over 2 s."""
    _, drift = _run(robot, sim, mirrored(HOME), 2000, gravity_only=True)
    print(f"gravity compensation: max flange drift over 2 s {drift:.2e} m")
    assert drift < 1e-3


def test_compliance_is_unaffected_by_the_nullspace(robot, sim):
    """20 N on the left flange for 2 s: displacement equals F/K_p, with or without nullspace torques."""
    force = (500, np.array([0.0, 0.0, -20.0]))
    with_ns, _ = _run(robot, sim, mirrored(HOME), 2500, force=force)
    without, _ = _run(robot, sim, mirrored(HOME), 2500, force=force, use_nullspace=False)
    expected = 20.0 / ControllerGains().k_pos
    print(
        f"steady displacement: with nullspace {with_ns[0, 2]:.5f} m, without {without[0, 2]:.5f} m, F/K {expected:.5f}"
    )
    assert abs(with_ns[0, 2] - without[0, 2]) <= 0.05 * abs(without[0, 2])
    assert abs(-with_ns[0, 2] - expected) <= 0.10 * expected


def test_adaptive_limit_torque(robot):
    ctrl = ImpedanceController(robot)
    lo, hi = robot.lower, robot.upper
    mid = 0.5 * (lo + hi)
    zero = np.zeros(robot.nq)
    assert np.abs(ctrl.limit_torque(mid, zero)).max() < 1e-6  # nothing in the middle
    near_hi = hi - 0.02
    near_lo = lo + 0.02
    assert np.all(ctrl.limit_torque(near_hi, zero) < -1.0)  # pushed down, away from the upper limit
    assert np.all(ctrl.limit_torque(near_lo, zero) > 1.0)
    g = ctrl.gains
    q = hi - 0.05
    k = abs(g.k_limit * (np.tanh(g.limit_steepness * (q - ctrl._c1)) + np.tanh(g.limit_steepness * (q - ctrl._c2))))
    dq = np.full(robot.nq, 0.1)
    assert np.allclose(ctrl.limit_torque(q, dq), -k * (q - mid) - 2 * np.sqrt(k) * dq)  # eq. 11-13


def test_torques_are_clipped_and_counted(robot):
    ctrl = ImpedanceController(robot, ControllerGains(k_pos=1e7))
    q0 = mirrored(HOME)
    p, R = ctrl.flange_poses(q0)
    out = ctrl.compute(q0, np.zeros(robot.nq), p + 0.5, R, q0)
    assert out.clipped and np.all(np.abs(out.tau) <= robot.effort_limit + 1e-12)


def test_gain_validation():
    with pytest.raises(LacError, match="k_null = -1"):
        ControllerGains(k_null=-1.0)
    with pytest.raises(LacError, match="projector"):
        ControllerGains(projector="operational")
