"""benchmarks/self_motion_mu.py: the self-motion scan keeps the flange pose and finds the manifold's
best manipulability, from either end of the manifold and against a constrained optimiser."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
from conftest import HOME, mirrored
from scipy.optimize import minimize

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("self_motion_mu", ROOT / "benchmarks" / "self_motion_mu.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


def test_the_scan_keeps_the_pose_and_finds_the_best_mu_on_the_manifold(robot):
    script = _script()
    kin = script.ArmKinematics(robot, robot.arms[0].name)
    home = mirrored(HOME)
    # a start elsewhere on HOME's manifold: the shoulder turned, the flange put back on HOME's pose
    shifted = home.copy()
    shifted[kin.cols.start] += 1.0
    q, err = kin.project(shifted, kin.pose(home))
    assert err <= 1e-10 and np.linalg.norm(q - home) > 0.1
    scan = script.scan_self_motion(kin, q)
    assert scan.mu_start < kin.mu(home) <= scan.mu_max * (1 + 1e-6)  # HOME is on it, and the scan passes it
    assert scan.pose_residual <= 1e-8 and scan.path > 1.0
    assert scan.mu_max >= scan.mu_start and scan.mu_start == kin.mu(q)
    best = q.copy()
    best[kin.cols] = scan.q_best
    assert np.abs(pin.log6(kin.pose(best).actInv(kin.pose(q))).vector).max() <= 1e-8  # the same flange pose
    assert kin.mu(best) == scan.mu_max
    # from the best point the scan meets the same maximum: it covers the manifold, not a neighbourhood
    again = script.scan_self_motion(kin, best)
    assert abs(again.mu_max - scan.mu_max) <= 1e-4 * scan.mu_max, (again.mu_max, scan.mu_max)
    # a constrained optimiser (SLSQP, the pose as an equality) started along the manifold does no better
    target = kin.pose(q)

    def on_pose(x):
        qx = q.copy()
        qx[kin.cols] = x
        return pin.log6(kin.pose(qx).actInv(target)).vector

    def neg_mu(x):
        qx = q.copy()
        qx[kin.cols] = x
        return -kin.mu(qx)

    found = []
    for start in (q[kin.cols], scan.q_best):
        res = minimize(neg_mu, start, method="SLSQP", constraints=[{"type": "eq", "fun": on_pose}],
                       bounds=list(zip(kin.lower, kin.upper)), options={"maxiter": 200, "ftol": 1e-12})  # fmt: skip
        if np.abs(on_pose(res.x)).max() <= 1e-8:
            found.append(-res.fun)
    assert found and max(found) <= scan.mu_max * (1 + 2e-3), (found, scan.mu_max)
