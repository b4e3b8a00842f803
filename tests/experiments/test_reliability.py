"""Short versions of the reliability campaign (benchmarks/reliability.py runs the full one)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import HOME, mirrored

from lac_casadi import LacError
from lac_casadi.cli import main
from lac_casadi.experiments.reliability import fault_run, push_run, push_schedule, recovery_times, soak
from lac_casadi.sim.simulate import FaultInjection
from lac_casadi.tasks.scenarios import load_scenario


@pytest.fixture(scope="module")
def collision(robot):
    return load_scenario("collision", robot=robot)


def test_push_schedule_is_seeded_and_bounded(robot):
    a, b = push_schedule(robot, 20, seed=3), push_schedule(robot, 20, seed=3)
    assert a == b and a != push_schedule(robot, 20, seed=4)
    for p in a:
        assert np.linalg.norm(p.force) <= 50.0 + 1e-9 and 0.05 <= p.t_end - p.t_start <= 0.3
        assert not p.body.endswith("_link_0")  # the bases do not move


def test_recovery_time_is_measured_from_the_end_of_each_push():
    t = np.arange(0, 5, 0.001)
    err = np.where((t > 1.0) & (t < 1.5), 0.05, 0.001)  # recovered 0.4 s after a push ending at 1.1 s
    pushes = [type("P", (), {"t_start": 1.0, "t_end": 1.1})(), type("P", (), {"t_start": 3.0, "t_end": 3.1})()]
    rec = recovery_times(t, err, pushes)
    assert rec[0] == pytest.approx(0.4, abs=2e-3) and rec[1] == 0.0
    err[t > 3.0] = 0.05  # never recovers from the second
    assert recovery_times(t, err, pushes)[1] == np.inf


def test_pushes_during_collision(robot, collision):
    out = push_run(robot, collision, 3, seed=11, use_generated=False)
    print(out)
    assert out["stopped_early"] is None and out["nan_states"] == 0
    assert out["limit_violations"] == 0
    assert out["worst_recovery_s"] <= 2.0


@pytest.mark.parametrize("rate", [0.1, 0.5])
def test_injected_faults_are_caught(robot, collision, rate):
    out = fault_run(robot, collision, rate, "mixed", seed=5, duration=1.0, use_generated=False)
    print(rate, out)
    assert out["stopped_early"] is None and out["nan_q_d"] == 0  # a NaN plan is never applied
    assert out["injected_faults"] > 0 and out["failed_solves"] == out["injected_faults"]
    assert out["limit_violations"] == 0 and out["position_max_m"] < 0.02


def test_bad_fault_settings():
    with pytest.raises(LacError, match="rate"):
        FaultInjection(rate=1.5)
    with pytest.raises(LacError, match="'fail', 'nan', 'overrun' or 'mixed'"):
        FaultInjection(kind="explode")


def test_budget_watchdog_from_the_command_line(tmp_path):
    out = tmp_path / "run"
    args = ["run", "--mode", "rti", "--no-generated", "--duration", "0.05", "--budget-ms", "0.001"]
    assert main([*args, "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert m["failed_solves"] == 5  # every update over budget: all cut, the start plan kept


def test_soak_30_s(robot):
    """30 s in --realtime mode on the generated gn-rti solver (built here once, into generated/)."""
    from lac_casadi.codegen import generate
    from lac_casadi.sim.simulate import RunSettings, planner_problem

    generate(planner_problem(robot, RunSettings(horizon=5)), "gn-rti", progress=False, log=False)
    out = soak(robot, mirrored(HOME), 30.0, seed=2, horizon=5)
    print(out)
    assert out["limit_violations"] == 0 and out["nan_states"] == 0
    assert out["memory_growth"] < 0.05
    assert out["solve_ms_median_last"] < 2.0 * out["solve_ms_median_first"] + 1.0
