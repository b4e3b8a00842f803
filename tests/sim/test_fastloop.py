"""The compiled closed loop against its references.

The generated controller against :class:`ImpedanceController` (Pinocchio), the SX dynamics
against Pinocchio's RNEA and CRBA, vectorised trajectory sampling against the scalar one,
the compiled loop against the Python loop (also where the q_d rate limit works), and the
evaluate=False fast path of a solve against the full evaluation. The compiled loop's
threads and per-instance state are in test_loop_threads.py.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest
from conftest import HOME, NanAfter, mirrored
from test_runtime import RATE_KEYS, JumpPlanner, jump_goal

from lac_casadi.codegen import load_solver
from lac_casadi.control.impedance import ControllerGains, ImpedanceController, controller_function, log3_expr
from lac_casadi.nlp import LacProblem, ProblemConfig
from lac_casadi.sim.simulate import RunSettings, planner_problem, simulate
from lac_casadi.symbolic.kinematics import mass_matrix_function, nonlinear_effects_function
from lac_casadi.tasks.trajectory import PoseTrajectory, min_jerk


def test_sx_dynamics_match_pinocchio(robot, rng):
    nle, mass = nonlinear_effects_function(robot), mass_matrix_function(robot)
    model = robot.pin_model
    data = model.createData()
    for _ in range(5):
        q, dq = robot.random_q(rng), rng.normal(size=robot.nq)
        v = np.zeros(model.nv)
        v[robot.v_index] = dq
        ref = pin.nonLinearEffects(model, data, robot.full_q(q), v)[robot.v_index]
        assert np.allclose(np.asarray(nle(q, dq)).ravel(), ref, rtol=0, atol=1e-11)
        M = pin.crba(model, data, robot.full_q(q))
        M = (np.triu(M) + np.triu(M, 1).T)[np.ix_(robot.v_index, robot.v_index)]
        assert np.allclose(np.asarray(mass(q)), M, rtol=0, atol=1e-12)
    assert np.abs(np.asarray(model.armature)[robot.v_index]).max() > 0, "armature enters M (it is not zero here)"


@pytest.mark.parametrize("theta", [0.0, 1e-10, 1e-5, 0.4, 2.0, 2.9, np.pi - 1e-4, np.pi - 1e-8])
def test_log3_matches_pinocchio_from_zero_to_pi(theta, rng):
    R = ca.SX.sym("R", 3, 3)
    log3 = ca.Function("log3", [R], [log3_expr(R)])
    for _ in range(3):
        axis = rng.normal(size=3)
        Rn = pin.exp3(theta * axis / np.linalg.norm(axis))
        assert np.allclose(np.asarray(log3(Rn)).ravel(), pin.log3(Rn), rtol=0, atol=1e-7 if theta > 3 else 1e-12)


@pytest.mark.parametrize("projector", ["kinematic", "dynamic"])
def test_generated_controller_matches_the_python_controller(robot, rng, projector):
    # with the feed-forward of eq. 4 on, so that the dq_d input the loop passes is checked too
    gains = ControllerGains(projector=projector, k_limit=60.0, limit_margin=0.3, feedforward=1.0)
    ctrl = ImpedanceController(robot, gains)
    f = controller_function(robot, projector)
    for _ in range(6):
        q, dq, qd, dqd = robot.random_q(rng), rng.normal(size=robot.nq), robot.random_q(rng), rng.normal(size=robot.nq)
        P, R = ctrl.flange_poses(robot.random_q(rng))
        v = rng.normal(size=(2, 6))
        ref = ctrl.compute(q, dq, P, R, qd, v, dq_d=dqd)
        target = np.concatenate([np.concatenate([P[a], R[a].T.ravel()]) for a in range(2)])
        args = (q, dq, qd, dqd, target, v.ravel(), np.zeros(12), ctrl.gain_vector())
        tau, tau_null, pe, re, J = (np.asarray(o) for o in f(*args))
        scale = np.abs(ref.tau).max()
        assert np.allclose(np.clip(tau.ravel(), -ctrl._tau_max, ctrl._tau_max), ref.tau, rtol=0, atol=1e-11 * scale)
        assert np.allclose(tau_null.ravel(), ref.tau_null, rtol=0, atol=1e-11 * max(1, np.abs(ref.tau_null).max()))
        assert np.allclose(pe.ravel(), ref.position_error, atol=1e-14)
        assert np.allclose(re.ravel(), ref.orientation_error, atol=1e-12)
        pin.computeJointJacobians(ctrl.model, ctrl.data, robot.full_q(q))
        pin.updateFramePlacements(ctrl.model, ctrl.data)
        for arm in robot.arms:
            Jp = pin.getFrameJacobian(ctrl.model, ctrl.data, robot.frame_id(arm.flange_frame), pin.LOCAL_WORLD_ALIGNED)
            assert np.allclose(J[:, robot.arm_slice(arm.name)], Jp[:, robot.v_index[robot.arm_slice(arm.name)]])


@pytest.mark.parametrize("profile", ["linear", "min-jerk"])
def test_sample_many_matches_sample(robot, rng, profile):
    q0 = mirrored(HOME)
    P, R = ImpedanceController(robot).flange_poses(q0)
    quats = np.array(
        [[pin.Quaternion(pin.exp3(rng.normal(size=3)) @ Ra).coeffs()[[3, 0, 1, 2]] for Ra in R] for _ in range(4)]
    )
    traj = PoseTrajectory(
        [0.1, 0.5, 0.9, 1.4], [P + rng.normal(scale=0.05, size=P.shape) for _ in range(4)], quats, profile
    )
    ts = np.concatenate([[-1.0, 0.1, 0.5, 1.4, 2.0], rng.uniform(0, 1.5, size=200)])
    p, Rm, v = traj.sample_many(ts)
    for k, t in enumerate(ts):
        ps, Rs, vs = traj.sample(t)
        assert (
            np.allclose(p[k], ps, atol=1e-14)
            and np.allclose(Rm[k], Rs, atol=1e-14)
            and np.allclose(v[k], vs, atol=1e-13)
        )


@pytest.fixture(scope="module")
def reach(robot):
    q0 = mirrored(HOME)
    p0, R0 = ImpedanceController(robot).flange_poses(q0)
    return q0, min_jerk([0.02, 0.4], [p0, p0 + [0.0, 0.12, -0.05]], rotations=[R0, R0])


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("loop")


def _same_runs(a, b, tol):
    assert a.stopped_early == b.stopped_early and a.failures == b.failures
    assert a.loop == "python" and b.loop == "compiled"
    for k in ("t", "q", "q_d", "tau", "tau_null", "pos_err", "rot_err", "sample_t", "sample_min_distance", "sample_mu"):
        assert a.log[k].shape == b.log[k].shape, k
        scale = max(1.0, float(np.abs(a.log[k]).max())) if a.log[k].size else 1.0
        assert np.allclose(a.log[k], b.log[k], rtol=0, atol=tol * scale), k
    for k, v in a.metrics.items():
        if k in ("real_time_factor", "solve_ms_median", "solve_ms_p99"):
            continue
        assert b.metrics[k] == pytest.approx(v, rel=1e-7, abs=1e-9), k


@pytest.mark.parametrize("projector", ["kinematic", "dynamic"])
def test_compiled_loop_matches_the_python_loop_without_planner(robot, reach, cache, projector):
    q0, traj = reach
    gains = ControllerGains(projector=projector)
    runs = [
        simulate(
            robot,
            traj,
            q0,
            RunSettings(duration=0.5, mode="none", loop=loop, generated_dir=str(cache), log_every=3, distance_every=7),
            gains=gains,
        )  # fmt: skip
        for loop in ("python", "compiled")
    ]
    _same_runs(*runs, tol=1e-9)


def test_compiled_loop_matches_the_python_loop_with_the_gn_planner(robot, reach, cache):
    """The same plan at every update (the solver is deterministic) and the same steps in between."""
    q0, traj = reach
    problem = LacProblem(robot, ProblemConfig(horizon=10, dt=0.01))
    load_solver(problem, "gn", out=cache, log=False, progress=False)
    runs = [
        simulate(robot, traj, q0, RunSettings(duration=0.3, mode="horizon", loop=loop, generated_dir=str(cache)))
        for loop in ("python", "compiled")
    ]
    assert len(runs[1].log["solve_ms"]) == 30 and runs[1].metrics["failed_solves"] == 0
    _same_runs(*runs, tol=1e-8)


def test_compiled_loop_switches_realtime_plans_at_the_same_step(robot, reach, cache):
    """With realtime, a plan takes effect at the first step after its solve time: a chunk boundary."""
    q0, traj = reach
    runs = []
    for loop in ("python", "compiled"):
        settings = RunSettings(
            duration=0.1, mode="rti", loop=loop, realtime=True, use_generated=False, generated_dir=str(cache)
        )
        # every plan takes 3.5 ms of simulated time
        solver = _Delayed(planner_problem(robot, settings).solver("rti", "horizon"), 0.0035)
        runs.append(simulate(robot, traj, q0, settings, solver=solver))
    assert runs[1].loop == "compiled"
    switch = np.flatnonzero(np.abs(runs[1].log["q_d"] - q0).max(axis=1) > 1e-12)[0]
    assert runs[1].log["t"][switch] == pytest.approx(0.004)  # the first plan (from t = 0) is ready at 3.5 ms
    _same_runs(*runs, tol=1e-8)


class _Delayed:
    """A solver whose every plan takes ``delay`` [s] of simulated time (with realtime)."""

    def __init__(self, solver, delay: float):
        self.solver, self.delay, self.problem = solver, delay, solver.problem

    def solve(self, *args, **kwargs):
        import dataclasses

        return dataclasses.replace(self.solver.solve(*args, **kwargs), wall_time=self.delay)


def test_compiled_loop_rate_limits_realtime_plan_switches_like_the_python_loop(robot, reach, cache):
    """Plans within 0.3 of the speed limits, each applied 3.5 ms late: q_d jumps at the switches
    (the first plan's jump from rest is 0.4 of a horizon step in one control step), and both
    loops bridge the jumps at the same steps."""
    q0, traj = reach
    config = ProblemConfig(velocity_fraction=0.3)
    runs = []
    for loop in ("python", "compiled"):
        settings = RunSettings(duration=0.1, mode="rti", loop=loop, realtime=True, generated_dir=str(cache))
        solver = _Delayed(planner_problem(robot, settings, config).solver("rti", "horizon"), 0.0035)
        runs.append(simulate(robot, traj, q0, settings, problem_config=config, solver=solver))
    a, b = runs
    assert RATE_KEYS <= set(b.metrics) and b.metrics["qd_velocity_ratio_max"] > 0, "plans were applied"
    assert b.metrics["qd_rate_limited_steps"] > 0, "the plan switches make q_d jump here"
    assert a.metrics["qd_rate_limited_steps"] == b.metrics["qd_rate_limited_steps"]
    assert a.metrics["qd_velocity_ratio_max"] == b.metrics["qd_velocity_ratio_max"]
    max_step = robot.velocity_limit * 0.3 * 1e-3  # [rad per control step]
    for run in runs:
        assert np.all(np.abs(np.diff(np.vstack([q0, run.log["q_d"]]), axis=0)) <= max_step * (1 + 1e-9))
    _same_runs(a, b, tol=1e-8)


def test_compiled_loop_applies_the_python_loops_q_d_bit_for_bit(robot, reach, cache):
    """A planner stub whose plans do not depend on the state, so both loops see the same plans:
    the applied q_d (plan interpolation and rate limit) is then the same to the bit, also while
    the rate limit bridges a jump across several compiled stretches and a late plan switch."""
    q0, traj = reach
    fraction = 0.5
    goal = jump_goal(robot, q0, fraction)
    runs = [
        simulate(
            robot,
            traj,
            q0,
            RunSettings(duration=0.06, mode="horizon", loop=loop, realtime=True, generated_dir=str(cache)),
            problem_config=ProblemConfig(velocity_fraction=fraction),
            solver=JumpPlanner(goal, velocity_fraction=fraction, delay=0.0035),
        )  # fmt: skip
        for loop in ("python", "compiled")
    ]
    a, b = runs
    assert b.loop == "compiled" and b.metrics["qd_rate_limited_steps"] > 10  # longer than a stretch (10 steps)
    assert np.array_equal(a.log["q_d"], b.log["q_d"])
    for key in RATE_KEYS:
        assert a.metrics[key] == b.metrics[key], key
    _same_runs(a, b, tol=1e-8)


@pytest.mark.parametrize("blend", [False, True])
def test_compiled_loop_feeds_dq_d_like_the_python_loop(robot, reach, cache, blend):
    """dq_d, the finite difference of the applied q_d, with the feed-forward of eq. 4 on: plans
    independent of the state, applied late (realtime) and rate-limited, with and without the
    velocity-continuous switch. Both loops apply the same q_d and dq_d to the bit (the jump
    metric of dq_d included), and the compiled law gets dq_d: its torques follow the feed-forward."""
    q0, traj = reach
    fraction = 0.5
    goal = jump_goal(robot, q0, fraction)

    def run(loop, feedforward):
        settings = RunSettings(
            duration=0.06, mode="horizon", loop=loop, realtime=True, generated_dir=str(cache), blend_switches=blend
        )
        return simulate(
            robot, traj, q0, settings, problem_config=ProblemConfig(velocity_fraction=fraction),
            solver=JumpPlanner(goal, velocity_fraction=fraction, delay=0.0035),
            gains=ControllerGains(feedforward=feedforward),
        )  # fmt: skip

    a, b = run("python", 1.0), run("compiled", 1.0)
    assert b.loop == "compiled" and b.metrics["qd_velocity_jump_max"] > 0
    assert np.array_equal(a.log["q_d"], b.log["q_d"])
    for key in RATE_KEYS | {"qd_velocity_jump_max"}:
        assert a.metrics[key] == b.metrics[key], key
    _same_runs(a, b, tol=1e-8)
    without = run("compiled", 0.0)
    assert np.array_equal(without.log["tau"][0], b.log["tau"][0]), "dq_d is zero at the first step"
    assert np.abs(without.log["tau"] - b.log["tau"]).max() > 1e-2, "the compiled law follows dq_d"


@pytest.mark.parametrize("projector", ["kinematic", "dynamic"])
def test_compiled_loop_matches_the_python_loop_with_every_term_on(robot, reach, cache, projector):
    """All four optional terms on (dq_d feed-forward, bias and damping compensation, the target
    acceleration feed-forward), plans that move the nullspace while the targets accelerate: both
    loops agree, and the compiled law gets target_a (its torques follow the feed-forward)."""
    q0, traj = reach
    fraction = 0.5
    goal = jump_goal(robot, q0, fraction)
    on = {"feedforward": 1.0, "bias_compensation": 1.0, "damping_compensation": 1.0}

    def run(loop, acceleration):
        settings = RunSettings(duration=0.1, mode="horizon", loop=loop, realtime=True, generated_dir=str(cache))
        return simulate(
            robot, traj, q0, settings, problem_config=ProblemConfig(velocity_fraction=fraction),
            solver=JumpPlanner(goal, velocity_fraction=fraction, delay=0.0035),
            gains=ControllerGains(projector=projector, acceleration_feedforward=acceleration, **on),
        )  # fmt: skip

    a, b = run("python", 1.0), run("compiled", 1.0)
    assert b.loop == "compiled" and b.metrics["qd_rate_limited_steps"] > 0
    assert np.array_equal(a.log["q_d"], b.log["q_d"])
    _same_runs(a, b, tol=1e-8)
    without = run("compiled", 0.0)
    assert np.array_equal(without.log["tau"][0], b.log["tau"][0]), "the targets are at rest at the first step"
    assert np.abs(without.log["tau"] - b.log["tau"]).max() > 1.0, "the compiled law follows target_a"


def test_compiled_loop_steps_an_edited_scene_like_the_python_loop(robot, reach, cache):
    """A scene edit (half the timestep, no joint damping) reaches the compiled loop too: the
    control step is the edited one and the two loops still agree."""

    def edit(m):
        m.opt.timestep = 5e-4
        m.dof_damping[:] = 0.0

    q0, traj = reach
    runs = [
        simulate(
            robot,
            traj,
            q0,
            RunSettings(duration=0.05, mode="none", loop=loop, generated_dir=str(cache)),
            scene_edit=edit,
        )
        for loop in ("python", "compiled")
    ]
    assert len(runs[1].log["t"]) == 100 and runs[1].log["t"][1] == 5e-4
    _same_runs(*runs, tol=1e-9)


def test_compiled_loop_stops_on_non_finite_torques_like_the_python_loop(robot, reach, cache):
    q0, traj = reach

    runs = [
        simulate(robot, NanAfter(traj), q0, RunSettings(duration=0.5, mode="none", loop=loop, generated_dir=str(cache)))
        for loop in ("python", "compiled")
    ]
    assert "non-finite torques at t = 0.200" in runs[1].stopped_early and len(runs[1].log["t"]) == 200
    _same_runs(*runs, tol=1e-9)


def test_loop_setting_is_checked():
    from lac_casadi import LacError

    with pytest.raises(LacError, match="RunSettings.loop = 'c'; use one of: auto, compiled, python"):
        RunSettings(loop="c")


def test_solve_without_evaluation_gives_the_same_plan(robot, problem, cache, rng):
    # two instances with the same history: a solve's QPs start from the previous solve's active set,
    # so a second solve of the same request on one instance may differ in the last bits
    solver = load_solver(problem, "gn", out=cache, log=False, progress=False)
    twin = load_solver(problem, "gn", out=cache, log=False, progress=False)
    q0 = mirrored(HOME)
    P, R = ImpedanceController(robot).flange_poses(q0)
    far = P + np.array([[0.0, 0.0, 0.5], [0.0, 0.0, 0.0]])  # the left target out of reach: best effort
    for target in (P + rng.normal(scale=0.02, size=P.shape), far):
        req = problem.request(q0, q0, target, R)
        full, fast = solver.solve(req), twin.solve(req, evaluate=False)
        assert np.array_equal(full.q_traj, fast.q_traj)
        assert (full.success, full.best_effort, full.status) == (fast.success, fast.best_effort, fast.status)
        assert fast.metrics is None and np.isnan(fast.cost)
        assert np.allclose(solver._backend.position_errors(full.q_traj), full.metrics.position_error, atol=1e-12)
        assert np.allclose(problem.position_errors(full.q_traj, req.target_p), full.metrics.position_error, atol=1e-12)
    assert fast.best_effort


def test_simulate_takes_a_solver_of_the_runs_horizon(robot, reach):
    from lac_casadi import LacError

    q0, traj = reach
    wrong = LacProblem(robot, ProblemConfig(horizon=4, dt=0.01)).solver("rti")
    with pytest.raises(LacError, match=r"plans N = 4 steps of 0.01 s; this run needs N = 10 steps of 0.01 s"):
        simulate(robot, traj, q0, RunSettings(duration=0.02, mode="rti"), solver=wrong)
    right = LacProblem(robot, ProblemConfig(horizon=3, dt=0.01)).solver("rti")
    res = simulate(robot, traj, q0, RunSettings(duration=0.03, mode="rti", horizon=3, loop="python"), solver=right)
    assert len(res.log["solve_ms"]) == 3 and res.metrics["failed_solves"] == 0


def test_two_solvers_of_one_library_report_their_own_position_errors(robot, problem, cache):
    a = load_solver(problem, "gn", out=cache, log=False, progress=False)
    b = load_solver(problem, "gn", out=cache, log=False, progress=False)
    q0 = mirrored(HOME)
    P, R = ImpedanceController(robot).flange_poses(q0)
    near, far = problem.request(q0, q0, P, R), problem.request(q0, q0, P + [[0, 0, 0.5], [0, 0, 0]], R)
    ra = a.solve(far, evaluate=False)
    b.solve(near, evaluate=False)  # the same library's memory, other targets
    assert ra.best_effort
    np.testing.assert_allclose(
        a._backend.position_errors(ra.q_traj), problem.position_errors(ra.q_traj, far.target_p), atol=1e-12
    )
