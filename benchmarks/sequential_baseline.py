"""The method's Algorithm 1 as a baseline: sequential SLSQP on the bench rollout and the bundled scenarios.

Runs the sequential formulation with each smoothing term (the method's f5, whose greedy recursion
diverges, and the stable acceleration term, the default) on the bench's kinematic rollout and in
closed loop on every bundled scenario, and writes a markdown table (with the command that produced
it) and the rows as JSON.

    python benchmarks/sequential_baseline.py [--scenarios collision,...] [--methods slsqp]
        [--smoothings acceleration,jerk] [--updates 200] [--workers 2] [--out docs/results/sequential.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shlex
import sys
import time
from pathlib import Path

from lac_casadi.experiments.sequential import format_sequential_table, sequential_rows
from lac_casadi.tasks.scenarios import list_scenarios


def _split(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default=",".join(list_scenarios()))
    ap.add_argument("--methods", default="slsqp")
    ap.add_argument("--smoothings", default="acceleration,jerk")
    ap.add_argument("--updates", type=int, default=200, help="updates of the bench rollout")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="docs/results/sequential.md")
    args = ap.parse_args()
    t0 = time.perf_counter()
    rows = sequential_rows(_split(args.scenarios), _split(args.methods), _split(args.smoothings), args.updates,
                           args.workers)  # fmt: skip
    wall = time.perf_counter() - t0
    command = "python benchmarks/sequential_baseline.py " + shlex.join(sys.argv[1:])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    text = f"""# The method's Algorithm 1: the sequential formulation, stepped greedily

Produced by `{command.strip()}` in {wall:.0f} s on {platform.machine()} ({platform.python_version()}).

*ok* is the share of updates that succeeded: neither a failed solve nor a best-effort plan (a
converged plan more than `pose_tolerance` = 1 cm off a target). The bench rollout is the
kinematic rollout of `lac-casadi bench` (each plan's first step executed exactly); the scenarios
run in closed loop (MuJoCo, the Python loop, the default controller) in mode `sequential`.
*smoothing* is `ProblemConfig.sequential_smoothing`: `jerk` is the method's f5 as printed, whose
greedy recursion has roots outside the unit circle; `acceleration` is the stable term that
replaces it (docs/nlp.md). Solve times are of the whole `solve()` call on this machine.

{format_sequential_table(rows)}
"""
    out.write_text(text)
    out.with_suffix(".json").write_text(json.dumps([dataclasses.asdict(r) for r in rows], indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
