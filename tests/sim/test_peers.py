"""The mink peer baseline: one differential-IK step per update, in the same loop."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import HOME, mirrored

from lac_casadi import LacError
from lac_casadi.control.impedance import ImpedanceController
from lac_casadi.sim.simulate import RunSettings, simulate
from lac_casadi.tasks.trajectory import min_jerk


def test_missing_mink_names_the_install_command(monkeypatch):
    from lac_casadi.sim.peers import require_mink

    monkeypatch.setitem(sys.modules, "mink", None)
    with pytest.raises(LacError, match=r"mode 'mink' needs the optional extra \[peers\]: pip install"):
        require_mink()


def test_mink_step_moves_flanges_to_target_within_limits(robot):
    pytest.importorskip("mink", reason="the peer baseline needs the optional extra [peers]")
    from lac_casadi.sim.peers import MinkPlanner

    q0 = mirrored(HOME)
    ctrl = ImpedanceController(robot)
    p0, R0 = ctrl.flange_poses(q0)
    planner = MinkPlanner(robot, q0)
    target = p0 + [0.0, 0.0, -0.002]
    q = q0
    for _ in range(20):
        step = planner.solve(q, [(target, R0)], 0.01)
        assert step.success, step.status
        q = step.q_traj[0]
    p, _ = ctrl.flange_poses(q)
    assert np.abs(p - target).max() < 2e-4
    assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
    bad = planner.solve(q, [(target * np.nan, R0)], 0.01)  # a failure is reported, not raised
    assert not bad.success and bad.status


def test_mink_mode_runs_in_the_loop(robot):
    pytest.importorskip("mink", reason="the peer baseline needs the optional extra [peers]")
    q0 = mirrored(HOME)
    p0, R0 = ImpedanceController(robot).flange_poses(q0)
    traj = min_jerk([0.0, 0.3], [p0, p0 + [0.02, 0.0, -0.02]], rotations=[R0, R0])
    res = simulate(robot, traj, q0, RunSettings(duration=0.4, mode="mink"))
    m = res.metrics
    assert m["failed_solves"] == 0 and len(res.log["solve_ms"]) == 40 and m["limit_violations"] == 0
    assert m["position_max_m"] < 0.01
    assert np.abs(res.log["q_d"][-1] - q0).max() > 1e-3  # q_d follows the IK, not the start posture
