"""Bad input raises LacError with a message that says what was wrong and how to fix it."""

from __future__ import annotations

import re

import numpy as np
import pytest

from lac_casadi import ArmSpec, Capsule, LacError, RobotModel, load_description, load_robot


def test_unknown_frame_lists_valid_names(sym):
    with pytest.raises(
        LacError,
        match=r"unknown frame 'left_flang'.*valid names are: .*left_flange.*"
        r"Did you mean 'left_flange'",
    ):
        sym.fk("left_flang")


def test_unknown_frame_in_robot_lookup(robot):
    with pytest.raises(LacError, match="unknown frame 'nope'.*right_link_7"):
        robot.frame_id("nope")


def test_unknown_joint_lists_valid_names(robot):
    arm = ArmSpec("left", ("left_joint_1", "left_joint_8"), "left_link_0", "left_flange")
    with pytest.raises(LacError, match=r"arm 'left': unknown joint 'left_joint_8'; valid names are: .*left_joint_7"):
        RobotModel(robot.pin_model, [arm])


def test_unknown_arm(sym):
    with pytest.raises(LacError, match="unknown arm 'middle'; valid arms are: left, right"):
        sym.jacobian("middle")


def test_missing_model_file_names_the_path(tmp_path):
    missing = tmp_path / "no_such_robot.urdf"
    with pytest.raises(LacError, match="robot model file not found: .*no_such_robot.urdf"):
        RobotModel.load(missing, [ArmSpec("a", ("j",), "b", "f")])


def test_missing_description_file_names_the_path(tmp_path):
    with pytest.raises(LacError, match="robot description file not found: .*gone.toml"):
        load_robot(tmp_path / "gone.toml")


def test_unparsable_model_file(tmp_path):
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(LacError, match="Pinocchio could not load .*broken.urdf"):
        RobotModel.load(bad, [ArmSpec("a", ("j",), "b", "f")])


def test_capsule_on_unknown_link(robot):
    arm = robot.arms[0]
    bad = ArmSpec(
        arm.name,
        arm.joints,
        arm.base_frame,
        arm.flange_frame,
        (Capsule("elbow", "left_link_44", (0, 0, 0), (0, 0, 0.1), 0.05),),
    )
    with pytest.raises(LacError, match="capsule 'elbow' of arm 'left' is on unknown link 'left_link_44'.*left_link_4"):
        RobotModel(robot.pin_model, [bad])


def test_capsule_with_bad_radius(robot):
    arm = robot.arms[0]
    bad = ArmSpec(
        arm.name,
        arm.joints,
        arm.base_frame,
        arm.flange_frame,
        (Capsule("c", "left_link_4", (0, 0, 0), (0, 0, 0.1), -0.05),),
    )
    with pytest.raises(LacError, match="radius -0.05; it must be > 0"):
        RobotModel(robot.pin_model, [bad])


@pytest.mark.parametrize("shape", [(13,), (15,), (14, 1), (2, 7), ()])
def test_wrong_configuration_shape_shows_both_shapes(robot, shape):
    expected = re.escape(f"configuration has shape {shape!r}, expected (14,)") + ".*left_joint_1.*right_joint_7"
    with pytest.raises(LacError, match=expected):
        robot.full_q(np.zeros(shape))


def test_non_finite_configuration(robot):
    q = np.zeros(14)
    q[3] = np.nan
    with pytest.raises(LacError, match=r"NaN or inf at indices \[3\]"):
        robot.check_q(q)


def test_jacobian_for_unknown_joint(sym):
    with pytest.raises(LacError, match="unknown arm joint 'elbow'"):
        sym.frame_jacobian_expr("left_flange", ("elbow",))


def test_joint_used_twice(robot):
    a = robot.arms[0]
    with pytest.raises(LacError, match="listed twice"):
        RobotModel(robot.pin_model, [a, ArmSpec("other", a.joints[:1], a.base_frame, a.flange_frame)])


def test_bad_description_values(tmp_path):
    from lac_casadi.robots.spec import bundled_spec_path

    text = bundled_spec_path().read_text()
    cases = {
        "upper_deg = [170.0, 120.0": (
            'upper_deg = [170.0, "120"',
            "arm.upper_deg' must be a list of finite numbers",
        ),
        "lower_deg = [-170.0, -120.0, -170.0, -120.0, -170.0, -120.0, -175.0]": (
            "lower_deg = [-170.0, -120.0]",
            "'arm.lower_deg' must have 7 entries, got 2",
        ),
        "mass = 5.76": ("mass = -5.76", "'arm.links\\[1\\].mass' must be a finite positive number"),
        "[robot]": ("[robot", "not valid TOML"),
    }
    for needle, (replacement, message) in cases.items():
        assert needle in text
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(needle, replacement, 1))
        with pytest.raises(LacError, match=message):
            load_description(bad)
