"""The four optional terms of the control law: velocity feedforward, bias and damping
compensation, and the target-acceleration feed-forward.

References: Pinocchio's classical frame acceleration and a finite difference for Jdot dq;
Pinocchio's forward dynamics (ABA) for the flange acceleration the torques cause; the SX law
against the numeric controller for every switch combination.
"""

from __future__ import annotations

import itertools

import numpy as np
import pinocchio as pin
import pytest
from conftest import HOME, mirrored

from lac_casadi import LacError
from lac_casadi.control.impedance import ControllerGains, ImpedanceController, controller_function
from lac_casadi.symbolic.control_law import flange_bias_function
from lac_casadi.symbolic.kinematics import SymbolicModel

# (feedforward, bias_compensation, damping_compensation, acceleration_feedforward)
SWITCHES = list(itertools.product([0.0, 1.0], repeat=4))
WEIGHTS_OFF = {
    "feedforward": 0.0,
    "bias_compensation": 0.0,
    "damping_compensation": 0.0,
    "acceleration_feedforward": 0.0,
}


def _gains(**fields: float | str) -> ControllerGains:
    """ControllerGains with the four weights at 0 unless given (the defaults turn three of them on)."""
    return ControllerGains(**{**WEIGHTS_OFF, **fields})


def _target(P, R):
    return np.concatenate([np.concatenate([P[a], R[a].T.ravel()]) for a in range(len(P))])


def _jacobian(robot, ctrl, q, arm):
    """Pinocchio's world-aligned flange Jacobian of ``arm`` (6 x n) at q."""
    pin.computeJointJacobians(ctrl.model, ctrl.data, robot.full_q(q))
    J = pin.getFrameJacobian(ctrl.model, ctrl.data, robot.frame_id(arm.flange_frame), pin.LOCAL_WORLD_ALIGNED)
    return J[:, robot.v_index[robot.arm_slice(arm.name)]]


def _state(robot, rng):
    return robot.random_q(rng, margin=0.2), rng.normal(scale=1.5, size=robot.nq)


def _limit_rounding(gains, dq):
    """[N*m]: how far the two laws' joint-limit damping 2 sqrt(K_adapt) dq (eq. 13) may differ.

    Where both tanh of eq. 11 saturate, K_adapt = |K_m (tanh + tanh)| is a cancellation: a few
    rounding errors, K_m * 8 eps, in one law and exactly 0 in the other, and sqrt turns that
    into 2 sqrt(8 eps K_m) |dq|, about 5e-7 |dq| for K_m = 40.
    """
    return 2 * np.sqrt(8 * np.finfo(float).eps * gains.k_limit) * np.abs(dq).max()


def test_jdot_dq_matches_pinocchio_and_a_finite_difference(robot, rng):
    """SX Jdot dq = Pinocchio's classical acceleration at ddq = 0 = d/dh J(q + h dq) dq, for random states."""
    ctrl = ImpedanceController(robot)
    bias = flange_bias_function(robot)
    jac = SymbolicModel(robot).jacobian
    h = 1e-5  # [s]: central difference, truncation ~h^2 |dq|^3, rounding ~1e-16 |J dq| / h
    for _ in range(8):
        q, dq = _state(robot, rng)
        sx = np.asarray(bias(q, dq)).reshape(len(robot.arms), 6)
        ref = ctrl.flange_bias(q, dq)
        for a, arm in enumerate(robot.arms):
            sl = robot.arm_slice(arm.name)
            Jf = jac(arm.name)
            fd = (np.asarray(Jf(q + h * dq)) @ dq[sl] - np.asarray(Jf(q - h * dq)) @ dq[sl]) / (2 * h)
            scale = max(1.0, np.abs(ref[a]).max())
            assert np.allclose(sx[a], ref[a], rtol=0, atol=1e-12 * scale)
            assert np.allclose(fd, ref[a], rtol=0, atol=1e-7 * scale)
        assert np.abs(ref).max() > 0.1  # [m/s^2]: the states move fast enough for the check to mean something


@pytest.mark.parametrize("projector", ["kinematic", "dynamic"])
def test_sx_law_matches_numeric_for_every_switch(robot, rng, projector):
    f = controller_function(robot, projector)
    for ff, bias, damp, acc in SWITCHES:
        gains = ControllerGains(
            projector=projector, feedforward=ff, bias_compensation=bias, damping_compensation=damp,
            acceleration_feedforward=acc, limit_margin=0.3,
        )  # fmt: skip
        ctrl = ImpedanceController(robot, gains)
        for _ in range(3):
            q, dq = _state(robot, rng)
            qd, dq_d = robot.random_q(rng), rng.normal(size=robot.nq)
            P, R = ctrl.flange_poses(robot.random_q(rng))
            v, a_d = rng.normal(size=(2, 6)), rng.normal(scale=3.0, size=(2, 6))
            ref = ctrl.compute(q, dq, P, R, qd, v, dq_d=dq_d, target_a=a_d)
            tau, tau_null = (np.asarray(o).ravel() for o in f(q, dq, qd, dq_d, _target(P, R), v.ravel(), a_d.ravel(),
                                                               ctrl.gain_vector())[:2])  # fmt: skip
            tau = np.clip(tau, -robot.effort_limit, robot.effort_limit)
            lim = _limit_rounding(gains, dq)
            assert np.allclose(tau, ref.tau, rtol=0, atol=1e-10 * np.abs(ref.tau).max() + lim), (ff, bias, damp, acc)
            assert np.allclose(tau_null, ref.tau_null, rtol=0, atol=1e-10 * max(1, np.abs(ref.tau_null).max()) + lim)


@pytest.mark.parametrize("projector", ["kinematic", "dynamic"])
@pytest.mark.parametrize("bias", [0.0, 0.7])
def test_zero_weights_ignore_the_new_inputs_bit_for_bit(robot, rng, projector, bias):
    """With the weights at 0, dq_d and target_a change nothing, in either law, to the last bit (also a
    non-finite target_a, and with the bias term on)."""
    ctrl = ImpedanceController(robot, _gains(projector=projector, bias_compensation=bias))
    f = controller_function(robot, projector)
    q, dq = _state(robot, rng)
    qd, P, R = robot.random_q(rng), *ctrl.flange_poses(robot.random_q(rng))
    a = ctrl.compute(q, dq, P, R, qd)
    b = ctrl.compute(q, dq, P, R, qd, dq_d=rng.normal(size=robot.nq), target_a=rng.normal(size=(2, 6)))
    assert np.array_equal(a.tau, b.tau) and np.array_equal(a.tau_null, b.tau_null)
    args = (q, dq, qd)
    out0 = f(*args, np.zeros(robot.nq), _target(P, R), np.zeros(12), np.zeros(12), ctrl.gain_vector())
    for a_d in (rng.normal(scale=10.0, size=12), np.full(12, np.nan)):
        out1 = f(*args, rng.normal(size=robot.nq), _target(P, R), np.zeros(12), a_d, ctrl.gain_vector())
        assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(out0, out1))


def _flange_acceleration(robot, ctrl, q, dq, tau):
    """Per arm flange acceleration (6,) under torques tau, by Pinocchio's ABA with the model's damping."""
    model, data = ctrl.model, ctrl.data
    v = np.zeros(model.nv)
    v[robot.v_index] = dq
    tau_full = np.zeros(model.nv)
    tau_full[robot.v_index] = tau - robot.joint_damping * dq  # the simulated robot's viscous damping
    ddq = pin.aba(model, data, robot.full_q(q), v, tau_full)
    pin.forwardKinematics(model, data, robot.full_q(q), v, ddq)
    return np.array(
        [
            pin.getFrameClassicalAcceleration(
                model, data, robot.frame_id(a.flange_frame), pin.LOCAL_WORLD_ALIGNED
            ).vector
            for a in robot.arms
        ]
    )


def test_compensated_dynamic_law_keeps_nullspace_motion_off_the_flanges(robot, rng):
    """At zero task error, the dynamic projector with bias and damping compensation (lambda = 0) leaves the
    flanges unaccelerated whatever the nullspace torque and the joint velocities; without the bias term
    the flange accelerates by Jdot dq."""
    on = _gains(projector="dynamic", pinv_damping=0.0, bias_compensation=1.0, damping_compensation=1.0)
    off = _gains(projector="dynamic", pinv_damping=0.0, damping_compensation=1.0)
    for _ in range(5):
        # away from singularities, so that Lambda stays moderate and nothing clips
        q, dq = mirrored(HOME) + rng.normal(scale=0.3, size=robot.nq), rng.normal(scale=1.5, size=robot.nq)
        q_d = q + rng.normal(scale=0.5, size=robot.nq)  # a strong nullspace pull
        results = {}
        for name, gains in (("on", on), ("off", off)):
            ctrl = ImpedanceController(robot, gains)
            P, R = ctrl.flange_poses(q)
            twists = np.array([_jacobian(robot, ctrl, q, a) @ dq[robot.arm_slice(a.name)] for a in robot.arms])
            out = ctrl.compute(q, dq, P, R, q_d, twists)  # e = 0 and de = 0: F is the bias term only
            assert not out.clipped
            results[name] = _flange_acceleration(robot, ctrl, q, dq, out.tau)
        bias = ImpedanceController(robot).flange_bias(q, dq)
        assert np.abs(results["on"]).max() < 1e-8 * max(1.0, np.abs(bias).max())
        assert np.allclose(results["off"], bias, rtol=0, atol=1e-8 * max(1.0, np.abs(bias).max()))


def test_acceleration_feedforward_makes_the_flanges_follow_the_target_acceleration(robot, rng):
    """At zero pose and twist error, the dynamic projector (lambda = 0) with bias and damping
    compensation and the acceleration feed-forward gives the flanges the target acceleration a_d,
    whatever the nullspace torque and the joint velocities: M ddq = J^T Lambda (a_d - Jdot dq) + P tau_null,
    so J ddq + Jdot dq = a_d (J M^-1 P = 0). Without the feed-forward the flange does not accelerate."""
    on = _gains(
        projector="dynamic", pinv_damping=0.0, bias_compensation=1.0, damping_compensation=1.0,
        acceleration_feedforward=1.0,
    )  # fmt: skip
    off = _gains(projector="dynamic", pinv_damping=0.0, bias_compensation=1.0, damping_compensation=1.0)
    for _ in range(5):
        # away from singularities, so that Lambda stays moderate and nothing clips
        q, dq = mirrored(HOME) + rng.normal(scale=0.3, size=robot.nq), rng.normal(scale=1.5, size=robot.nq)
        q_d = q + rng.normal(scale=0.5, size=robot.nq)  # a strong nullspace pull
        a_d = rng.normal(scale=2.0, size=(len(robot.arms), 6))  # [m/s^2, rad/s^2]
        scale = max(1.0, np.abs(a_d).max())
        for gains, expected in ((on, a_d), (off, np.zeros_like(a_d))):
            ctrl = ImpedanceController(robot, gains)
            P, R = ctrl.flange_poses(q)
            twists = np.array([_jacobian(robot, ctrl, q, a) @ dq[robot.arm_slice(a.name)] for a in robot.arms])
            out = ctrl.compute(q, dq, P, R, q_d, twists, target_a=a_d)  # e = 0 and de = 0
            assert not out.clipped
            accel = _flange_acceleration(robot, ctrl, q, dq, out.tau)
            assert np.allclose(accel, expected, rtol=0, atol=1e-8 * scale)


def test_damping_compensation_cancels_the_model_damping(robot, rng):
    q, dq = _state(robot, rng)
    P, R = ImpedanceController(robot).flange_poses(q)
    base = ImpedanceController(robot, _gains(k_pos=0, k_rot=0, d_pos=0, d_rot=0))
    comp = ImpedanceController(robot, _gains(k_pos=0, k_rot=0, d_pos=0, d_rot=0, damping_compensation=1))
    tau0 = base.compute(q, dq, P, R, q, use_nullspace=False).tau
    tau1 = comp.compute(q, dq, P, R, q, use_nullspace=False).tau
    assert np.allclose(tau1 - tau0, robot.joint_damping * dq, rtol=1e-12, atol=1e-12)
    assert np.abs(robot.joint_damping).min() > 0


def test_feedforward_adds_the_projected_velocity_term(robot, rng):
    """tau(c_ff = 1) - tau(c_ff = 0) = P D_null dq_d; with q_d = q and dq = 0 a pure feedforward drive."""
    q = mirrored(HOME)
    dq, dq_d = np.zeros(robot.nq), rng.normal(size=robot.nq)
    gains = _gains(projector="kinematic", k_limit=0.0, pinv_damping=0.0)  # undamped: P is exactly I - J^+ J
    base = ImpedanceController(robot, gains)
    ff = ImpedanceController(robot, _gains(projector="kinematic", k_limit=0.0, pinv_damping=0.0, feedforward=1.0))
    P, R = base.flange_poses(q)
    diff = ff.compute(q, dq, P, R, q, dq_d=dq_d).tau_null - base.compute(q, dq, P, R, q, dq_d=dq_d).tau_null
    d_null = gains.damping()[2]
    for arm in robot.arms:
        sl = robot.arm_slice(arm.name)
        J = _jacobian(robot, base, q, arm)
        proj = np.eye(J.shape[1]) - np.linalg.pinv(J, rcond=0) @ J  # the kinematic projector by SVD
        assert np.allclose(diff[sl], proj @ (d_null * dq_d[sl]), rtol=0, atol=1e-10 * np.abs(diff).max())
        assert np.abs(J @ diff[sl]).max() < 1e-10 * np.abs(diff).max()  # it does not push the flange


def test_weight_validation():
    for name in (
        "feedforward",
        "bias_compensation",
        "damping_compensation",
        "acceleration_feedforward",
        "singular_mu",
        "singular_damping",
    ):
        with pytest.raises(LacError, match=name):
            ControllerGains(**{name: float("nan")})
        with pytest.raises(LacError, match=name):
            ControllerGains(**{name: -1.0})


def _near_singular_state(robot, rng):
    """Both elbows almost straight (joint 4 within 3 deg of 0) with joint 2 bent: mu_est well below 0.02."""
    q = mirrored(HOME).copy()
    for arm in robot.arms:
        sl = robot.arm_slice(arm.name)
        q[sl.start + 1], q[sl.start + 3] = 0.6, rng.uniform(-0.05, 0.05)
        q[sl.start + 5] = rng.uniform(-0.05, 0.05)  # the wrist straight as well
    return q, rng.normal(scale=1.0, size=robot.nq)


def _mu_estimate(J):
    JJ = J @ J.T
    return 1.0 / np.sqrt(np.trace(JJ) * np.trace(np.linalg.inv(JJ + 0.02**2 * np.eye(6))))


def test_singular_damping_bounds_the_feedforward_terms_and_matches_the_sx_law(robot, rng):
    """Near a singularity the damped Lambda_s keeps the bias torque J^T Lambda_s (Jdot dq) bounded where
    the undamped Lambda amplifies it, the SX law (the compiled loop's) agrees with the numeric one there,
    and away from singularities the damping changes nothing, bit for bit."""
    laws = {
        "damped": ControllerGains(limit_margin=0.3),
        "undamped": ControllerGains(limit_margin=0.3, singular_mu=0.0),
        "no bias": ControllerGains(limit_margin=0.3, bias_compensation=0.0),
    }
    f = controller_function(robot, "dynamic")
    for _ in range(3):
        q, dq = _near_singular_state(robot, rng)
        ctrl = ImpedanceController(robot, laws["damped"])
        for arm in robot.arms:
            assert _mu_estimate(_jacobian(robot, ctrl, q, arm)) < 0.5 * laws["damped"].singular_mu
        P, R = ctrl.flange_poses(q)
        twists = np.array([_jacobian(robot, ctrl, q, a) @ dq[robot.arm_slice(a.name)] for a in robot.arms])
        args = (q, dq, q, np.zeros(robot.nq), _target(P, R), twists.ravel(), np.zeros(12))  # e = de = 0, q_d = q
        tau = {
            k: np.asarray(f(*args, ImpedanceController(robot, g).gain_vector())[0]).ravel() for k, g in laws.items()
        }  # fmt: skip (unclipped)
        bias_damped, bias_undamped = tau["damped"] - tau["no bias"], tau["undamped"] - tau["no bias"]
        largest = (np.abs(bias_undamped).max(), np.abs(bias_damped).max())
        assert largest[0] > 2 * largest[1], largest
        ref = ctrl.compute(q, dq, P, R, q, twists)
        sx = np.clip(tau["damped"], -robot.effort_limit, robot.effort_limit)
        lim = _limit_rounding(laws["damped"], dq)
        assert np.allclose(sx, ref.tau, rtol=0, atol=1e-9 * np.abs(ref.tau).max() + lim)
    q, dq = mirrored(HOME), rng.normal(size=robot.nq)
    ctrl = ImpedanceController(robot, laws["damped"])
    assert all(_mu_estimate(_jacobian(robot, ctrl, q, arm)) > laws["damped"].singular_mu for arm in robot.arms)
    P, R = ctrl.flange_poses(q)
    a_d = rng.normal(size=(2, 6))
    a = ctrl.compute(q, dq, P, R, q, target_a=a_d)
    b = ImpedanceController(robot, laws["undamped"]).compute(q, dq, P, R, q, target_a=a_d)
    assert np.array_equal(a.tau, b.tau)
