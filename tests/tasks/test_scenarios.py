"""The method's scenarios in closed loop: what the look-ahead planner changes against a plain impedance controller."""

from __future__ import annotations

import pytest
from conftest import METRIC_KEYS

from lac_casadi import LacError
from lac_casadi.codegen import generate
from lac_casadi.nlp import LacProblem, ProblemConfig, SolverOptions
from lac_casadi.sim.simulate import RunSettings, simulate
from lac_casadi.tasks.scenarios import list_scenarios, load_scenario

# The scenarios that stress the nullspace, and the one where f4 decides.
NEW = ("squeeze", "passing", "near_reach", "f4_decisive")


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
    assert {"bar", "collision", "reach", *NEW} <= set(list_scenarios())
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
    alone = simulate(
        robot, sc.trajectory, sc.q_init, RunSettings(duration=sc.duration, mode="none"),
        weights=sc.weights, gains=sc.gains, attach_bar=True,
    ).metrics  # fmt: skip
    assert _within_task_rule(m["position_max_m"], alone["position_max_m"], 1e-3), (m, alone)
    assert _within_task_rule(m["orientation_max_rad"], alone["orientation_max_rad"], 1e-3), (m, alone)
    assert m["min_mu"] >= (1.0 - 1e-3) * alone["min_mu"], (m["min_mu"], alone["min_mu"])  # mu kept, as below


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


def test_controller_table_sets_the_decoupling_gains(tmp_path):
    """The [controller] keys of the task-decoupling terms reach ControllerGains; bad ones name file and key."""
    import re

    from lac_casadi.control.impedance import ControllerGains

    base = load_scenario("collision").path.read_text()
    f = tmp_path / "decoupled.toml"
    f.write_text(base + "feedforward = 1.0\nbias_compensation = 0.5\ndamping_compensation = 1\n")
    gains = load_scenario(f).gains
    assert (gains.feedforward, gains.bias_compensation, gains.damping_compensation) == (1.0, 0.5, 1)
    assert gains.projector == "dynamic" and gains.k_null == 10.0  # the file's other keys still apply
    plain = load_scenario("collision").gains
    assert plain == ControllerGains(projector="dynamic", k_null=10.0)  # the rest are the defaults
    f.write_text(base + "feedforwrd = 1.0\n")
    with pytest.raises(LacError, match=r"\[controller\]: unknown key 'feedforwrd'.*Did you mean 'feedforward'"):
        load_scenario(f)
    f.write_text(base + "bias_compensation = -1.0\n")
    where = re.escape(f"{f} [controller]")
    with pytest.raises(LacError, match=where + r": ControllerGains.bias_compensation = -1.0; it must be a finite"):
        load_scenario(f)


@pytest.mark.parametrize("name", list_scenarios())
def test_every_scenario_starts_on_its_trajectory(robot, name):
    """The trajectory starts at the flange poses of the start configuration: no step at t = 0."""
    import numpy as np
    import pinocchio as pin

    from lac_casadi.control.impedance import ImpedanceController

    sc = load_scenario(name, robot=robot)
    p0, R0 = ImpedanceController(robot).flange_poses(sc.q_init)
    p, R = sc.trajectory.sample(0.0)[:2]
    assert np.abs(p - p0).max() < 1e-4  # [m]: a 0.1 mm step (0.15 N at K_p); the files round to 4-6 decimals
    assert max(np.linalg.norm(pin.log3(R[a] @ R0[a].T)) for a in range(len(robot.arms))) < 1e-4  # [rad]
    assert sc.duration <= 4.0 and sc.trajectory.duration + 0.5 <= max(sc.duration, 4.0)


def _ik(robot, q, P, R, iters=400):
    """Damped least squares on Pinocchio's Jacobians, clamped to the joint limits: (q, worst position error [m],
    worst rotation error [rad])."""
    import numpy as np
    import pinocchio as pin

    model, data = robot.pin_model, robot.pin_model.createData()
    for _ in range(iters):
        pin.computeJointJacobians(model, data, robot.full_q(q))
        pin.updateFramePlacements(model, data)
        step, ep, er = np.zeros(robot.nq), [], []
        for a, arm in enumerate(robot.arms):
            fid, sl = robot.frame_id(arm.flange_frame), robot.arm_slice(arm.name)
            J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)[:, robot.v_index[sl]]
            e = np.concatenate([P[a] - data.oMf[fid].translation, pin.log3(R[a] @ data.oMf[fid].rotation.T)])
            ep.append(np.linalg.norm(e[:3]))
            er.append(np.linalg.norm(e[3:]))
            step[sl] = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e)
        q = np.clip(q + 0.5 * step, robot.lower, robot.upper)
    return q, max(ep), max(er)


@pytest.mark.parametrize("name", NEW)
def test_new_scenarios_are_reachable(robot, name):
    """Every pose along the trajectory (sampled every 0.1 s) has an IK solution inside the joint limits,
    found by continuation from the start configuration."""
    import numpy as np

    sc = load_scenario(name, robot=robot)
    q = sc.q_init.copy()
    worst = (0.0, 0.0)
    for t in np.arange(0.0, sc.trajectory.duration + 1e-9, 0.1):
        p, R = sc.trajectory.sample(float(t))[:2]
        q, ep, er = _ik(robot, q, p, R)
        worst = (max(worst[0], ep), max(worst[1], er))
    assert worst[0] < 1e-6 and worst[1] < 1e-6, worst
    assert np.all(q > robot.lower) and np.all(q < robot.upper)


@pytest.fixture(scope="module")
def build_cache(tmp_path_factory):
    """A cache folder that the runs below build into (gn, gn-rti and the compiled loop: about a minute, once)."""
    return str(tmp_path_factory.mktemp("scen-build"))


def _compiled_run(robot, name, mode, cache, **weights):
    import dataclasses

    sc = load_scenario(name, robot=robot)
    settings = RunSettings(
        duration=max(sc.duration, sc.trajectory.duration + 0.5), mode=mode, horizon=sc.horizon,
        lac_rate=sc.lac_rate, generated_dir=cache, build_generated=True,
    )  # fmt: skip
    w = dataclasses.replace(sc.weights, **weights)
    res = simulate(robot, sc.trajectory, sc.q_init, settings, weights=w, gains=sc.gains)
    print(name, mode, weights, {k: round(v, 4) for k, v in res.metrics.items()})
    assert res.loop == "compiled"
    return res


@pytest.mark.parametrize("name", NEW)
def test_new_scenarios_run_in_every_mode_without_divergence(robot, build_cache, name):
    for mode in ("none", "horizon", "rti"):
        res = _compiled_run(robot, name, mode, build_cache)
        assert res.stopped_early is None
        assert not [n for n in res.notices if not n.startswith("built the ")]  # first-use builds only
        m = res.metrics
        assert m["limit_violations"] == 0 and m["failed_solves"] == 0
        assert m["position_max_m"] < 0.05 and m["orientation_max_rad"] < 0.05  # tracking, not diverging
        assert m["min_distance_m"] > 0.01  # no contact with the planner or without


def test_f4_decides_in_closed_loop(robot, build_cache):
    """f4_decisive: without the collision objective the planner drives the upper arms into contact; with it
    they keep >= 4 cm, for horizon and rti."""
    for mode in ("horizon", "rti"):
        with_f4 = _compiled_run(robot, "f4_decisive", mode, build_cache).metrics
        without = _compiled_run(robot, "f4_decisive", mode, build_cache, collision=0.0).metrics
        assert without["min_distance_m"] < 0.01
        assert with_f4["min_distance_m"] >= 0.04


def _within_task_rule(planner: float, alone: float, slack: float) -> bool:
    """The task-integrity rule: the planner's error max <= max(1.2 x the controller alone, alone + slack)."""
    return planner <= max(1.2 * alone, alone + slack)


@pytest.mark.parametrize("name", [n for n in list_scenarios() if n != "bar"])
def test_the_planner_keeps_the_flange_task_intact(robot, build_cache, name):
    """With the default (decoupled) law, moving the nullspace costs the flanges at most 20 % (or 1 mm,
    1 mrad) over the controller alone, in horizon and rti, and the planned joint speeds stay within
    the limits; the smallest manipulability and the clearance are the controller's or better. The
    bar scenario (Python loop: the bar's weld) is checked in
    test_bar_is_carried_without_contact_and_bounded_force."""
    alone = _compiled_run(robot, name, "none", build_cache).metrics
    for mode in ("horizon", "rti"):
        m = _compiled_run(robot, name, mode, build_cache).metrics
        assert _within_task_rule(m["position_max_m"], alone["position_max_m"], 1e-3), (mode, m, alone)
        assert _within_task_rule(m["orientation_max_rad"], alone["orientation_max_rad"], 1e-3), (mode, m, alone)
        assert m["qd_velocity_ratio_max"] <= 1.0 + 1e-9
        # mu kept to 0.1 %: where both modes hold the flanges on their targets (passing, near_reach,
        # generic) the pose fixes mu, and the two agree to four digits
        assert m["min_mu"] >= (1.0 - 1e-3) * alone["min_mu"], (mode, m["min_mu"], alone["min_mu"])
        assert m["min_distance_m"] >= alone["min_distance_m"] - 1e-4, (mode, m, alone)


def test_the_method_law_leaks_and_the_default_does_not(robot, build_cache):
    """The reason for the default: on collision the method's own law (kinematic projector, no
    compensation) breaks the rule that the default meets."""
    from lac_casadi.control.impedance import ControllerGains

    sc = load_scenario("collision", robot=robot)
    method = ControllerGains.method(k_null=sc.gains.k_null)
    errors = {}
    for mode in ("none", "horizon"):
        settings = RunSettings(
            duration=sc.duration, mode=mode, horizon=sc.horizon, lac_rate=sc.lac_rate,
            generated_dir=build_cache, build_generated=True,
        )  # fmt: skip
        res = simulate(robot, sc.trajectory, sc.q_init, settings, weights=sc.weights, gains=method)
        errors[mode] = res.metrics["position_max_m"]
    assert not _within_task_rule(errors["horizon"], errors["none"], 1e-3), errors


def test_compliance_while_the_nullspace_moves(robot, build_cache):
    """A 20 N push while the planner moves the nullspace (collision's start, flanges held): at
    every sample of the push's settled part the flange gives way by F/K within 10 %, and within
    5 % of the same push with no nullspace torques at all, while the joints move."""
    import numpy as np

    from lac_casadi.control.impedance import ControllerGains, ImpedanceController
    from lac_casadi.tasks.trajectory import min_jerk

    sc = load_scenario("collision", robot=robot)
    p0, R0 = ImpedanceController(robot).flange_poses(sc.q_init)
    hold = min_jerk([0.0], [p0], rotations=[R0])
    push = lambda t: ("left_flange", np.array([0.0, 0.0, -20.0])) if t >= 0.1 else None  # noqa: E731
    settings = RunSettings(duration=2.0, mode="horizon", generated_dir=build_cache, build_generated=True)
    moving = simulate(robot, hold, sc.q_init, settings, weights=sc.weights, gains=sc.gains, external_force=push)
    free_gains = ControllerGains(k_null=0.0, d_null=0.0, k_limit=0.0)
    still = simulate(
        robot, hold, sc.q_init, RunSettings(duration=2.0, mode="none"), gains=free_gains, external_force=push
    )
    t, q = moving.log["t"], moving.log["q"]
    # from 0.9 s after the push began: the task impedance's own transient (D = 2 sqrt(K) against
    # the task-space inertia, so underdamped) has decayed below 10 %, in both runs alike
    settled = (t >= 1.0) & (t <= 1.95)
    speed = np.abs(np.gradient(q, t, axis=0))[settled].max()
    assert speed > 0.3, f"the nullspace must be moving during the check, max joint speed {speed:.2f} rad/s"
    expected = 20.0 / sc.gains.k_pos
    with_lac, without = moving.log["pos_err"][settled, 0], still.log["pos_err"][settled, 0]
    print(
        f"push while moving: {1e3 * with_lac.min():.3f}..{1e3 * with_lac.max():.3f} mm, no nullspace "
        f"{1e3 * without.min():.3f}..{1e3 * without.max():.3f} mm, F/K {1e3 * expected:.3f} mm, speed {speed:.2f}"
    )
    assert moving.metrics["failed_solves"] == 0 and moving.stopped_early is None
    assert np.abs(with_lac - expected).max() <= 0.10 * expected
    assert np.abs(with_lac - without).max() <= 0.05 * without.min()


def test_singular_damping_keeps_reach_off_the_singularity(robot, build_cache):
    """reach pulls the left flange past the workspace: with the feed-forward terms' Lambda undamped
    (singular_mu = 0) the bias term drives the elbow through the stretched singularity; the default
    damping keeps the smallest manipulability at least ten times higher, with no larger flange error."""
    import dataclasses

    sc = load_scenario("reach", robot=robot)
    settings = RunSettings(
        duration=sc.duration, mode="horizon", horizon=sc.horizon, lac_rate=sc.lac_rate,
        generated_dir=build_cache, build_generated=True,
    )  # fmt: skip
    runs = {}
    for name, gains in (("damped", sc.gains), ("undamped", dataclasses.replace(sc.gains, singular_mu=0.0))):
        runs[name] = simulate(robot, sc.trajectory, sc.q_init, settings, weights=sc.weights, gains=gains).metrics
    assert runs["damped"]["min_mu"] >= 10 * runs["undamped"]["min_mu"], runs
    assert runs["damped"]["position_max_m"] <= runs["undamped"]["position_max_m"] + 1e-3, runs
