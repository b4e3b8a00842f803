"""The method's scenarios in closed loop: what the look-ahead planner changes against a plain impedance controller."""

from __future__ import annotations

import pytest
from conftest import METRIC_KEYS

from lac_casadi import LacError
from lac_casadi.codegen import generate
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions
from lac_casadi.sim.simulate import RunSettings, simulate
from lac_casadi.tasks.scenarios import list_scenarios, load_scenario


@pytest.fixture(scope="module")
def solver_cache(robot, tmp_path_factory):
    """A generated gn solver for the scenarios' N = 10, dt = 10 ms (so the horizon runs take seconds, not minutes)."""
    out = tmp_path_factory.mktemp("scen-gen")
    generate(
        LacProblem(robot, ProblemConfig(horizon=10, dt=0.01)),
        "gn",
        SolverOptions(),
        out=out,
        progress=False,
        log=False,
    )
    return out


def _run(robot, name, mode, cache):
    sc = load_scenario(name)
    settings = RunSettings(
        duration=sc.duration, mode=mode, horizon=sc.horizon, lac_rate=sc.lac_rate, generated_dir=str(cache)
    )
    res = simulate(robot, sc.trajectory, sc.q_init, settings, weights=sc.weights, gains=sc.gains)
    print(name, mode, {k: round(v, 4) for k, v in res.metrics.items()}, res.notices)
    assert res.stopped_early is None and not res.notices
    return res.metrics


def test_collision_none_touches_horizon_keeps_clear(robot, solver_cache):
    none = _run(robot, "collision", "none", solver_cache)
    horizon = _run(robot, "collision", "horizon", solver_cache)
    assert none["min_distance_m"] < 0.01
    assert horizon["min_distance_m"] >= 0.05
    assert horizon["position_max_m"] <= 0.01
    assert horizon["limit_violations"] == 0


def test_reach_horizon_tracks_better(robot, solver_cache):
    none = _run(robot, "reach", "none", solver_cache)
    horizon = _run(robot, "reach", "horizon", solver_cache)
    assert horizon["position_rms_m"] < none["position_rms_m"]
    assert horizon["limit_violations"] == 0


def test_bundled_scenarios_and_errors(tmp_path):
    assert {"bar", "collision", "reach"} <= set(list_scenarios())
    with pytest.raises(LacError, match="unknown scenario 'colision'; valid names are: .*collision.*Did you mean"):
        load_scenario("colision")
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario]\nduration = 1.0\n[initial]\nleft_deg = [0, 0]\nright_deg = [0]\n")
    with pytest.raises(LacError, match="initial configuration has 3 finite angles, expected 14"):
        load_scenario(bad)
    bad.write_text(load_scenario("collision").path.read_text() + "\n[weights]\ncolision = 1.0\n")
    with pytest.raises(LacError, match=r"\[weights\]: unknown key 'colision'"):
        load_scenario(bad)


def test_bar_is_carried_without_contact_and_bounded_force(robot, solver_cache):
    sc = load_scenario("bar")
    settings = RunSettings(duration=sc.duration, mode="horizon", generated_dir=str(solver_cache))
    res = simulate(robot, sc.trajectory, sc.q_init, settings, weights=sc.weights, gains=sc.gains, attach_bar=True)
    m = {**res.metrics, **res.extra}
    print("bar horizon", {k: round(v, 4) for k, v in m.items()})
    assert set(res.metrics) == METRIC_KEYS  # the bar's figure is reported beside the fixed metric keys
    assert res.stopped_early is None
    assert m["min_distance_m"] > 0.05  # no inter-arm contact
    assert m["bar_internal_force_max_n"] < 20.0  # a 1 kg bar; the squeeze stays a few newtons
    assert m["position_max_m"] < 0.01


def test_compliance_with_the_planner_running(robot):
    """Hold a pose with the look-ahead planner (rti) in the nullspace and push the left flange with 20 N for 1 s."""
    import numpy as np
    from conftest import HOME, mirrored

    from lac_casadi.control.impedance import ControllerGains, ImpedanceController
    from lac_casadi.tasks.trajectory import min_jerk

    q0 = mirrored(HOME)
    p0, R0 = ImpedanceController(robot).flange_poses(q0)
    hold = min_jerk([0.0], [p0], rotations=[R0])
    push = lambda t: ("left_flange", np.array([0.0, 0.0, -20.0])) if t >= 0.5 else None  # noqa: E731
    res = simulate(robot, hold, q0, RunSettings(duration=1.5, mode="rti", use_generated=False), external_force=push)
    with_lac = res.log["pos_err"][-1, 0]
    # the same push with no nullspace torques at all (controller level)
    ctrl_free = simulate(
        robot,
        hold,
        q0,
        RunSettings(duration=1.5, mode="none"),
        external_force=push,
        gains=ControllerGains(k_null=0.0, d_null=0.0, k_limit=0.0),
    )
    without = ctrl_free.log["pos_err"][-1, 0]
    expected = 20.0 / ControllerGains().k_pos
    print(
        f"20 N push: with LAC {with_lac * 1e3:.2f} mm, without nullspace torques {without * 1e3:.2f} mm, "
        f"F/K {expected * 1e3:.2f} mm"
    )
    assert res.metrics["failed_solves"] == 0
    assert abs(with_lac - without) <= 0.05 * without
    assert abs(with_lac - expected) <= 0.10 * expected
