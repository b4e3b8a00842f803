"""The simulated scene: the robot's MJCF in MuJoCo, its arm joints and motors, the capsule pairs and the bar."""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from ..errors import InputError, SpecError
from ..robots.model import RobotModel

__all__ = ["Scene", "SceneEdit", "grasp_bar", "scene_model"]

# f(model): changes the compiled MuJoCo model in place before a run reads it (a measurement's
# edit: zero joint damping or armature, no actuator limits, another timestep, ...).
SceneEdit = Callable[[mujoco.MjModel], None]


def scene_model(robot: RobotModel, attach_bar: bool = False, edit: SceneEdit | None = None) -> mujoco.MjModel:
    """The MuJoCo model a run simulates: the robot's MJCF, with the bar parked unless it is attached.

    A parked bar keeps its place (gravity compensated, its contacts off) instead of resting on
    the floor through four contacts, which cost about 30 % of each ``mj_step``; it touches
    nothing, so the arms move exactly as beside a resting bar. ``edit``, when given, then
    changes the compiled model in place (before any ``MjData`` of it exists).
    """
    spec = mujoco.MjSpec.from_file(str(robot.mjcf_path))
    bar = spec.body("bar")
    if bar is not None and not attach_bar:
        bar.gravcomp = 1.0
        for geom in bar.geoms:
            geom.contype = geom.conaffinity = 0
    m = spec.compile()
    if edit is not None:
        edit(m)
    return m


def grasp_bar(m: mujoco.MjModel, d: mujoco.MjData, robot: RobotModel) -> None:
    """Place the bar on the left grasp pose and activate both grasp welds.

    Raises:
        SpecError: The MJCF has no body ``bar``.
    """
    bar = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "bar")
    if bar < 0:
        raise SpecError("the MJCF has no body 'bar'")
    weld = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"{robot.arms[0].name}_grasp")
    flange = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, robot.arms[0].flange_frame)
    rel_pos, rel_quat = m.eq_data[weld, 3:6], m.eq_data[weld, 6:10]
    R_world_flange = d.xmat[flange].reshape(3, 3)
    R_flange_bar = np.zeros(9)
    mujoco.mju_quat2Mat(R_flange_bar, rel_quat)
    pos = d.xpos[flange] + R_world_flange @ rel_pos
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (R_world_flange @ R_flange_bar.reshape(3, 3)).ravel())
    adr = m.jnt_qposadr[m.body_jntadr[bar]]
    d.qpos[adr : adr + 3] = pos
    d.qpos[adr + 3 : adr + 7] = quat
    for arm in robot.arms:
        e = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"{arm.name}_grasp")
        d.eq_active[e] = 1
    mujoco.mj_forward(m, d)


class Scene:
    """The MuJoCo model and data of one run, at rest at ``q_init``, and the indices the loops use.

    Args:
        robot: The robot (its ``mjcf_path`` is simulated).
        q_init: Initial configuration (nq,) [rad], already checked.
        attach_bar: Place the bar between the flanges and activate the grasp welds.
        scene_edit: Changes the MuJoCo model in place before anything reads it (its
            timestep becomes the run's control step), or ``None``.

    Attributes:
        m, d: MuJoCo model and data.
        qadr, vadr, act: qpos, qvel and actuator indices of the arm joints, in joint order.
        pair_geoms: ``(geom, geom)`` ids of the robot's capsule pairs present in the MJCF.
        dt: The simulation step [s].

    Raises:
        InputError: The robot has no MuJoCo scene.
        SpecError: The MJCF lacks a motor for an arm joint, or the bar when ``attach_bar``.
    """

    def __init__(
        self, robot: RobotModel, q_init: np.ndarray, attach_bar: bool = False, scene_edit: SceneEdit | None = None
    ) -> None:
        if robot.mjcf_path is None:
            raise InputError("the robot has no MuJoCo scene (mjcf_path); give a robot loaded from a description")
        m = self.m = scene_model(robot, attach_bar, scene_edit)
        d = self.d = mujoco.MjData(m)
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.joint_names]
        self.qadr = np.array([m.jnt_qposadr[j] for j in jids])
        self.vadr = np.array([m.jnt_dofadr[j] for j in jids])
        self.act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in robot.joint_names])
        if np.any(self.act < 0):
            raise SpecError("the MJCF lacks a motor for every arm joint")
        d.qpos[self.qadr] = q_init
        mujoco.mj_forward(m, d)
        self.dt = float(m.opt.timestep)
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise InputError(f"the MuJoCo timestep is {self.dt!r} s (after scene_edit); it must be > 0")
        geom = {c.name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, c.name) for c in robot.capsules}
        self.pair_geoms = [
            (geom[p.names[0]], geom[p.names[1]]) for p in robot.pairs if min(geom[n] for n in p.names) >= 0
        ]
        self._bar_weld = self._bar_body = -1
        if attach_bar:
            grasp_bar(m, d, robot)
            self._bar_weld = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"{robot.arms[0].name}_grasp")
            self._bar_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "bar")
        self._bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        self._fromto = np.zeros(6)

    @property
    def holds_bar(self) -> bool:
        """Whether the flanges hold the bar (its grasp welds are active)."""
        return self._bar_weld >= 0

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the arm joints' (q [rad], dq [rad/s])."""
        return self.d.qpos[self.qadr].copy(), self.d.qvel[self.vadr].copy()

    def diverged(self, q: np.ndarray, dq: np.ndarray) -> bool:
        """The state is non-finite, or MuJoCo reset it because its accelerations blew up."""
        finite = np.all(np.isfinite(q)) and np.all(np.isfinite(dq))
        return not finite or self.d.warning[self._bad_qacc].number > 0

    def distances(self) -> tuple[float, list[np.ndarray]]:
        """The smallest capsule pair distance [m] (``inf`` without pairs) and each pair's closest segment (6,)."""
        dist, segments = np.inf, []
        for g1, g2 in self.pair_geoms:
            dist = min(dist, mujoco.mj_geomDistance(self.m, self.d, g1, g2, 1.0, self._fromto))
            segments.append(self._fromto.copy())
        return dist, segments

    def bar_force(self) -> float:
        """The squeeze between the arms [N]: the left grasp weld's translational force along the bar's axis."""
        d = self.d
        rows = np.flatnonzero(
            (d.efc_type[: d.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (d.efc_id[: d.nefc] == self._bar_weld)
        )[:3]
        axis = d.xmat[self._bar_body].reshape(3, 3)[:, 0]
        return float(d.efc_force[rows] @ axis) if len(rows) == 3 else 0.0
