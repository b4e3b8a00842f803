"""Soak: a long run with realtime scheduling on random reachable targets; memory, solve-time drift, joint limits.

    python benchmarks/soak.py [--minutes 10] [--horizon 10] [--json PATH]

Plans with the generated gn-rti solver of mode ``rti`` (built first if needed). The minutes are
simulated minutes; ``realtime`` applies each plan only after its measured solve time, it does
not pace the run to the wall clock (the wall time is printed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lac_casadi.codegen import generate
from lac_casadi.experiments.bench_motion import HOME, dual_arm
from lac_casadi.experiments.reliability import soak
from lac_casadi.robots import load_robot
from lac_casadi.sim.simulate import RunSettings, planner_problem


def run(minutes: float, horizon: int, seed: int = 0) -> dict:
    """The soak's figures (:func:`~lac_casadi.experiments.reliability.soak`) from the home pose."""
    robot = load_robot()
    generate(planner_problem(robot, RunSettings(horizon=horizon)), "gn-rti", progress=False, log=False)
    return soak(robot, dual_arm(HOME), 60.0 * minutes, seed=seed, horizon=horizon, build_generated=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="simulated minutes (default 10)")
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = ap.parse_args()
    out = run(args.minutes, args.horizon)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    for k, v in out.items():
        print(f"{k:<24} {v:.4g}" if isinstance(v, float) else f"{k:<24} {v}")
    ok = (
        out["stopped_early"] is None
        and out["limit_violations"] == 0
        and out["nonfinite_log_rows"] == 0
        and out["memory_growth"] < 0.05
    )
    print("soak:", "pass" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
