"""The MuJoCo scene of a robot loaded from a spec, built from its Pinocchio model.

One body per arm joint, the inertias of everything rigidly attached to it
(links fixed to it, and joints that belong to no arm, held at their reference
value) merged into it, the capsules as its only collision geometry, a site at
each flange and a motor per arm joint. Meshes are not needed by the
simulation, so a mesh format MuJoCo cannot read does not matter.

The scene is written as MJCF text here rather than with ``mujoco.MjSpec``:
``MjSpec.to_xml`` (MuJoCo 4.1) prints numbers with six significant digits, so
joint ranges, body orientations and inertias would change (by up to 5e-6 rad
for a range); the text below keeps every float's shortest exact decimal.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..geometry import matrix_to_quat
from .arms import Capsule
from .tree import joint_kind

__all__ = ["mjcf_from_model"]

_CAPSULE_RGBA = "0.85 0.45 0.1 0.6"


def _f(x: float) -> str:
    """Shortest exact decimal of a float; below 1e-15 in magnitude, 0 (round-off of the kinematics)."""
    return repr(float(x)) if abs(x) > 1e-15 else "0"


def _v(vals: Sequence[float] | np.ndarray) -> str:
    return " ".join(_f(x) for x in vals)


def _quat(R: np.ndarray) -> str:
    return _v(matrix_to_quat(np.asarray(R)))


@dataclass
class _Bodies:
    """The arm joints of a Pinocchio model as MuJoCo bodies, at the reference configuration.

    ``owner[j]`` is the arm joint whose body joint ``j`` is rigidly part of (0: the world);
    ``omi`` are the joint placements in the world frame with every arm joint at zero.
    """

    pin_model: pin.Model
    joints: dict[int, str]  # arm joint id -> name
    owner: list[int]
    omi: list[pin.SE3]

    @classmethod
    def build(cls, pin_model: pin.Model, arm_joints: Sequence[str], q_reference: np.ndarray) -> _Bodies:
        jid = {pin_model.getJointId(n): n for n in arm_joints}
        q0 = np.asarray(q_reference, dtype=float).copy()
        for j in jid:
            q0[pin_model.joints[j].idx_q] = 0.0
        data = pin_model.createData()
        pin.forwardKinematics(pin_model, data, q0)
        owner = [0] * pin_model.njoints
        for j in range(1, pin_model.njoints):
            owner[j] = j if j in jid else owner[pin_model.parents[j]]
        return cls(pin_model, jid, owner, [data.oMi[j] for j in range(pin_model.njoints)])

    def rel(self, j_body: int, j: int) -> pin.SE3:
        """The frame of joint ``j`` in the body of arm joint ``j_body`` (0: the world)."""
        return (self.omi[j_body].inverse() if j_body else pin.SE3.Identity()) * self.omi[j]

    def frame_in_body(self, frame: pin.Frame) -> tuple[int, pin.SE3]:
        """(the body a frame is on, the frame's placement in that body)."""
        body = self.owner[frame.parentJoint]
        return body, self.rel(body, frame.parentJoint) * frame.placement

    def merged_inertias(self) -> dict[int, pin.Inertia]:
        """Per arm joint, the inertia of everything rigidly attached to its body, in the body frame."""
        inertia = {j: pin.Inertia.Zero() for j in self.joints}
        for k in range(1, self.pin_model.njoints):
            if self.owner[k]:
                inertia[self.owner[k]] = inertia[self.owner[k]] + self.rel(self.owner[k], k).act(
                    self.pin_model.inertias[k]
                )
        return inertia


def _geoms_and_sites(
    bodies: _Bodies, capsules: Sequence[Capsule], capsule_arm: Sequence[int], sites: Sequence[str]
) -> dict[int, list[str]]:
    """Per body (0: the world), the capsule geoms and sites on it, as MJCF elements."""
    frames = bodies.pin_model.frames
    frame_id = {f.name: i for i, f in reversed(list(enumerate(frames)))}
    out: dict[int, list[str]] = {j: [] for j in [0, *bodies.joints]}
    for cap, arm in zip(capsules, capsule_arm):
        body, T = bodies.frame_in_body(frames[frame_id[cap.link]])
        a, b = T.act(np.asarray(cap.a, float)), T.act(np.asarray(cap.b, float))
        bits = (1, 2) if arm == 0 else (2, 1)  # the arms collide with each other, never with themselves
        shape = (
            f'type="sphere" pos="{_v(a)}"'
            if np.linalg.norm(b - a) < 1e-9
            else f'type="capsule" fromto="{_v(a)} {_v(b)}"'
        )
        out[body].append(
            f'<geom name="{cap.name}" {shape} size="{_f(cap.radius)}" '
            f'contype="{bits[0]}" conaffinity="{bits[1]}" rgba="{_CAPSULE_RGBA}"/>'
        )
    for s in sites:
        body, T = bodies.frame_in_body(frames[frame_id[s]])
        out[body].append(f'<site name="{s}" pos="{_v(T.translation)}" quat="{_quat(T.rotation)}" size="0.01"/>')
    return out


def _body_head(
    bodies: _Bodies, j: int, inert: pin.Inertia, name: str, armature: Mapping[str, float], damping: Mapping[str, float]
) -> list[str]:
    """The opening tag, inertial and joint of arm joint ``j``'s body."""
    model = bodies.pin_model
    T = bodies.rel(bodies.owner[model.parents[j]], j)
    mass, Ic = float(inert.mass), np.asarray(inert.inertia)
    if mass < 1e-6:  # MuJoCo needs mass on moving bodies; a negligible one keeps the dynamics
        mass, Ic = 1e-6, np.eye(3) * 1e-9
    kind = joint_kind(model, j)
    jn = bodies.joints[j]
    iq = model.joints[j].idx_q
    lo, hi = model.lowerPositionLimit[iq], model.upperPositionLimit[iq]
    return [
        f'<body name="{name}" pos="{_v(T.translation)}" quat="{_quat(T.rotation)}">',
        f'  <inertial pos="{_v(inert.lever)}" mass="{_f(mass)}" '
        f'fullinertia="{_v([Ic[0, 0], Ic[1, 1], Ic[2, 2], Ic[0, 1], Ic[0, 2], Ic[1, 2]])}"/>',
        f'  <joint name="{jn}" type="{"hinge" if kind.kind == "revolute" else "slide"}" '
        f'axis="{_v(kind.axis)}" range="{_f(lo)} {_f(hi)}" damping="{_f(damping.get(jn, 0.0))}" '
        f'armature="{_f(armature.get(jn, 0.0))}"/>',
    ]


def _worldbody(
    bodies: _Bodies, geoms_of: dict[int, list[str]], armature: Mapping[str, float], damping: Mapping[str, float]
) -> list[str]:
    """The bodies of the arm joints, nested as the kinematic tree, under the world's geoms and sites."""
    model = bodies.pin_model
    inertia = bodies.merged_inertias()
    children: dict[int, list[int]] = {}
    for j in bodies.joints:
        children.setdefault(bodies.owner[model.parents[j]], []).append(j)
    body_name = {}
    for f in model.frames:
        if f.type == pin.FrameType.BODY and f.parentJoint in bodies.joints and f.parentJoint not in body_name:
            body_name[f.parentJoint] = f.name
    lines = [f"    {g}" for g in geoms_of[0]]

    def body(j: int, depth: int) -> None:
        ind = "  " * depth
        name = body_name.get(j, "body_" + bodies.joints[j])
        lines.extend(ind + line for line in _body_head(bodies, j, inertia[j], name, armature, damping))
        lines.extend(f"{ind}  {g}" for g in geoms_of[j])
        for c in children.get(j, []):
            body(c, depth + 1)
        lines.append(f"{ind}</body>")

    for j in children.get(0, []):
        body(j, 2)
    return lines


def mjcf_from_model(
    pin_model: pin.Model,
    arm_joints: Sequence[str],
    capsules: Sequence[Capsule],
    capsule_arm: Sequence[int],
    sites: Sequence[str],
    q_reference: np.ndarray,
    *,
    name: str = "robot",
    armature: Mapping[str, float] | None = None,
    damping: Mapping[str, float] | None = None,
    timestep: float = 0.001,
) -> str:
    """A MuJoCo scene of the arms: bodies per arm joint with merged inertias, the capsules, sites and motors.

    Args:
        pin_model: The robot's Pinocchio model.
        arm_joints: The joints that move in the simulation; every other joint is held at ``q_reference``.
        capsules: The collision capsules (link frames).
        capsule_arm: For each capsule, the index of its arm (arms collide only with each other).
        sites: Frame names to mark with a site (the flanges).
        q_reference: The full Pinocchio configuration of the joints that belong to no arm.
        name: The model's name.
        armature: Reflected rotor inertia per joint name [kg m^2] (default 0).
        damping: Viscous damping per joint name [N m s/rad] (default 0).
        timestep: The simulation step [s].

    Returns:
        The scene as MJCF text.
    """
    bodies = _Bodies.build(pin_model, arm_joints, q_reference)
    geoms_of = _geoms_and_sites(bodies, capsules, capsule_arm, sites)
    lines = [
        f"<!-- Built by lac_casadi from {name}'s model: arm joints, merged inertias, fitted capsules. -->",
        f'<mujoco model="{name}">',
        '  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>',
        f'  <option timestep="{_f(timestep)}" integrator="implicitfast" gravity="0 0 -9.81"/>',
        "  <worldbody>",
        '    <light name="top" pos="0 0 3" dir="0 0 -1" directional="true"/>',
    ]
    lines += _worldbody(bodies, geoms_of, armature or {}, damping or {})
    lines += ["  </worldbody>", "  <actuator>"]
    for j, jn in bodies.joints.items():
        e = float(pin_model.effortLimit[pin_model.joints[j].idx_v])
        rng = f' ctrlrange="{_f(-e)} {_f(e)}"' if np.isfinite(e) and e > 0 else ""
        lines.append(f'    <motor name="{jn}" joint="{jn}"{rng}/>')
    lines += ["  </actuator>", "</mujoco>", ""]
    return "\n".join(lines)
