"""Shared fixtures: the bundled robot, its symbolic model and its MuJoCo scene."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from lac_casadi import SymbolicModel, load_robot


@pytest.fixture(scope="session")
def robot():
    return load_robot()


@pytest.fixture(scope="session")
def sym(robot):
    return SymbolicModel(robot)


@pytest.fixture(scope="session")
def mj_model(robot):
    return mujoco.MjModel.from_xml_path(str(robot.mjcf_path))


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


def mj_index(mj_model, robot):
    """MuJoCo qpos and dof addresses of the robot's arm joints, in the project's joint order."""
    ids = [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.joint_names]
    assert min(ids) >= 0, "every arm joint must exist in the MJCF"
    return np.array([mj_model.jnt_qposadr[i] for i in ids]), np.array([mj_model.jnt_dofadr[i] for i in ids])
