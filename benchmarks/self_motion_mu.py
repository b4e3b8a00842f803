"""Is a run's smallest manipulability set by its flange pose, or by its nullspace?

For each scenario and mode the script simulates the run as ``compare`` does, finds the logged step
with the smallest manipulability mu = sigma_min / sigma_max (either arm), and scans that arm's
self-motion manifold at the flange pose of that step: it steps along the nullspace of the arm's
6 x 7 Jacobian and projects back onto the pose (Gauss-Newton on the SE(3) error), both ways, within
the joint bounds, until the manifold closes or ends at a bound. The largest mu met there is the best
that nullspace motion from the run's configuration can reach with the flange held at that pose
(another branch of the inverse kinematics, if one exists there, is not reachable without moving the
flange). A run whose mu equals that maximum lost nothing to its nullspace: its mu was set by where
the Cartesian controller put the flange.

    python benchmarks/self_motion_mu.py [--scenarios reach,near_reach,passing] [--modes none,horizon]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from lac_casadi import load_robot
from lac_casadi.robots.model import RobotModel
from lac_casadi.sim.metrics import manipulability
from lac_casadi.sim.simulate import RunSettings, simulate
from lac_casadi.tasks.scenarios import load_scenario


@dataclass(frozen=True)
class ManifoldScan:
    """The self-motion manifold of one arm at one flange pose, as scanned.

    Attributes:
        mu_start: mu at the configuration the scan started from [-].
        mu_max: The largest mu met on the manifold [-].
        q_best: The arm's joints there (7,) [rad].
        path: Joint-space length scanned, both ways together [rad].
        pose_residual: The largest SE(3) error of an accepted point [m, rad].
        closed: The scan came back to its start (the manifold is a loop within the bounds).
    """

    mu_start: float
    mu_max: float
    q_best: np.ndarray
    path: float
    pose_residual: float
    closed: bool


class ArmKinematics:
    """One arm's flange pose, Jacobian and mu, with the other joints held (Pinocchio)."""

    def __init__(self, robot: RobotModel, arm: str) -> None:
        spec = next(a for a in robot.arms if a.name == arm)
        self.model, self.data = robot.pin_model, robot.pin_model.createData()
        self.fid, self.cols = robot.frame_id(spec.flange_frame), robot.arm_slice(arm)
        self.lower, self.upper = robot.lower[self.cols], robot.upper[self.cols]

    def _update(self, q: np.ndarray) -> None:
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)

    def pose(self, q: np.ndarray) -> pin.SE3:
        self._update(q)
        return self.data.oMf[self.fid].copy()

    def jacobian(self, q: np.ndarray, frame=pin.LOCAL) -> np.ndarray:
        self._update(q)
        return pin.getFrameJacobian(self.model, self.data, self.fid, frame)[:, self.cols]

    def mu(self, q: np.ndarray) -> float:
        return float(manipulability(self.jacobian(q, pin.LOCAL_WORLD_ALIGNED)))

    def project(self, q: np.ndarray, target: pin.SE3, tol: float = 1e-11) -> tuple[np.ndarray, float]:
        """q moved (this arm's joints only) onto the flange pose ``target``; and the error left."""
        q = q.copy()
        err = np.inf
        for _ in range(30):
            e = pin.log6(self.pose(q).actInv(target)).vector
            err = float(np.abs(e).max())
            if err < tol:
                break
            q[self.cols] += np.linalg.lstsq(self.jacobian(q), e, rcond=None)[0]
        return q, err


def scan_self_motion(kin: ArmKinematics, q: np.ndarray, step: float = 2e-3, max_path: float = 12.0) -> ManifoldScan:
    """Scan the self-motion manifold through ``q`` (the whole configuration, nq) of ``kin``'s arm."""
    target = kin.pose(q)
    mu0 = kin.mu(q)
    best, q_best, total, worst, closed = mu0, q[kin.cols].copy(), 0.0, 0.0, False
    for sign in (1.0, -1.0):
        qk, path, direction = q.copy(), 0.0, None
        while path < max_path / 2:
            n = np.linalg.svd(kin.jacobian(qk))[2][-1]  # the nullspace direction (7,)
            if direction is None:
                n = sign * n
            elif n @ direction < 0:
                n = -n
            direction = n
            trial = qk.copy()
            trial[kin.cols] += step * n
            trial, err = kin.project(trial, target)
            if err > 1e-8 or np.any(trial[kin.cols] < kin.lower) or np.any(trial[kin.cols] > kin.upper):
                break
            qk, path, worst = trial, path + step, max(worst, err)
            mu = kin.mu(qk)
            if mu > best:
                best, q_best = mu, qk[kin.cols].copy()
            if path > 10 * step and np.linalg.norm(qk[kin.cols] - q[kin.cols]) < step:
                closed = True
                break
        total += path
        if closed:
            break
    return ManifoldScan(mu0, best, q_best, total, worst, closed)


def worst_mu_instant(robot: RobotModel, q_log: np.ndarray) -> tuple[int, str, float]:
    """(logged step, arm, mu) of the smallest mu of either arm over a run's logged q."""
    best = (0, robot.arms[0].name, np.inf)
    for arm in robot.arms:
        kin = ArmKinematics(robot, arm.name)
        mus = np.array([kin.mu(q) for q in q_log])
        k = int(np.argmin(mus))
        if mus[k] < best[2]:
            best = (k, arm.name, float(mus[k]))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="reach,near_reach,passing")
    ap.add_argument("--modes", default="none,horizon")
    args = ap.parse_args()
    robot = load_robot()
    print(
        "| scenario | mode | t [s] | arm | flange at that step [mm] | min mu | max mu at that flange pose | min / max |"
    )
    print("| --- | --- | ---: | --- | --- | ---: | ---: | ---: |")
    for name in args.scenarios.split(","):
        sc = load_scenario(name, robot=robot)
        for mode in args.modes.split(","):
            settings = RunSettings(mode=mode, duration=sc.duration, horizon=10, lac_rate=sc.lac_rate)
            res = simulate(robot, sc.trajectory, sc.q_init, settings, weights=sc.weights, gains=sc.gains)
            k, arm, mu = worst_mu_instant(robot, res.log["q"])
            kin = ArmKinematics(robot, arm)
            scan = scan_self_motion(kin, res.log["q"][k])
            at = ", ".join(f"{1e3 * v:.1f}" for v in kin.pose(res.log["q"][k]).translation)
            print(
                f"| {name} | {mode} | {res.log['t'][k]:.3f} | {arm} | ({at}) | {mu:.4f} | {scan.mu_max:.4f} | "
                f"{mu / scan.mu_max:.3f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
