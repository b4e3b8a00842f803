"""The bundled dual iiwa 14: generated files, published values and the real robot's conventions."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from lac_casadi import load_description
from lac_casadi.robots.bundled import write_model_files

DEG = math.pi / 180


def test_committed_files_are_generated_from_the_spec():
    assert write_model_files(check=True) == [], "run `lac-casadi build-model` and commit the result"


def test_check_detects_a_stale_file(tmp_path):
    from lac_casadi.robots.spec import bundled_spec_path

    spec = tmp_path / "robot.toml"
    spec.write_text(bundled_spec_path().read_text().replace("../specs/dual_iiwa14.toml", "spec.toml"))
    assert len(write_model_files(spec)) == 3  # first write: URDF, MJCF, robot spec
    assert 'model = "dual_iiwa14.urdf"' in (tmp_path / "spec.toml").read_text()
    assert write_model_files(spec, check=True) == []
    (tmp_path / "dual_iiwa14.xml").write_text("<mujoco/>")
    assert write_model_files(spec, check=True) == [tmp_path / "dual_iiwa14.xml"]


def test_names(robot):
    assert robot.joint_names == tuple(f"{s}_joint_{i}" for s in ("left", "right") for i in range(1, 8))
    frames = set(robot.frame_names)
    for side in ("left", "right"):
        assert {f"{side}_link_{i}" for i in range(8)} <= frames
        assert f"{side}_flange" in frames
    assert [a.flange_frame for a in robot.arms] == ["left_flange", "right_flange"]


def test_published_limits(robot):
    lim = np.array([170, 120, 170, 120, 170, 120, 175]) * DEG
    vel = np.array([85, 85, 100, 75, 130, 135, 135]) * DEG
    tau = np.array([320, 320, 176, 176, 110, 40, 40])
    for side in ("left", "right"):
        sl = robot.arm_slice(side)
        assert np.allclose(robot.upper[sl], lim) and np.allclose(robot.lower[sl], -lim)
        assert np.allclose(robot.velocity_limit[sl], vel)
        assert np.allclose(robot.effort_limit[sl], tau)


def test_link_lengths_and_zero_pose_straight_up(robot, sym):
    """q = 0 is the arm straight up its base z axis with the published segment lengths."""
    q = np.zeros(robot.nq)
    for arm in robot.arms:
        p0, R0 = (np.asarray(m) for m in sym.fk(arm.base_frame)(q))

        def in_base(frame, p0=p0, R0=R0):
            p, R = (np.asarray(m) for m in sym.fk(frame)(q))
            return R0.T @ (p.ravel() - p0.ravel()), R0.T @ R

        heights = [in_base(f"{arm.name}_link_{i}")[0] for i in range(1, 8)] + [in_base(arm.flange_frame)[0]]
        for h in heights:
            assert np.allclose(h[:2], 0, atol=1e-12)
        z = np.array([h[2] for h in heights])
        assert np.allclose(z, np.cumsum([0.1575, 0.2025, 0.2045, 0.2155, 0.1845, 0.2155, 0.081, 0.045]))
        shoulder, elbow, wrist, flange = z[1], z[3], z[5], z[7]
        assert (shoulder, elbow - shoulder, wrist - elbow, flange - wrist) == pytest.approx((0.36, 0.42, 0.40, 0.126))
        # Every joint turns about its own frame's z axis; at q = 0 the axes of
        # A1, A3, A5, A7 point up the arm, A2 and A6 along base +y, A4 along -y.
        axes = [in_base(f"{arm.name}_link_{i}")[1][:, 2] for i in range(1, 8)]
        expected = [(0, 0, 1), (0, 1, 0), (0, 0, 1), (0, -1, 0), (0, 0, 1), (0, 1, 0), (0, 0, 1)]
        assert np.allclose(axes, expected, atol=1e-12)
    assert all(robot.pin_model.joints[j].shortname() == "JointModelRZ" for j in robot.joint_ids)


def test_real_robot_home_pose(robot, sym):
    """The iiwa's usual home pose (0, 30, 0, -60, 0, 90, 0) deg puts the flange in front, pointing down."""
    for arm in robot.arms:
        q = np.zeros(robot.nq)
        q[robot.arm_slice(arm.name)] = np.array([0, 30, 0, -60, 0, 90, 0]) * DEG
        p0, R0 = (np.asarray(m) for m in sym.fk(arm.base_frame)(q))
        p, R = (np.asarray(m) for m in sym.fk(arm.flange_frame)(q))
        assert np.allclose(R0.T @ R[:, 2], (0, 0, -1), atol=1e-12)
        x, y, z = R0.T @ (p - p0).ravel()
        assert x > 0.5 and abs(y) < 1e-12 and 0.3 < z < 0.7


def test_bases_on_the_torso_from_the_spec(robot, sym):
    desc = load_description()
    for mount in desc.mounts:
        p, R = (np.asarray(m) for m in sym.fk(f"{mount.arm}_link_0")(np.zeros(robot.nq)))
        assert np.allclose(p.ravel(), mount.xyz)
        assert np.allclose(R, pin.rpy.rpyToMatrix(*mount.rpy))
    # mirror-symmetric mounting
    assert desc.mounts[0].xyz[1] == -desc.mounts[1].xyz[1]


def test_mjcf_actuators_damping_armature_and_bar(robot, mj_model):
    desc = load_description()
    for k, name in enumerate(robot.joint_names):
        a = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        j = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert a >= 0 and mj_model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
        assert mj_model.actuator_trnid[a, 0] == j
        assert np.allclose(mj_model.actuator_ctrlrange[a], [-robot.effort_limit[k], robot.effort_limit[k]])
        assert mj_model.actuator_gear[a, 0] == 1.0
        dof = mj_model.jnt_dofadr[j]
        assert mj_model.dof_damping[dof] == pytest.approx(desc.arm.damping[k % 7])
        assert mj_model.dof_armature[dof] == pytest.approx(desc.arm.armature[k % 7])
        assert np.allclose(mj_model.jnt_range[j], [robot.lower[k], robot.upper[k]])
    bar = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "bar")
    assert bar >= 0 and mj_model.body_mass[bar] == pytest.approx(desc.bar_mass)
    geom = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "bar")
    assert mj_model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_BOX
    assert np.allclose(mj_model.geom_size[geom], np.asarray(desc.bar_size) / 2)
    for side in ("left", "right"):
        weld = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_EQUALITY, f"{side}_grasp")
        assert weld >= 0 and not mj_model.eq_active0[weld]


@pytest.mark.parametrize("source", ["spec", "urdf", "mjcf"])
def test_joint_damping_is_the_simulated_robots(robot, mj_model, source):
    """RobotModel.joint_damping (what the controller may compensate) is the MuJoCo scene's dof_damping."""
    from lac_casadi import load_robot
    from lac_casadi.paths import data_dir

    description = data_dir("models") / "dual_iiwa14.toml"
    model = robot if source == "spec" else load_robot(description, from_mjcf=source == "mjcf")
    dofs = [mj_model.jnt_dofadr[mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in model.joint_names]
    assert np.array_equal(model.joint_damping, mj_model.dof_damping[dofs])
    assert model.joint_damping.min() > 0


def test_mjcf_capsules_are_the_symbolic_capsules(robot, sym, mj_model, rng):
    """Same capsules in both worlds: MuJoCo's geom segment ends equal the symbolic endpoints."""
    data = mujoco.MjData(mj_model)
    from conftest import mj_index

    qadr, _ = mj_index(mj_model, robot)
    q = robot.random_q(rng)
    data.qpos[qadr] = q
    mujoco.mj_kinematics(mj_model, data)
    A, B = (np.asarray(m) for m in sym.capsule_endpoints(q))
    for k, cap in enumerate(robot.capsules):
        g = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, cap.name)
        assert g >= 0 and mj_model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
        r, half = mj_model.geom_size[g, :2]
        assert r == pytest.approx(cap.radius)
        axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
        ends = {tuple(np.round(data.geom_xpos[g] + s * half * axis, 9)) for s in (-1, 1)}
        assert ends == {tuple(np.round(A[:, k], 9)), tuple(np.round(B[:, k], 9))}


def test_left_and_right_arms_collide_only_with_each_other(robot, mj_model):
    def bits(name):
        g = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        return mj_model.geom_contype[g], mj_model.geom_conaffinity[g]

    def collide(a, b):
        (t1, a1), (t2, a2) = bits(a), bits(b)
        return bool(t1 & a2) or bool(t2 & a1)

    assert collide("left_link_5", "right_link_4")
    assert not collide("left_link_5", "left_link_3")
    assert not collide("right_link_2", "right_link_6")
    assert collide("bar", "left_link_7") and collide("bar", "floor")


def test_pinocchio_from_mjcf_matches_urdf(robot, rng):
    from lac_casadi import load_robot

    other = load_robot(from_mjcf=True)
    assert other.joint_names == robot.joint_names
    q = robot.random_q(rng)
    d1, d2 = robot.pin_model.createData(), other.pin_model.createData()
    pin.framesForwardKinematics(robot.pin_model, d1, robot.full_q(q))
    pin.framesForwardKinematics(other.pin_model, d2, other.full_q(q))
    for f in ("left_flange", "right_flange", "right_link_3"):
        assert np.allclose(d1.oMf[robot.frame_id(f)].homogeneous, d2.oMf[other.frame_id(f)].homogeneous, atol=1e-12)


def test_mjspec_xml_would_change_the_model():
    """Why the MJCF writers print text instead of using ``mujoco.MjSpec``: its XML is not lossless.

    ``MjSpec.to_xml`` prints six significant digits, so the bundled scene written through it
    compiles to other joint ranges. If this fails, MuJoCo writes exact numbers now and the
    writers in robots/bundled.py and robots/mjcf.py can move to MjSpec.
    """
    desc = load_description()
    spec = mujoco.MjSpec.from_file(str(desc.mjcf))
    spec.compile()
    exact = mujoco.MjModel.from_xml_path(str(desc.mjcf))
    rewritten = mujoco.MjModel.from_xml_string(spec.to_xml())
    assert np.allclose(rewritten.jnt_range, exact.jnt_range, atol=1e-5)
    assert not np.array_equal(rewritten.jnt_range, exact.jnt_range)


def test_description_errors_are_spec_errors(tmp_path):
    from lac_casadi.errors import SpecError
    from lac_casadi.robots.spec import bundled_spec_path

    bad = tmp_path / "robot.toml"
    bad.write_text(bundled_spec_path().read_text().replace("lower_deg", "lower_degrees"))
    with pytest.raises(SpecError, match=r"'arm.lower_deg' is missing"):
        load_description(bad)
