"""The closed loop: metrics, planner scheduling and fallback (short runs; the scenarios come with the runtime CLI)."""

from __future__ import annotations

import re
import time
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import HOME, METRIC_KEYS, NanAfter, coal_pair_distances, mirrored, pinocchio_manipulability

from lac_casadi import LacError
from lac_casadi.control.impedance import ImpedanceController
from lac_casadi.nlp import ProblemConfig
from lac_casadi.sim.simulate import Plan, RunSettings, rate_limit_q_d, simulate
from lac_casadi.tasks.trajectory import min_jerk

# The metrics of the q_d rate limit, beside the runtime issue's list.
RATE_KEYS = frozenset({"qd_velocity_ratio_max", "qd_rate_limited_steps"})


class JumpPlanner:
    """A planner stub: every plan puts q_d at ``goal`` from its first horizon step on, whatever
    the state, and reports ``delay`` as its solve time [s]. A jump the planner's own joint
    speed limits would forbid, for the loop's rate limit to bridge.

    Its problem has the horizon ``horizon`` of steps ``dt`` [s] and the given velocity fraction.
    """

    def __init__(self, goal, *, velocity_fraction: float, delay: float = 0.0, horizon: int = 10, dt: float = 0.01):
        self.goal, self.delay = np.asarray(goal, dtype=float), delay
        config = ProblemConfig(horizon=horizon, dt=dt, velocity_fraction=velocity_fraction)
        self.problem = SimpleNamespace(horizon=horizon, config=config)

    def solve(self, request, weights, warm=None, skip_checks=False, evaluate=True):
        q_traj = np.tile(self.goal, (self.problem.horizon, 1))
        return SimpleNamespace(
            q_traj=q_traj, success=True, best_effort=False, status="converged", wall_time=self.delay, deadline_cut=False
        )


def jump_goal(robot, q0, velocity_fraction: float, dt: float = 0.01):
    """q0 with joint 0 at 2.55 and joint 10 at -1.75 times the planner's largest step away [rad]."""
    max_step = robot.velocity_limit * velocity_fraction * dt
    goal = q0.copy()
    goal[0] += 2.55 * max_step[0]
    goal[10] -= 1.75 * max_step[10]
    return goal


@pytest.fixture(scope="module")
def reach(robot):
    q0 = mirrored(HOME)
    p0, R0 = ImpedanceController(robot).flange_poses(q0)
    return q0, min_jerk([0.05, 0.65], [p0, p0 + [0.03, 0.0, -0.03]], rotations=[R0, R0])


def test_none_mode_tracks_and_reports_every_metric(robot, reach):
    q0, traj = reach
    res = simulate(robot, traj, q0, RunSettings(duration=0.8, mode="none"))
    assert set(res.metrics) == METRIC_KEYS | RATE_KEYS and res.stopped_early is None
    m = res.metrics
    assert m["qd_velocity_ratio_max"] == 0.0 and m["qd_rate_limited_steps"] == 0  # no plan, q_d held
    assert m["position_max_m"] < 0.01 and m["limit_violations"] == 0 and m["failed_solves"] == 0
    assert res.log["q"].shape == (800, robot.nq) and np.allclose(res.log["q_d"], q0)
    # the sampled distances and manipulabilities against coal and Pinocchio at the logged q
    rows = np.searchsorted(res.log["t"], res.log["sample_t"])
    assert np.allclose(res.log["t"][rows], res.log["sample_t"], rtol=0, atol=1e-12)
    distance = np.array([coal_pair_distances(robot, res.log["q"][r]).min() for r in rows])
    mu = np.array([pinocchio_manipulability(robot, res.log["q"][r]) for r in rows])
    np.testing.assert_allclose(res.log["sample_min_distance"], distance, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.log["sample_mu"], mu, rtol=1e-8)
    assert m["min_distance_m"] == pytest.approx(distance.min(), abs=1e-9) and m["min_distance_m"] > 0.1
    assert m["min_mu"] == pytest.approx(mu.min(), rel=1e-8)


def test_rti_mode_plans_in_the_loop(robot, reach):
    q0, traj = reach
    res = simulate(robot, traj, q0, RunSettings(duration=0.1, mode="rti", use_generated=False))
    assert res.metrics["failed_solves"] == 0 and len(res.log["solve_ms"]) == 10
    assert res.metrics["position_max_m"] < 0.01


def test_overrunning_solves_keep_the_last_plan(robot, reach):
    """A budget no solve can meet: every update counts as failed, q_d stays finite, the loop runs on."""
    q0, traj = reach
    res = simulate(robot, traj, q0, RunSettings(duration=0.05, mode="rti", use_generated=False, budget_ms=1e-6))
    assert res.metrics["failed_solves"] == 5 and np.all(np.isfinite(res.log["q_d"]))
    assert [t for t, _ in res.failures] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04])
    assert all(re.fullmatch(r"over budget \(\d+\.\d\d ms\)", why) for _, why in res.failures), res.failures
    assert np.allclose(res.log["q_d"], q0)


class ClockedSolver:
    """A solver wrapped so that the wall time of each whole ``solve()`` call is measured here,
    with ``time.perf_counter``: a clock independent of the one the loop reports."""

    def __init__(self, solver):
        self.solver, self.seconds = solver, []

    @property
    def problem(self):
        return self.solver.problem

    def solve(self, request, weights=None, warm=None, *, skip_checks=False, evaluate=True):
        t0 = time.perf_counter()
        res = self.solver.solve(request, weights, warm, skip_checks=skip_checks, evaluate=evaluate)
        self.seconds.append(time.perf_counter() - t0)
        return res


@pytest.mark.parametrize("kind", ["gn", "rti"])
def test_solve_times_and_real_time_factor_against_an_independent_clock(robot, sym, reach, generated_cache, kind):
    """solve_ms_median / _p99 against each whole solve() call timed around the solver, and
    real_time_factor against the wall time of the whole simulate() call less that of a one-step run
    (the set-up both share: scene, controller, planner), in the Python loop. The generated gn runs
    about as fast as real time here, the in-process rti (CasADi sqpmethod) several times slower."""
    from lac_casadi.codegen.registry import make_solver
    from lac_casadi.nlp import LacProblem

    q0, traj = reach
    solver = make_solver(
        LacProblem(sym, ProblemConfig(horizon=5)), kind, generated_dir=generated_cache, progress=False, log=False
    )

    def timed_run(duration):
        clocked = ClockedSolver(solver)
        settings = RunSettings(duration=duration, mode="horizon", loop="python", horizon=5)
        t0 = time.perf_counter()
        res = simulate(robot, traj, q0, settings, solver=clocked)
        return res, time.perf_counter() - t0, 1e3 * np.array(clocked.seconds)

    set_up = min(timed_run(1e-3)[1] for _ in range(2))
    duration = 0.5  # [s]
    res, wall, measured_ms = timed_run(duration)
    m, reported_ms = res.metrics, res.log["solve_ms"]
    assert m["failed_solves"] == 0 and len(reported_ms) == len(measured_ms) == 50, res.failures
    # each reported time lies inside its call, and the statistics agree with the calls' own
    assert np.all(reported_ms <= measured_ms + 1e-3), (reported_ms - measured_ms).max()
    for key, ours in (("solve_ms_median", np.median(measured_ms)), ("solve_ms_p99", np.percentile(measured_ms, 99))):
        print(f"{kind} {key}: reported {m[key]:.4f} ms, measured {ours:.4f} ms")
        # the p99 of 50 calls is about their slowest: a pause between the solver's clock and this one counts here only
        tol = 0.05 * ours + 0.01 if key == "solve_ms_median" else 0.25 * ours + 0.05
        assert abs(m[key] - ours) <= tol, (key, m[key], ours)
    independent = duration / (wall - set_up)
    print(f"{kind} real-time factor: reported {m['real_time_factor']:.3f}, measured {independent:.3f}")
    assert m["real_time_factor"] == pytest.approx(independent, rel=0.5)


def test_plan_interpolates_between_knots():
    plan = Plan([0.0, 0.01, 0.02], np.array([[0.0], [1.0], [3.0]]))
    assert plan(0.005)[0] == pytest.approx(0.5) and plan(0.015)[0] == pytest.approx(2.0)
    assert plan(-1)[0] == 0.0 and plan(1)[0] == 3.0


def test_rate_limit_bridges_a_jump_of_the_plan():
    """q_d moves at most max_step per step from the q_d applied before, then follows the plan exactly."""
    a, b = np.array([0.1, -0.2, 0.3]), np.array([0.405, -0.405, -0.7])
    plan = Plan([0.0, 0.05, 0.0505, 0.2], np.array([a, a, b, b]))  # jumps between the steps at 50 and 51 ms
    max_step = np.array([0.01, 0.02, np.inf])  # [rad per step]; joint 2 has no limit
    prev, limited = a.copy(), []
    for i in range(120):
        planned = plan(i * 1e-3)
        q_d, lim = rate_limit_q_d(planned, prev, max_step)
        assert np.all(np.abs(q_d - prev) <= max_step * (1 + 1e-12)), i
        assert q_d[2] == planned[2]  # no limit: the plan's value itself
        if i < 51 or i > 80:
            assert np.array_equal(q_d, planned) and not lim, i
        limited.append(lim)
        prev = q_d
    # joint 0 jumps by 30.5 of its steps (limited at steps 51..80), joint 1 by 10.25 (51..60)
    assert np.flatnonzero(limited).tolist() == list(range(51, 81))


def test_rate_limit_metrics_on_a_planned_jump(robot, reach):
    """A planner that jumps 2.55 times its speed limit: the ratio says so, and the clamp's steps
    are those where the applied q_d is off the plan, counted from the log."""
    q0, traj = reach
    fraction = 0.5
    goal = jump_goal(robot, q0, fraction)
    res = simulate(
        robot, traj, q0, RunSettings(duration=0.06, mode="horizon", loop="python"),
        problem_config=ProblemConfig(velocity_fraction=fraction), solver=JumpPlanner(goal, velocity_fraction=fraction),
    )  # fmt: skip
    m = res.metrics
    assert RATE_KEYS <= set(m) and res.stopped_early is None and m["failed_solves"] == 0
    # The first plan (from t = 0) moves joint 0 by 2.55 of its limit in its first 0.01 s; later ones hold goal.
    assert m["qd_velocity_ratio_max"] == pytest.approx(2.55, rel=1e-9)
    t, q_d = res.log["t"], res.log["q_d"]
    assert res.log["t"][1] == pytest.approx(1e-3)
    planned = q0 + np.clip(t / 0.01, 0.0, 1.0)[:, None] * (goal - q0)  # q_d(t) of the plans, independently
    off_plan = np.abs(q_d - planned).max(axis=1) > 1e-9
    # joint 0's plan runs 2.55 steps of the limit per control step and ends at 25.5: q_d reaches it at step 26
    assert m["qd_rate_limited_steps"] == int(off_plan.sum()) == 25
    assert np.flatnonzero(off_plan).tolist() == list(range(1, 26))
    max_step = robot.velocity_limit * fraction * 1e-3
    assert np.all(np.abs(np.diff(np.vstack([q0, q_d]), axis=0)) <= max_step * (1 + 1e-9))
    assert np.allclose(q_d[26:], goal, rtol=0, atol=1e-12)


def test_bad_settings():
    with pytest.raises(LacError, match="unknown mode 'fast'; valid modes are: none, sequential, horizon, rti, mink"):
        RunSettings(mode="fast")
    with pytest.raises(LacError, match="duration"):
        RunSettings(duration=0.0)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(LacError, match="deadline_ms"):
            RunSettings(deadline_ms=bad)
    for mode in ("none", "sequential", "mink"):
        with pytest.raises(LacError, match=f"deadline_ms .*mode '{mode}' has none"):
            RunSettings(mode=mode, deadline_ms=0.5)


def test_a_run_deadline_reaches_the_generated_solver_or_is_said_to_be_dropped(robot, generated_cache):
    """RunSettings.deadline_ms becomes the generated gn solver's deadline (same build as without);
    the in-process fallback cannot keep one, and the run's notices say so."""
    from lac_casadi.sim.choice import pick_solver, planner_problem
    from lac_casadi.sim.notices import Notices

    kw = {"mode": "horizon", "horizon": 5, "generated_dir": str(generated_cache), "build_generated": True}
    notices = Notices()
    problem = planner_problem(robot, RunSettings(**kw))
    plain = pick_solver(problem, RunSettings(**kw), notices)
    timed = pick_solver(problem, RunSettings(**kw, deadline_ms=0.5), notices)
    assert plain.backend.deadline is None and timed.backend.deadline == pytest.approx(5e-4)
    assert timed.build.directory == plain.build.directory
    fallback = Notices()
    pick_solver(problem, RunSettings(**{**kw, "use_generated": False}, deadline_ms=0.5), fallback)
    assert any("no deadline: 0.5 ms is not applied" in text for text in fallback.texts), fallback.texts


def test_plans_cut_by_the_deadline_are_applied_and_counted(robot, reach, generated_cache):
    """A deadline of 10 us cuts every solve (each returns its start, status Deadline_Reached, usable):
    the plans are applied, none is a failure, and metrics.json counts them; without it none is cut."""
    q0, traj = reach
    kw = {"mode": "horizon", "horizon": 5, "generated_dir": str(generated_cache), "build_generated": True}
    cut = simulate(robot, traj, q0, RunSettings(duration=0.2, **kw, deadline_ms=0.01))
    plain = simulate(robot, traj, q0, RunSettings(duration=0.2, **kw))
    solves = len(cut.log["solve_ms"])
    assert solves >= 5 and cut.metrics["failed_solves"] == 0
    assert cut.metrics["deadline_cut_solves"] == solves
    assert plain.metrics["deadline_cut_solves"] == 0 and plain.metrics["failed_solves"] == 0


def test_nan_stops_with_a_message_and_keeps_the_log(robot, reach):
    """A target stream that turns NaN at 0.2 s: the run stops there, says why, and keeps what it logged."""
    q0, traj = reach

    res = simulate(robot, NanAfter(traj), q0, RunSettings(duration=1.0, mode="none"))
    assert res.stopped_early is not None and "non-finite" in res.stopped_early and "t = 0.200" in res.stopped_early
    assert len(res.log["t"]) == 200 and np.all(np.isfinite(res.log["q"]))


def test_realtime_applies_each_plan_after_its_solve_time(robot, reach):
    q0, traj = reach
    settings = RunSettings(duration=0.2, mode="rti", use_generated=False, realtime=True)
    res = simulate(robot, traj, q0, settings)
    moved = np.flatnonzero(np.abs(res.log["q_d"] - q0).max(axis=1) > 1e-12)
    assert moved.size, "the planner changed q_d at some point"
    first = res.log["t"][moved[0]]
    assert first >= res.log["solve_ms"][0] / 1e3 - 1e-9  # not before the first plan could have been ready
    instant = simulate(robot, traj, q0, RunSettings(duration=0.2, mode="rti", use_generated=False))
    first_instant = instant.log["t"][np.flatnonzero(np.abs(instant.log["q_d"] - q0).max(axis=1) > 1e-12)[0]]
    assert first_instant < first


def test_sequential_mode_runs_algorithm_1_in_the_loop(robot, reach):
    q0, traj = reach
    res = simulate(robot, traj, q0, RunSettings(duration=0.05, mode="sequential"))
    assert len(res.log["solve_ms"]) == 5 and res.stopped_early is None
    assert res.metrics["failed_solves"] == 0, res.failures  # a reachable target, every update solved
    assert np.all(np.isfinite(res.log["q_d"]))
    assert np.abs(res.log["q_d"][-1] - q0).max() > 1e-6, "the plans moved q_d"


def test_scene_model_parks_the_unattached_bar(robot):
    """The parked bar keeps its place with its contacts off; the arms move exactly as beside the resting bar."""
    import mujoco

    from lac_casadi.sim.simulate import scene_model

    resting, parked = mujoco.MjModel.from_xml_path(str(robot.mjcf_path)), scene_model(robot)
    bar = mujoco.mj_name2id(parked, mujoco.mjtObj.mjOBJ_BODY, "bar")
    geoms = [g for g in range(parked.ngeom) if parked.geom_bodyid[g] == bar]
    assert geoms and all(parked.geom_contype[g] == 0 == parked.geom_conaffinity[g] for g in geoms)
    assert parked.body_gravcomp[bar] == 1.0
    attached = scene_model(robot, attach_bar=True)
    assert all(attached.geom_contype[g] == resting.geom_contype[g] for g in geoms)

    jid = [mujoco.mj_name2id(resting, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.joint_names]
    qa = resting.jnt_qposadr[jid]
    runs = []
    for m in (resting, parked):
        d = mujoco.MjData(m)
        d.qpos[qa] = mirrored(HOME)
        mujoco.mj_forward(m, d)
        bar0 = d.xpos[bar].copy()
        for _ in range(300):
            mujoco.mj_step(m, d)
        runs.append((d.qpos[qa].copy(), np.linalg.norm(d.xpos[bar] - bar0)))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert runs[1][1] < 1e-9


def test_generate_command_leaves_out_the_defaults(tmp_path):
    from lac_casadi.sim.notices import MissingBuild, generate_command

    assert generate_command("gn", 10, 0.01) == "lac-casadi generate --horizon 10 --solver gn"
    spec = tmp_path / "robot.toml"
    assert generate_command("gn-rti", 5, 0.02, spec) == (
        f"lac-casadi generate --horizon 5 --solver gn-rti --dt 0.02 --robot {spec}"
    )
    assert MissingBuild("gn", 10, 0.01, None, "generated").notice() == (
        "no generated 'gn' solver for N = 10 in generated/; using the in-process one "
        "(build it with `lac-casadi generate --horizon 10 --solver gn`)"
    )


def test_a_missing_build_is_a_record_and_a_notice(robot, reach, tmp_path):
    q0, traj = reach
    res = simulate(robot, traj, q0, RunSettings(duration=0.02, mode="rti", horizon=3, generated_dir=str(tmp_path)))
    (missing,) = res.missing_builds
    assert (missing.kind, missing.horizon, missing.robot_spec) == ("gn-rti", 3, None)
    assert missing.notice() in res.notices and res.loop == "python"


def test_scene_edit_changes_the_simulated_model(robot, reach):
    """The edit reaches the MuJoCo model the run steps: zero joint damping changes the motion, an
    edit that changes nothing leaves it bit for bit, and the edited timestep is the control step."""
    q0, traj = reach
    settings = RunSettings(duration=0.1, mode="none", loop="python")
    seen = []

    def no_damping(m):
        seen.append(float(np.abs(m.dof_damping).max()))
        m.dof_damping[:] = 0.0

    plain = simulate(robot, traj, q0, settings)
    same = simulate(robot, traj, q0, settings, scene_edit=lambda m: None)
    undamped = simulate(robot, traj, q0, settings, scene_edit=no_damping)
    assert seen and seen[0] > 0, "the bundled MJCF has joint damping to remove"
    assert np.array_equal(plain.log["q"], same.log["q"])
    # the runs are deterministic (the no-op edit repeats one to the bit): any difference is the edit's
    assert np.abs(undamped.log["q"] - plain.log["q"]).max() > 1e-8

    def half_step(m):
        m.opt.timestep = 5e-4

    fine = simulate(robot, traj, q0, RunSettings(duration=0.05, mode="none", loop="python"), scene_edit=half_step)
    assert len(fine.log["t"]) == 100 and np.allclose(np.diff(fine.log["t"]), 5e-4, rtol=0, atol=1e-15)
    with pytest.raises(LacError, match=r"MuJoCo timestep is 0.0 s \(after scene_edit\); it must be > 0"):
        simulate(robot, traj, q0, settings, scene_edit=lambda m: setattr(m.opt, "timestep", 0.0))


def test_dq_d_is_the_finite_difference_of_the_applied_q_d(robot, reach):
    """The loop's dq_d, seen through the feed-forward of eq. 4 and the jump metric: zero at the
    first step (the torques match the run without feed-forward there), then (q_d_i - q_d_(i-1)) / dt;
    the largest step of it between two control steps is the metric, recomputed from the log."""
    from lac_casadi.control.impedance import ControllerGains

    q0, traj = reach
    fraction = 0.5
    goal = jump_goal(robot, q0, fraction)
    runs = [
        simulate(
            robot,
            traj,
            q0,
            RunSettings(duration=0.04, mode="horizon", loop="python"),
            problem_config=ProblemConfig(velocity_fraction=fraction),
            solver=JumpPlanner(goal, velocity_fraction=fraction),
            gains=ControllerGains(feedforward=ff),
        )  # fmt: skip
        for ff in (0.0, 1.0)
    ]
    plain, fed = runs
    assert np.array_equal(plain.log["tau"][0], fed.log["tau"][0]), "dq_d is zero at the first step"
    assert np.abs(plain.log["tau"][1] - fed.log["tau"][1]).max() > 1e-3, "then the feed-forward acts"
    dt = 1e-3
    dq_d = np.diff(np.vstack([q0, fed.log["q_d"]]), axis=0) / dt  # [rad/s], independently of the loop
    jump = np.abs(np.diff(np.vstack([np.zeros(robot.nq), dq_d]), axis=0)).max()
    assert fed.metrics["qd_velocity_jump_max"] == jump > 0
    assert plain.metrics["qd_velocity_jump_max"] == jump  # a metric of q_d, not of the feed-forward


def test_blend_switch_carries_on_the_old_velocity():
    """The bent start of a new plan against scipy's cubic Hermite spline, the new plan unchanged
    from the blend's end on, and a velocity step at the switch down from the slope change to the
    discretisation of a C1 curve."""
    from scipy.interpolate import CubicHermiteSpline

    from lac_casadi.sim.plan import blend_switch

    dt, period = 1e-3, 0.01  # [s]
    v_old, p = np.array([0.5, -1.0, 0.0, 0.2]), np.array([0.1, 0.2, -0.3, 0.0])  # [rad/s], [rad]
    slopes = np.array([[2.0, 0.5, 1.0, -0.2], [1.5, 0.0, 1.2, -0.4], [1.0, -0.5, 0.0, 0.0]])  # [rad/s]
    for i, delay in ((50, 0), (53, 3)):  # a switch at the new plan's first knot, and one 3 steps late
        t = i * dt
        t0 = t - delay * dt  # the new plan's first knot time
        old = Plan([t0 - period, t0 + period], [p - v_old * period, p + v_old * period])
        new_values = np.vstack([old(t0), old(t0) + np.cumsum(slopes, axis=0) * period])
        new = Plan(t0 + period * np.arange(4), new_values)
        bent = blend_switch(old, new, i, dt)
        t_a = t0 + period
        ref = CubicHermiteSpline([t, t_a], [old(t), new(t_a)], [v_old, slopes[1]])
        ts = (i + np.arange(int(round((t_a - t) / dt)))) * dt
        assert np.allclose(np.array([bent(s) for s in ts]), ref(ts), rtol=0, atol=1e-13)
        assert np.array_equal(bent(t), old(t)), "q_d carries on from the old plan"
        for s in (t_a, t_a + 0.4 * period, t0 + 2.5 * period, t0 + 5 * period):
            assert np.array_equal(bent(s), new(s))
        step = np.abs((bent(t + dt) - bent(t)) / dt - v_old).max()  # dq_d's jump at the switch [rad/s]
        c1_bound = np.abs(ref.derivative(2)(t)).max() * dt  # what a C1 curve's finite difference gives
        unblended = np.abs((new(t + dt) - new(t)) / dt - v_old).max()  # the slope change of the plans
        assert step <= c1_bound and step < unblended
    single = Plan([0.0], [p])
    assert blend_switch(old, single, 5, dt) is single
