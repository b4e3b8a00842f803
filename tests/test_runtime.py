"""The closed loop: metrics, planner scheduling and fallback (short runs; the scenarios come with the runtime CLI)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import HOME, METRIC_KEYS, NanAfter, mirrored

from lac_casadi import LacError
from lac_casadi.controller import ImpedanceController
from lac_casadi.runtime import Plan, RunSettings, simulate
from lac_casadi.trajectory import min_jerk


@pytest.fixture(scope="module")
def reach(robot):
    q0 = mirrored(HOME)
    p0, R0 = ImpedanceController(robot).flange_poses(q0)
    return q0, min_jerk([0.05, 0.65], [p0, p0 + [0.03, 0.0, -0.03]], rotations=[R0, R0])


def test_none_mode_tracks_and_reports_every_metric(robot, reach):
    q0, traj = reach
    res = simulate(robot, traj, q0, RunSettings(duration=0.8, mode="none"))
    assert set(res.metrics) == METRIC_KEYS and res.stopped_early is None
    m = res.metrics
    assert m["position_max_m"] < 0.01 and m["limit_violations"] == 0 and m["failed_solves"] == 0
    assert m["min_distance_m"] > 0.1 and 0 < m["min_mu"] <= 1
    assert res.log["q"].shape == (800, robot.nq) and np.allclose(res.log["q_d"], q0)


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
    assert np.allclose(res.log["q_d"], q0)


def test_plan_interpolates_between_knots():
    plan = Plan([0.0, 0.01, 0.02], np.array([[0.0], [1.0], [3.0]]))
    assert plan(0.005)[0] == pytest.approx(0.5) and plan(0.015)[0] == pytest.approx(2.0)
    assert plan(-1)[0] == 0.0 and plan(1)[0] == 3.0


def test_bad_settings():
    with pytest.raises(LacError, match="unknown mode 'fast'; valid modes are: none, sequential, horizon, rti, mink"):
        RunSettings(mode="fast")
    with pytest.raises(LacError, match="duration"):
        RunSettings(duration=0.0)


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
    assert np.all(np.isfinite(res.log["q_d"]))


def test_scene_model_parks_the_unattached_bar(robot):
    """The parked bar keeps its place with its contacts off; the arms move exactly as beside the resting bar."""
    import mujoco

    from lac_casadi.runtime import scene_model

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
