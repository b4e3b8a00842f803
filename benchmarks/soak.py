"""Soak: a long realtime run on random reachable targets; memory, solve-time drift and joint limits.

    python benchmarks/soak.py [--minutes 10] [--horizon 10]

Uses the generated RTI solver (built first if needed) in --realtime mode.
"""

from __future__ import annotations

import argparse
import sys

from lac_casadi.codegen import generate
from lac_casadi.experiments.bench_motion import HOME, dual_arm
from lac_casadi.experiments.reliability import soak
from lac_casadi.robots import load_robot
from lac_casadi.sim.simulate import RunSettings, planner_problem


def run(minutes: float, horizon: int, seed: int = 0) -> dict:
    """The soak's figures (:func:`~lac_casadi.experiments.reliability.soak`) from the home pose."""
    robot = load_robot()
    generate(planner_problem(robot, RunSettings(horizon=horizon)), "rti", progress=False, log=False)
    return soak(robot, dual_arm(HOME), 60.0 * minutes, seed=seed, horizon=horizon)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="simulated minutes (default 10)")
    ap.add_argument("--horizon", type=int, default=10)
    args = ap.parse_args()
    out = run(args.minutes, args.horizon)
    for k, v in out.items():
        print(f"{k:<24} {v:.4g}" if isinstance(v, float) else f"{k:<24} {v}")
    ok = out["limit_violations"] == 0 and out["nan_states"] == 0 and out["memory_growth"] < 0.05
    print("soak:", "pass" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
