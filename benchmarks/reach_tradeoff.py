"""At an out-of-reach target, tracking and manipulability trade against each other: how far, and who sets it?

Two measurements on one scenario (default ``reach``):

1. **Reachability of the final target.** The closest the arm's flange can come to the last
   target position with its orientation held exactly at the target's, within the joint bounds
   (Ipopt from several starts, the other arm held). A positive distance means no controller can
   track the target there: the arm ends stretched, near the singularity at the edge of its reach.
2. **The weight sweep.** The scenario under ``none`` and under the planner with the manipulability
   weight w2 scaled, every other weight the scenario's. For each run: the smallest mu, the flange
   error maxima and their ratio to ``none`` (the task-integrity rule: at most max(1.2 x none,
   none + 1 mm) in position, the same with 1 mrad in orientation).

    python benchmarks/reach_tradeoff.py [--scenario reach] [--w2 1e-3,1e-2,1e-1,0.3,1,3] [--modes horizon,rti]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import casadi as ca
import numpy as np

from lac_casadi import SymbolicModel, load_robot
from lac_casadi.robots.model import RobotModel
from lac_casadi.sim.simulate import RunSettings, simulate
from lac_casadi.tasks.scenarios import Scenario, load_scenario


def closest_reach(robot: RobotModel, scenario: Scenario, arm: str, starts: int = 8) -> tuple[float, np.ndarray]:
    """The smallest flange distance [m] to ``arm``'s final target position with its orientation held, and where."""
    p_all, R_all, _ = scenario.trajectory.sample(scenario.duration)
    index = [a.name for a in robot.arms].index(arm)
    p_t, R_t = np.asarray(p_all[index]), np.asarray(R_all[index])
    fk = SymbolicModel(robot).flange_pose(arm)
    cols = robot.arm_slice(arm)
    rng = np.random.default_rng(0)
    best, where = np.inf, p_t
    for k in range(starts):
        opti = ca.Opti()
        q_arm = opti.variable(cols.stop - cols.start)
        q = ca.vertcat(
            ca.DM(scenario.q_init[: cols.start]), q_arm, ca.DM(scenario.q_init[cols.stop :])
        )  # the other arm held
        p, R = fk(q)
        opti.minimize(ca.sumsqr(p - p_t))
        E = ca.mtimes(R_t.T, R)  # R_t^T R = I: three equations (its skew part), the angle kept below 60 deg
        opti.subject_to(ca.vertcat(E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]) == 0)
        opti.subject_to(ca.trace(E) >= 2.0)
        opti.subject_to(opti.bounded(robot.lower[cols], q_arm, robot.upper[cols]))
        start = scenario.q_init[cols] if k == 0 else rng.uniform(robot.lower[cols], robot.upper[cols])
        opti.set_initial(q_arm, start)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": 500})
        try:
            sol = opti.solve()
        except RuntimeError:  # this start did not converge; the others stand
            continue
        dist = float(np.sqrt(sol.value(ca.sumsqr(p - p_t))))
        if dist < best:
            best, where = dist, np.asarray(sol.value(p)).ravel()
    return best, where


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="reach")
    ap.add_argument("--arm", default="left", help="the arm whose target is pushed out (reach: left)")
    ap.add_argument("--w2", default="1e-3,1e-2,1e-1,0.3,1,3", help="manipulability weights to run")
    ap.add_argument("--modes", default="horizon,rti")
    args = ap.parse_args()
    robot = load_robot()
    sc = load_scenario(args.scenario, robot=robot)

    dist, where = closest_reach(robot, sc, args.arm)
    p_t = np.asarray(sc.trajectory.sample(sc.duration)[0][[a.name for a in robot.arms].index(args.arm)])
    at = ", ".join(f"{1e3 * v:.1f}" for v in where)
    target = ", ".join(f"{1e3 * v:.1f}" for v in p_t)
    print(f"{args.scenario}: the {args.arm} flange's final target ({target}) mm, orientation held:")
    print(f"closest reachable flange position ({at}) mm, {1e3 * dist:.1f} mm from the target\n")

    settings = RunSettings(mode="none", duration=sc.duration, horizon=10, lac_rate=sc.lac_rate)
    base = simulate(robot, sc.trajectory, sc.q_init, settings, weights=sc.weights, gains=sc.gains).metrics
    pos0, ori0 = base["position_max_m"], base["orientation_max_rad"]
    print("| mode | w2 | min mu | pos max [mm] | ori max [mrad] | pos / none | ori / none | task rule | mu >= none |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- |")
    print(f"| none | - | {base['min_mu']:.4f} | {1e3 * pos0:.2f} | {1e3 * ori0:.2f} | 1.00 | 1.00 | - | - |")
    for mode in args.modes.split(","):
        for w2 in (float(v) for v in args.w2.split(",")):
            weights = replace(sc.weights, manipulability=w2)
            m = simulate(
                robot, sc.trajectory, sc.q_init, replace(settings, mode=mode), weights=weights, gains=sc.gains
            ).metrics
            pos, ori = m["position_max_m"], m["orientation_max_rad"]
            rule = "met" if pos <= max(1.2 * pos0, pos0 + 1e-3) and ori <= max(1.2 * ori0, ori0 + 1e-3) else "missed"
            kept = "yes" if m["min_mu"] >= base["min_mu"] else "no"
            print(
                f"| {mode} | {w2:g} | {m['min_mu']:.4f} | {1e3 * pos:.2f} | {1e3 * ori:.2f} | {pos / pos0:.3f} | "
                f"{ori / ori0:.3f} | {rule} | {kept} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
