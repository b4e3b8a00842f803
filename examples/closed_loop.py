"""A short closed-loop run of a bundled scenario: MuJoCo at 1 kHz, the impedance controller and the planner.

Writes metrics.json, log.npz and the plots into the output folder, as ``lac-casadi run`` does.

    python examples/closed_loop.py [--scenario collision] [--mode rti] [--duration 0.3] [--out runs/example]
"""

from __future__ import annotations

import argparse

from lac_casadi.experiments.run import run_scenario


def main(argv: list[str] | None = None) -> int:
    """Run the scenario and print its headline metrics."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="collision", help="bundled scenario name or .toml path")
    ap.add_argument("--mode", default="rti", help="run mode: none, sequential, horizon, rti, mink (default rti)")
    ap.add_argument("--duration", type=float, default=0.3, help="simulated time [s] (default 0.3)")
    ap.add_argument("--out", default="runs/example", help="output folder (default runs/example)")
    ap.add_argument("--generated", action="store_true", help="use (and build) the generated solver")
    args = ap.parse_args(argv)

    run = run_scenario(
        args.scenario, mode=args.mode, duration=args.duration, out=args.out, use_generated=args.generated
    )
    metrics = run.result.metrics
    print(
        f"min inter-arm distance {1e3 * metrics['min_distance_m']:.1f} mm, "
        f"position error max {1e3 * metrics['position_max_m']:.2f} mm, "
        f"failed solves {metrics['failed_solves']}, loop {run.result.loop}"
    )
    print(f"wrote {run.out}")
    return 1 if run.result.stopped_early else 0


if __name__ == "__main__":
    raise SystemExit(main())
