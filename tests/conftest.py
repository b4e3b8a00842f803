"""Shared fixtures: the bundled robot, its symbolic model and its MuJoCo scene.

The tests speak DDS (the ROS 2 tests) on loopback only: every participant they create, in this
process and in the node processes they start (which inherit the environment), uses the loopback
interface with unicast discovery to 127.0.0.1, so that nothing is sent to or received from
another machine. A ``CYCLONEDDS_URI`` set by the user is kept (their network is theirs to
configure)."""

from __future__ import annotations

import os

import coal
import mujoco
import numpy as np
import pytest

from lac_casadi import SymbolicModel, load_robot

LOOPBACK_DDS = (
    "<CycloneDDS><Domain Id='any'>"
    "<General><Interfaces><NetworkInterface name='lo'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General>"
    "<Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>60</MaxAutoParticipantIndex>"
    "<Peers><Peer Address='127.0.0.1'/></Peers></Discovery>"
    "</Domain></CycloneDDS>"
)
os.environ.setdefault("CYCLONEDDS_URI", LOOPBACK_DDS)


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
        "deadline_cut_solves",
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


# --- shared by several modules -------------------------------------------------------


@pytest.fixture(scope="session")
def generated_cache(tmp_path_factory):
    """One build cache for the generated solvers of every module that uses it: a build is reused by hash."""
    return tmp_path_factory.mktemp("generated")


# --- why a solve failed ---------------------------------------------------------------

# The reasons a failed LacResult's status may give, by category. A status is "; "-joined parts;
# a sequential solve prefixes each step's part with "step k: ". Each part must match one pattern.
_STATUS_PARTS = {
    "converged": r"Solve_Succeeded|Solved_To_Decrease_Tolerance|Solved_To_Acceptable_Level|"
    r"Search_Direction_Becomes_Too_Small|Optimization terminated successfully|all steps converged",
    "iteration cap": r"Maximum_Iterations_Exceeded|Iteration limit reached|Maximum_CpuTime_Exceeded",
    "infeasible start": r"infeasible: the last command lies outside the joint bounds by .* at joint \w+.*",
    "best effort": r"best effort: position error \S+ m exceeds \S+ m \(target out of reach\?\)",
    "limits violated": r"joint bounds violated by \S+ rad|joint velocity limits violated by \S+ rad per step|"
    r"no step keeps the joint bounds and the velocity limits",
    "non-finite": r"non-finite solution discarded|Non_Finite_Evaluation( \(stage function code \d+\))?|"
    r"Invalid_Number_Detected",
    "invalid input": r"Invalid_Input",
    # a solver that gave up for a reason of its own (gn's C statuses, Ipopt's, SciPy SLSQP's exit modes)
    "solver gave up": r"Line_Search_Failed|QP_Failed \(.*\)|Infeasible|Restoration_Failed|"
    r"Infeasible_Problem_Detected|Diverging_Iterates|Error_In_Step_Computation|Not_Enough_Degrees_Of_Freedom|"
    r"Positive directional derivative for linesearch|Inequality constraints incompatible|"
    r"Singular matrix [EC] in LSQ subproblem|More than 3\*n iterations in LSQ subproblem|"
    r"Rank-deficient equality constraint subproblem HFTI|fatrop_failed \(return code -?\d+\)",
    # a RuntimeError of CasADi inside the solve (Solver.solve: "solver error: <its text>")
    "solver error": r"solver error: .*",
}


def failure_reasons(status: str) -> list[str]:
    """The categories of a failed result's status (``_STATUS_PARTS``), one per part, without "converged".

    Raises AssertionError naming the part that matches no known reason: a failed result must say why.
    """
    import re

    reasons = []
    for part in (p.strip() for p in status.split("; ")):
        part = re.sub(r"^step \d+: ", "", part)
        part = re.sub(r" \(non-finite step \d+\)$", "", part)
        found = [k for k, pattern in _STATUS_PARTS.items() if re.fullmatch(pattern, part)]
        assert found, f"status part {part!r} of {status!r} names no known reason"
        if found[0] != "converged":
            reasons.append(found[0])
    return reasons


def assert_failed_because(res, *allowed: str) -> list[str]:
    """``res`` is a failed result whose status gives a reason, every reason among ``allowed``."""
    assert not res.success, f"expected a failed solve, got success: {res.status}"
    reasons = failure_reasons(res.status)
    assert reasons, f"a failed result must say why; status {res.status!r}"
    assert set(reasons) <= set(allowed), f"reasons {reasons} not among {allowed}: {res.status}"
    return reasons


def coal_pair_distances(robot, q, data=None):
    """Every collision pair's distance [m] from coal, with the capsules placed by Pinocchio's FK."""
    import pinocchio as pin

    data = data if data is not None else robot.pin_model.createData()
    pin.framesForwardKinematics(robot.pin_model, data, robot.full_q(q))
    ends = []
    for cap in robot.capsules:
        M = data.oMf[robot.frame_id(cap.link)]
        ends.append((M.act(np.array(cap.a)), M.act(np.array(cap.b)), cap.radius))
    return np.array([coal_distance(*ends[p.first], *ends[p.second]) for p in robot.pairs])


def pinocchio_manipulability(robot, q, data=None):
    """Each arm's sigma_min / sigma_max of its flange Jacobian, from Pinocchio's Jacobian and numpy's SVD."""
    import pinocchio as pin

    data = data if data is not None else robot.pin_model.createData()
    mu = []
    for arm in robot.arms:
        J = pin.computeFrameJacobian(
            robot.pin_model, data, robot.full_q(q), robot.frame_id(arm.flange_frame), pin.LOCAL_WORLD_ALIGNED
        )[:, robot.v_index[robot.arm_slice(arm.name)]]
        s = np.linalg.svd(J, compute_uv=False)
        mu.append(s[-1] / s[0])
    return np.array(mu)
