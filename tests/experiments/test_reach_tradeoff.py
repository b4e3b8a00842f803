"""benchmarks/reach_tradeoff.py: the closest reach at a held orientation, against the spherical wrist's closed form."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin

from lac_casadi.tasks.scenarios import load_scenario

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("reach_tradeoff", ROOT / "benchmarks" / "reach_tradeoff.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _wrist_ball_distance(robot, scenario, arm: str) -> float:
    """How far the flange must stay from the final target with its orientation held, for an arm whose
    wrist centre (joint 6) reaches a ball of radius |joint 2 - joint 6| (straight arm) around joint 2:
    the iiwa's axes 2, 4 and 6 meet its arm's centre line, so joint limits aside that ball is exact."""
    model, data = robot.pin_model, robot.pin_model.createData()
    cols = robot.arm_slice(arm)
    q = scenario.q_init.copy()
    q[cols] = 0.0  # the arm straight up
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    joint = lambda k: data.oMi[model.getJointId(f"{arm}_joint_{k}")].translation  # noqa: E731
    flange = data.oMf[robot.frame_id(robot.arm(arm).flange_frame)]
    wrist_in_flange = flange.rotation.T @ (joint(6) - flange.translation)  # fixed in the flange frame
    radius = np.linalg.norm(joint(6) - joint(2))
    p_all, R_all, _ = scenario.trajectory.sample(scenario.duration)
    index = [a.name for a in robot.arms].index(arm)
    wrist_target = p_all[index] + R_all[index] @ wrist_in_flange
    return max(0.0, np.linalg.norm(wrist_target - joint(2)) - radius)


def test_the_closest_reach_matches_the_wrist_ball(robot):
    script = _script()
    reach = load_scenario("reach", robot=robot)
    expected = _wrist_ball_distance(robot, reach, "left")
    found, where = script.closest_reach(robot, reach, "left", starts=4)
    print(f"reach: closest {1e3 * found:.2f} mm, the wrist ball's bound {1e3 * expected:.2f} mm")
    assert expected > 0.04  # the scenario's final target is out of reach
    assert abs(found - expected) <= 1e-3
    target = reach.trajectory.sample(reach.duration)[0][0]
    assert abs(np.linalg.norm(where - target) - found) <= 1e-9


def test_a_reachable_target_is_reached(robot):
    script = _script()
    collision = load_scenario("collision", robot=robot)
    assert _wrist_ball_distance(robot, collision, "left") == 0.0
    found, _ = script.closest_reach(robot, collision, "left", starts=2)
    assert found <= 1e-5
