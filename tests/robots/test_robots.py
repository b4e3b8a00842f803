"""Any dual-arm robot from a spec: third-party models of example-robot-data (Baxter, two Pandas)."""

from __future__ import annotations

import shutil

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from conftest import mj_index

from lac_casadi import LacError, RobotModel, SymbolicModel, load_robot
from lac_casadi.cli import main
from lac_casadi.errors import InputError, SpecError
from lac_casadi.nlp import LacProblem, ProblemConfig, Weights
from lac_casadi.paths import data_dir
from lac_casadi.robots import bundled_robot_names, example_robot_data_dir, fit_capsule, read_robot_spec
from lac_casadi.sim.simulate import RunSettings, simulate
from lac_casadi.tasks.scenarios import load_scenario

SPECS = ["baxter", "dual_panda"]
ERD = example_robot_data_dir()


@pytest.fixture(scope="module", params=SPECS)
def third_party(request):
    return load_robot(data_dir("specs") / f"{request.param}.toml")


def _segment_distance(points, a, b):
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(ab @ ab, 1e-300), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def test_symbolic_model_matches_pinocchio(third_party):
    robot, rng = third_party, np.random.default_rng(1)
    sym = SymbolicModel(robot)
    model, data = robot.pin_model, robot.pin_model.createData()
    frames = [a.flange_frame for a in robot.arms] + [c.link for c in robot.capsules]
    fks = {f: sym.fk(f) for f in frames}
    jacs = {a.name: sym.jacobian(a.name) for a in robot.arms}
    worst_fk = worst_j = 0.0
    for _ in range(20):
        q = robot.random_q(rng)
        qf = robot.full_q(q)
        pin.computeJointJacobians(model, data, qf)
        pin.updateFramePlacements(model, data)
        for f, fn in fks.items():
            p, R = fn(q)
            T = data.oMf[robot.frame_id(f)]
            worst_fk = max(worst_fk, np.abs(np.asarray(p).ravel() - T.translation).max())
            worst_fk = max(worst_fk, np.abs(np.asarray(R) - T.rotation).max())
        for arm in robot.arms:
            J = pin.getFrameJacobian(model, data, robot.frame_id(arm.flange_frame), pin.LOCAL_WORLD_ALIGNED)
            J = J[:, robot.v_index[robot.arm_slice(arm.name)]]
            worst_j = max(worst_j, np.abs(np.asarray(jacs[arm.name](q)) - J).max())
    print(f"{robot.name}: FK worst {worst_fk:.1e}, Jacobian worst {worst_j:.1e}")
    assert worst_fk < 1e-10 and worst_j < 1e-10


def test_fitted_capsules_enclose_every_collision_point(third_party):
    robot = third_party
    caps = {c.link: c for c in robot.capsules}
    fitted = [f for f in robot.capsule_report if f.status == "fitted"]
    assert len(fitted) >= 8
    for fit in fitted:
        cap = caps[fit.link]
        a, b = np.asarray(cap.a), np.asarray(cap.b)
        if len(fit.points):
            assert _segment_distance(fit.points, a, b).max() <= cap.radius + 1e-9, fit.link
        if len(fit.sphere_centres):
            d = _segment_distance(fit.sphere_centres, a, b) + fit.sphere_radii
            assert d.max() <= cap.radius + 1e-9, fit.link
        assert fit.volume_ratio >= 1.0 - 1e-9  # a capsule holds the hull of what it encloses
    print(robot.name, {f.link: round(f.volume_ratio, 2) for f in fitted})


@pytest.mark.skipif(ERD is None, reason="example-robot-data is not installed")
def test_panda_capsules_enclose_the_stl_vertices_loaded_independently():
    """Vertices read again from the STL files through Pinocchio's geometry model, not the fitting code."""
    robot = load_robot(data_dir("specs") / "dual_panda.toml")
    urdf = ERD / "example-robot-data/robots/panda_description/urdf/panda.urdf"
    model = pin.buildModelFromUrdf(str(urdf))
    geom = pin.buildGeomFromUrdf(model, str(urdf), pin.COLLISION, package_dirs=[str(ERD)])
    caps = {c.link: c for c in robot.capsules}
    checked = 0
    for go in geom.geometryObjects:
        if not hasattr(go.geometry, "vertices"):
            continue
        frame = model.frames[go.parentFrame]
        T = frame.placement.inverse() * go.placement
        v = np.asarray(go.geometry.vertices()) @ T.rotation.T + T.translation
        for arm in ("left", "right"):
            cap = caps.get(f"{arm}_{frame.name}")
            if cap is None:
                continue
            assert _segment_distance(v, np.asarray(cap.a), np.asarray(cap.b)).max() <= cap.radius + 1e-9
            checked += 1
    assert checked == 2 * 8  # the meshes of links 1-7 and the hand, on both arms


def test_fit_capsule_is_tight_on_primitives():
    rng = np.random.default_rng(0)
    # points of a capsule of radius 0.05 along x from 0 to 0.3: the fit recovers it
    t = rng.uniform(0, 0.3, 4000)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.column_stack([t, np.zeros(4000), np.zeros(4000)]) + 0.05 * d
    a, b, r = fit_capsule(pts)
    assert r == pytest.approx(0.05, abs=3e-3)
    assert sorted([a[0], b[0]]) == pytest.approx([0.0, 0.3], abs=5e-3)
    # one sphere: a sphere
    a, b, r = fit_capsule(np.zeros((0, 3)), [[1.0, 2.0, 3.0]], [0.2])
    assert np.allclose(a, b) and np.allclose(a, [1, 2, 3]) and r == pytest.approx(0.2)
    with pytest.raises(InputError, match="at least one point"):
        fit_capsule(np.zeros((0, 3)))


def test_simulation_agrees_with_the_controller_model(third_party):
    robot, rng = third_party, np.random.default_rng(2)
    m = mujoco.MjModel.from_xml_path(str(robot.mjcf_path))
    d = mujoco.MjData(m)
    qadr, dadr = mj_index(m, robot)
    M = np.zeros((m.nv, m.nv))
    data = robot.pin_model.createData()
    worst = 0.0
    for _ in range(20):
        q = robot.random_q(rng)
        d.qpos[qadr] = q
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, M)
        Mp = pin.crba(robot.pin_model, data, robot.full_q(q))
        Mp = (np.triu(Mp) + np.triu(Mp, 1).T)[np.ix_(robot.v_index, robot.v_index)]
        worst = max(worst, np.abs(M[np.ix_(dadr, dadr)] - Mp).max() / np.abs(Mp).max())
    assert worst < 1e-10
    assert np.array_equal(robot.joint_damping, m.dof_damping[dadr])  # what the controller may compensate
    # the capsules are the scene's collision geometry, one geom per capsule
    for cap in robot.capsules:
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, cap.name) >= 0


def test_horizon_nlp_solves(third_party):
    robot = third_party
    problem = LacProblem(robot, ProblemConfig(horizon=4))
    from lac_casadi.control.impedance import ImpedanceController

    q0 = robot.home
    p0, R0 = ImpedanceController(robot).flange_poses(q0)
    shift = np.array([0.0, 0.0, -0.01])
    targets = np.array([p0 + shift * (k + 1) / 4 for k in range(4)])
    req = problem.request(q0, np.array([q0, q0, q0]), targets, np.array([R0] * 4))
    res = problem.solver("sqp").solve(req, Weights())
    assert res.success, res.status
    _, _, _, metrics, _ = problem.evaluate(res.q_traj, req, Weights())
    assert metrics.position_error.max() < 2e-3
    assert np.all(res.q_traj >= robot.lower - 1e-9) and np.all(res.q_traj <= robot.upper + 1e-9)


def test_two_seconds_of_closed_loop(third_party):
    robot = third_party
    sc = load_scenario("generic", robot=robot)
    res = simulate(
        robot, sc.trajectory, sc.q_init, RunSettings(duration=2.0, mode="rti", use_generated=False), gains=sc.gains
    )
    m = res.metrics
    print(robot.name, {k: round(v, 4) if isinstance(v, float) else v for k, v in m.items()})
    assert res.stopped_early is None and np.all(np.isfinite(res.log["q"]))
    assert m["limit_violations"] == 0 and m["failed_solves"] <= 2
    assert m["position_max_m"] < 0.02 and m["min_distance_m"] > 0


@pytest.mark.parametrize("name", SPECS + ["dual_iiwa14"])
def test_info_for_each_spec(name, capsys):
    assert main(["info", "--robot", str(data_dir("specs") / f"{name}.toml")]) == 0
    out = capsys.readouterr().out
    assert "14 arm joints in 2 arms" in out and "nullspace dimensions (joints - 6): left 1, right 1" in out
    if name != "dual_iiwa14":
        assert "fitted capsules, volume of capsule / convex hull" in out and "links without a capsule" in out


def test_bundled_spec_is_the_description():
    """specs/dual_iiwa14.toml (written by build-model) loads the same robot as the description."""
    a, b = load_robot(), load_robot(data_dir("models") / "dual_iiwa14.toml")
    assert a.joint_names == b.joint_names and a.capsules == b.capsules
    assert [p.names for p in a.pairs] == [p.names for p in b.pairs] and a.excluded == b.excluded
    assert np.array_equal(a.pin_model.armature, b.pin_model.armature)
    assert a.mjcf_path == b.mjcf_path and np.allclose(a.lower, b.lower)


# --- bad input ---------------------------------------------------------------------------------


def _spec(tmp_path, name="dual_panda", edit=lambda s: s):
    text = edit((data_dir("specs") / f"{name}.toml").read_text())
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_missing_joint_or_frame_is_named(tmp_path):
    p = _spec(tmp_path, edit=lambda s: s.replace('"panda_joint7"]', '"panda_joint77"]', 1))
    with pytest.raises(SpecError, match="arm 'left': unknown joint 'panda_joint77'.*Did you mean"):
        load_robot(p, cache=tmp_path)
    p = _spec(tmp_path, edit=lambda s: s.replace('flange_frame = "panda_hand_tcp"', 'flange_frame = "hand"', 1))
    with pytest.raises(SpecError, match="arm 'left': unknown frame 'left_hand'"):
        load_robot(p, cache=tmp_path)


def test_arms_sharing_joints(tmp_path):
    p = _spec(tmp_path, "baxter", edit=lambda s: s.replace('"right_s0", "right_s1"', '"left_s0", "right_s1"'))
    with pytest.raises(SpecError, match=r"arms share joints \['left_s0'\]"):
        read_robot_spec(p)


def test_malformed_toml_gives_the_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[robot]\nname = "x"\nmodel = "a.urdf\n')
    with pytest.raises(SpecError, match=r"not valid TOML \(.*\(at line 3, column 16\)\)"):
        read_robot_spec(p)
    p.write_text('[robot]\nmodel = "x.urdf"\n[arm]\n')
    with pytest.raises(SpecError, match="unknown table 'arm'.*Did you mean 'arms'"):
        read_robot_spec(p)


def test_bundled_specs_by_name(tmp_path, monkeypatch):
    assert {"baxter", "dual_iiwa14", "dual_panda"} <= set(bundled_robot_names())
    by_name = load_robot("dual_panda", cache=tmp_path)
    by_path = load_robot(data_dir("specs") / "dual_panda.toml", cache=tmp_path)
    assert by_name.spec.path == by_path.spec.path and by_name.joint_names == by_path.joint_names
    with pytest.raises(SpecError, match=r"no robot spec 'baxtr'.*baxter.*Did you mean 'baxter'"):
        load_robot("baxtr")
    # the source tree's old relative paths name the bundled files when no such file is here
    monkeypatch.chdir(tmp_path)
    assert load_robot("specs/dual_panda.toml", cache=tmp_path).spec.path == by_path.spec.path
    with pytest.raises(SpecError, match="not found"):
        load_robot("specs/no_such_robot.toml")
    # a path wins over a bundled name
    (tmp_path / "baxter").write_text("not toml [")
    with pytest.raises(SpecError, match="not valid TOML"):
        load_robot("baxter")


def test_scene_cache_defaults_to_the_cache_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("LAC_CASADI_CACHE", str(tmp_path / "cache"))
    robot = load_robot("dual_panda")
    assert robot.mjcf_path.is_relative_to((tmp_path / "cache" / "robots").resolve())
    assert load_robot("dual_panda", cache=tmp_path / "other").mjcf_path.is_relative_to((tmp_path / "other").resolve())


def test_every_field_is_a_constructor_argument():
    """A RobotModel rebuilt from its fields is the same robot; a bad home is refused at construction."""
    robot = load_robot()
    copy = RobotModel(
        robot.pin_model,
        robot.arms,
        name=robot.name,
        source=robot.source,
        mjcf_path=robot.mjcf_path,
        q_reference=robot.q_reference,
        home=robot.home,
        default_gains=robot.default_gains,
        capsule_report=robot.capsule_report,
        spec=robot.spec,
        joint_damping=robot.joint_damping,
    )
    assert np.array_equal(copy.home, robot.home) and copy.spec is robot.spec
    assert np.array_equal(copy.joint_damping, robot.joint_damping)
    with pytest.raises(InputError, match=r"joint_damping has shape \(3,\)"):
        RobotModel(robot.pin_model, robot.arms, joint_damping=np.zeros(3))
    with pytest.raises(InputError, match="left_joint_2 \\(-1.0\\)"):
        RobotModel(robot.pin_model, robot.arms, joint_damping=np.r_[0.0, -1.0, np.zeros(robot.nq - 2)])
    assert copy.pairs == robot.pairs and copy.default_gains == robot.default_gains
    with pytest.raises(SpecError, match=r"dual_iiwa14.toml: \[home\] is outside the joint limits at left_joint_1"):
        RobotModel(robot.pin_model, robot.arms, home=np.full(robot.nq, 3.0), spec=robot.spec)
    with pytest.raises(InputError, match=r"\[home\] has shape \(3,\)"):
        RobotModel(robot.pin_model, robot.arms, home=np.zeros(3))


@pytest.mark.skipif(ERD is None, reason="example-robot-data is not installed")
def test_unreadable_mesh_names_the_link_or_uses_the_explicit_capsule(tmp_path):
    src = ERD / "example-robot-data/robots/panda_description"
    pkg = tmp_path / "pkg"
    shutil.copytree(src / "meshes/collision", pkg / "meshes/collision")
    (pkg / "meshes/collision/link3.stl").write_bytes(b"solid junk\nthis is not a mesh\n")
    urdf = (src / "urdf/panda.urdf").read_text()
    urdf = urdf.replace("package://example-robot-data/robots/panda_description/meshes/collision", "../meshes/collision")
    (pkg / "urdf").mkdir()
    (pkg / "urdf/panda.urdf").write_text(urdf)

    def edit(s):
        return s.replace(
            'model = "package://example-robot-data/robots/panda_description/urdf/panda.urdf"',
            f'model = "{pkg / "urdf/panda.urdf"}"',
        )

    p = _spec(tmp_path, edit=edit)
    with pytest.raises(SpecError, match=r"link 'left_panda_link3': its collision mesh is unreadable.*explicit capsule"):
        load_robot(p, cache=tmp_path)
    p.write_text(
        p.read_text()
        + '\n[[capsules.explicit]]\nlink = "panda_link3"\na = [0, 0, -0.15]\nb = [0, 0, 0]\nradius = 0.08\n'
    )
    robot = load_robot(p, cache=tmp_path)
    cap = {c.link: c for c in robot.capsules}["right_panda_link3"]
    assert cap.radius == 0.08 and cap.b == (0.0, 0.0, 0.0)


@pytest.mark.skipif(ERD is None, reason="example-robot-data is not installed")
def test_six_joint_arms_say_their_nullspace_is_empty(tmp_path, capsys):
    p = tmp_path / "ur5.toml"
    names = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
    joints = "[" + ", ".join(f'"{n}_joint"' for n in names) + "]"
    arms = "".join(
        f'[[arms]]\nname = "{n}"\njoints = {joints}\nbase_frame = "base_link"\nflange_frame = "tool0"\n'
        f"mount = {{ xyz = [0, {y}, 0] }}\n"
        for n, y in (("left", 0.4), ("right", -0.4))
    )
    p.write_text(
        '[robot]\nmodel = "package://example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"\n'
        + arms
        + '[capsules]\nmode = "explicit"\n'
    )
    assert main(["info", "--robot", str(p)]) == 0
    out = capsys.readouterr().out
    assert "nullspace dimensions (joints - 6): left 0, right 0" in out
    assert "note: arm left has 6 joints for the 6-D flange task: its nullspace is empty" in out
    p.write_text(p.read_text().replace(', "wrist_3_joint"]', "]"))
    with pytest.raises(SpecError, match="arm 'left' has 5 joints; the 6-D flange task needs at least 6"):
        load_robot(p, cache=tmp_path)


def test_scenario_for_another_robot_is_refused():
    robot = load_robot(data_dir("specs") / "baxter.toml")
    with pytest.raises(LacError, match="written for robot 'dual_iiwa14', not 'baxter'.*'generic'"):
        load_scenario("collision", robot=robot)


def test_mjcf_model_file_with_auto_capsules(tmp_path):
    """A spec on the bundled MJCF: its capsule geoms are fitted back exactly (capsules are fitted exactly)."""
    arms = "".join(
        f'[[arms]]\nname = "{s}"\njoints = [{", ".join(f"{chr(34)}{s}_joint_{i}{chr(34)}" for i in range(1, 8))}]\n'
        f'base_frame = "{s}_link_0"\nflange_frame = "{s}_flange"\n'
        for s in ("left", "right")
    )
    p = tmp_path / "mjcf.toml"
    p.write_text(f'[robot]\nname = "from_mjcf"\nmodel = "{data_dir("models") / "dual_iiwa14.xml"}"\n' + arms)
    robot, ref = load_robot(p, cache=tmp_path), load_robot()
    fitted = {c.link: c for c in robot.capsules}
    expected = {c.link: c for c in ref.capsules if not c.link.endswith("_link_0")}  # bases: moved by no arm
    assert set(fitted) == set(expected)
    for link, c in expected.items():
        f = fitted[link]
        assert f.radius == pytest.approx(c.radius, abs=1e-9)
        ends = sorted([tuple(np.round(f.a, 9)), tuple(np.round(f.b, 9))])
        assert np.allclose(ends, sorted([tuple(np.round(c.a, 9)), tuple(np.round(c.b, 9))]), atol=1e-8), link


def test_missing_generated_solver_notice_names_the_spec(tmp_path):
    from lac_casadi.sim.choice import pick_solver
    from lac_casadi.sim.notices import Notices
    from lac_casadi.sim.simulate import RunSettings, planner_problem

    robot = load_robot(data_dir("specs") / "dual_panda.toml")
    settings = RunSettings(mode="rti", horizon=2, generated_dir=str(tmp_path))
    notices = Notices()
    pick_solver(planner_problem(robot, settings), settings, notices)
    spec = data_dir("specs") / "dual_panda.toml"
    assert len(notices.texts) == 1 and f"--solver gn-rti --robot {spec}`" in notices.texts[0]
    assert notices.missing_builds[0].robot_spec == spec
