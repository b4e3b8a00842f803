"""Shared fixtures: the bundled robot, its symbolic model and its MuJoCo scene."""

from __future__ import annotations

import coal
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


@pytest.fixture(scope="session")
def problem(sym):
    from lac_casadi.nlp import LacProblem, ProblemConfig

    return LacProblem(sym, ProblemConfig())


# The metric keys of a run, as the runtime issue lists them.
METRIC_KEYS = frozenset(
    {
        "min_distance_m",
        "position_rms_m",
        "position_max_m",
        "orientation_max_rad",
        "min_mu",
        "min_limit_margin_rad",
        "limit_violations",
        "torque_clip_steps",
        "solve_ms_median",
        "solve_ms_p99",
        "failed_solves",
        "best_effort_solves",
        "real_time_factor",
        "qd_velocity_ratio_max",
        "qd_rate_limited_steps",
        "qd_velocity_jump_max",
    }
)

# Test instances (arm-local joint vectors; the right arm mirrors the left).
HOME = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0])
# Flanges in front of the torso, elbows swung inward until the upper arms are
# 2 cm apart (found once by minimising the elbow distance; see tests/test_nlp_solvers.py).
ELBOWS_2CM = np.array([-0.392874, 1.694395, 0.624663, -1.113512, 0.00018, 1.4099, 0.0])
# Elbow almost straight (joint 4 at -3 deg): close to the elbow singularity.
NEAR_SINGULAR = np.radians([10.0, 40.0, 20.0, -3.0, -15.0, 60.0, 0.0])


def mirrored(arm):
    """Dual-arm configuration: the left arm as given, the right arm its mirror image."""
    arm = np.asarray(arm, dtype=float)
    return np.concatenate([arm, arm * np.array([-1, 1, -1, 1, -1, 1, -1])])


def hold_request(problem, q0, shift=None):
    """A request at rest at q0 whose targets are q0's flange poses (plus an optional position shift [m])."""
    p, R = [], []
    for arm in problem.robot.arms:
        pa, Ra = problem.sym.fk(arm.flange_frame)(q0)
        p.append(np.asarray(pa).ravel())
        R.append(np.asarray(Ra))
    p = np.array(p)
    if shift is not None:
        p = p + np.asarray(shift)
    return problem.request(q0, q0, p, np.array(R))


class NanAfter:
    """A trajectory whose target positions turn NaN from ``t_nan`` on (a broken target stream)."""

    def __init__(self, trajectory, t_nan: float = 0.2):
        self.trajectory, self.t_nan, self.duration = trajectory, t_nan, trajectory.duration

    def sample(self, t):
        p, R, v = self.trajectory.sample(t)
        return (p * np.nan, R, v) if t >= self.t_nan else (p, R, v)


# --- an independent reference for capsule distances (coal) ---------------------------


def frame_with_z(u):
    """A rotation whose z axis is the unit vector u."""
    helper = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, u)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(u, x), u])


def coal_distance(a1, b1, r1, a2, b2, r2):
    """Reference: coal's distance between two coal.Capsule shapes placed on the segments."""
    shapes = []
    for a, b, r in ((a1, b1, r1), (a2, b2, r2)):
        a, b = np.asarray(a, float), np.asarray(b, float)
        length = np.linalg.norm(b - a)
        R = frame_with_z((b - a) / length) if length > 0 else np.eye(3)
        shapes.append((coal.Capsule(r, length), coal.Transform3s(R, (a + b) / 2)))
    res = coal.DistanceResult()
    return coal.distance(shapes[0][0], shapes[0][1], shapes[1][0], shapes[1][1], coal.DistanceRequest(), res)
