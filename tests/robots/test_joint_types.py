"""The tree walk on joint types the iiwa does not use: unaligned revolute, prismatic, fixed, held joints."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from lac_casadi import ArmSpec, Capsule, LacError, RobotModel, SymbolicModel

_LINK = """  <link name="{n}"><inertial><origin xyz="0.01 0.02 0.03"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>"""


def _joint(name, kind, parent, child, xyz, rpy, axis=None, limits=True):
    out = [
        f'  <joint name="{name}" type="{kind}">',
        f'    <parent link="{parent}"/>',
        f'    <child link="{child}"/>',
    ]
    out.append(f'    <origin xyz="{xyz}" rpy="{rpy}"/>')
    if axis:
        out.append(f'    <axis xyz="{axis}"/>')
    if limits:
        out.append('    <limit lower="-2" upper="2" effort="10" velocity="1"/>')
    out.append("  </joint>")
    return "\n".join(out)


def _write_urdf(tmp_path, joints, name="toy"):
    links = {"base"} | {j[3] for j in joints}
    text = [f'<robot name="{name}">'] + [_LINK.format(n=n) for n in sorted(links)]
    for j in joints:
        text.append(_joint(*j))
    text.append("</robot>")
    path = tmp_path / f"{name}.urdf"
    path.write_text("\n".join(text))
    return path


@pytest.fixture
def toy(tmp_path):
    """Two 'arms' on a torso whose own joint is held fixed at 0.4 rad.

    Arm a mixes an unaligned revolute, an aligned prismatic, a fixed joint and an
    unaligned prismatic; arm b a revolute about x and a revolute about y.
    """
    joints = [
        ("torso_yaw", "revolute", "base", "torso", "0 0 0.3", "0 0 0", "0 0 1"),
        ("a1", "revolute", "torso", "a_l1", "0 0.2 0.1", "0.3 -0.2 0.1", "0.267 0.535 0.802"),
        ("a2", "prismatic", "a_l1", "a_l2", "0.1 0 0.2", "0 0.5 0", "1 0 0"),
        ("a_fix", "fixed", "a_l2", "a_l3", "0 0.05 0.1", "0.2 0 -0.4", None, False),
        ("a3", "prismatic", "a_l3", "a_l4", "0 0 0.1", "0 0 0", "0.6 0 0.8"),
        ("a4", "revolute", "a_l4", "a_tip", "0 0 0.15", "1.0 0.2 0.3", "0 0 1"),
        ("b1", "revolute", "torso", "b_l1", "0 -0.2 0.1", "-0.3 0 0", "1 0 0"),
        ("b2", "revolute", "b_l1", "b_l2", "0 0 0.3", "0 0 0.7", "0 1 0"),
        ("b_tip_joint", "fixed", "b_l2", "b_tip", "0 0 0.2", "0 0 0", None, False),
    ]
    path = _write_urdf(tmp_path, joints)
    arms = [
        ArmSpec(
            "a",
            ("a1", "a2", "a3", "a4"),
            "torso",
            "a_tip",
            (Capsule("ca", "a_l3", (0, 0, 0), (0, 0, 0.1), 0.03),),
        ),
        ArmSpec("b", ("b1", "b2"), "torso", "b_tip", (Capsule("cb", "b_l2", (0, 0, 0), (0, 0, 0.2), 0.03),)),
    ]
    model = pin.buildModelFromUrdf(str(path))
    q_ref = pin.neutral(model)
    q_ref[model.joints[model.getJointId("torso_yaw")].idx_q] = 0.4
    robot = RobotModel.load(path, arms, q_reference=q_ref)
    return robot


def test_joint_types_are_classified(toy):
    kinds = [k.kind for k in toy.joint_kinds]
    assert kinds == ["revolute", "prismatic", "prismatic", "revolute", "revolute", "revolute"]
    shortnames = [toy.pin_model.joints[j].shortname() for j in toy.joint_ids]
    assert "JointModelRevoluteUnaligned" in shortnames and "JointModelPrismaticUnaligned" in shortnames


def test_toy_fk_and_jacobian_match_pinocchio(toy, rng):
    sym = SymbolicModel(toy)
    model, data = toy.pin_model, toy.pin_model.createData()
    worst_fk = worst_j = 0.0
    frames = ["a_l1", "a_l2", "a_l3", "a_l4", "a_tip", "b_l1", "b_tip", "torso"]
    for _ in range(50):
        q = toy.random_q(rng)
        full = toy.full_q(q)
        pin.framesForwardKinematics(model, data, full)
        for f in frames:
            p, R = sym.fk(f)(q)
            ref = data.oMf[toy.frame_id(f)]
            worst_fk = max(
                worst_fk,
                np.abs(np.asarray(p).ravel() - ref.translation).max(),
                np.abs(np.asarray(R) - ref.rotation).max(),
            )
        for arm in toy.arms:
            J = np.asarray(sym.jacobian(arm.name)(q))
            ref = pin.computeFrameJacobian(model, data, full, toy.frame_id(arm.flange_frame), pin.LOCAL_WORLD_ALIGNED)
            worst_j = max(worst_j, np.abs(J - ref[:, toy.v_index[toy.arm_slice(arm.name)]]).max())
    assert worst_fk < 1e-10
    assert worst_j < 1e-10


def test_held_joint_uses_reference_configuration(toy):
    """The torso joint is not an arm joint, so it stays at q_reference (0.4 rad), not 0."""
    sym = SymbolicModel(toy)
    _, R = sym.fk("torso")(np.zeros(toy.nq))
    c, s = np.cos(0.4), np.sin(0.4)
    assert np.allclose(np.asarray(R), [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-14)


def test_toy_pairs_follow_the_exclusion_rule(toy):
    # ca (on a_l3, behind a1, a2) and cb (behind b1, b2): four arm joints apart.
    assert [p.names for p in toy.pairs] == [("ca", "cb")]


@pytest.mark.parametrize(
    "kind, extra",
    [("continuous", ""), ("floating", ""), ("planar", "")],
)
def test_unsupported_joint_type_names_the_joint(tmp_path, kind, extra):
    joints = [
        ("odd", kind, "base", "l1", "0 0 0.1", "0 0 0", "0 0 1", False),
        ("j2", "revolute", "l1", "l2", "0 0 0.1", "0 0 0", "0 0 1"),
    ]
    path = _write_urdf(tmp_path, joints, name=f"odd_{kind}")
    with pytest.raises(LacError, match=r"joint 'odd' has type JointModel\w+.*supported are"):
        RobotModel.load(path, [ArmSpec("a", ("odd", "j2"), "base", "l2")])


def test_unsupported_joint_off_the_arm_is_fine(tmp_path):
    """A free-flyer or continuous joint that belongs to no arm is held fixed, not rejected."""
    joints = [
        ("wheel", "continuous", "base", "l1", "0 0 0.1", "0 0 0", "0 0 1", False),
        ("j2", "revolute", "l1", "l2", "0 0 0.1", "0 0 0", "0 0 1"),
    ]
    path = _write_urdf(tmp_path, joints, name="held")
    robot = RobotModel.load(path, [ArmSpec("a", ("j2",), "base", "l2")])
    p, _ = SymbolicModel(robot).fk("l2")(np.zeros(1))
    assert np.allclose(np.asarray(p).ravel(), [0, 0, 0.2])
