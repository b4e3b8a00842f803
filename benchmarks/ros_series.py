"""The ROS 2 launches against ``run --realtime``: the series of docs/ros.md's table.

Runs, one after another (``uptime`` before each pair),

    lac-casadi run --scenario S --realtime --duration D --out OUT/rt
    lac-casadi run --scenario S --realtime --duration D --deadline-ms 0.8 --out OUT/rt-dl
    lac-casadi ros launch --scenario S --duration D --out OUT/ros-c-i                    (i = 1 .. pairs)
    lac-casadi ros launch --scenario S --duration D --deadline-ms 0.8 --out OUT/ros-d-i

and prints one table row per run (after the bench's machine reference, a fixed Python loop timed
before and after the launches): the minimum distance, the flange errors, the message rates,
the latencies (``ros.json``), the solve times (each plan's solve, wherever it ran:
``metrics.json``'s ``solve_ms_*``), the largest joint difference from the ``run`` of the same
deadline over the run (from the two ``log.npz``), and the counts that explain a difference (clock
slips, late plans rejected, holds, failed and best-effort solves, plans computed from a sample off
the update grid), the plans the planner solved ahead of their samples and the solves ahead it
did not use (solved again from the sample).

``--no-solve-ahead`` passes the same flag to every launch: the planner solves each update once its
sample is in.

    python benchmarks/ros_series.py [--scenario collision] [--duration 3] [--pairs 5] [--out runs/series]
        [--no-solve-ahead]
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np

from lac_casadi.experiments.bench import machine_reference_ms


def lac(*args: str) -> int:
    """``lac-casadi ARGS``, its output discarded; the exit status."""
    return subprocess.run(["lac-casadi", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="collision")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--out", default="runs/series")
    ap.add_argument("--no-solve-ahead", action="store_true", help="the launches' planner solves on each sample")
    args = ap.parse_args()
    out, common = Path(args.out), ["--scenario", args.scenario, "--duration", str(args.duration)]
    on_sample = ["--no-solve-ahead"] if args.no_solve_ahead else []
    deadline = ["--deadline-ms", "0.8"]
    runs = {"rt": ("`run --realtime`", []), "rt-dl": ("`run --realtime --deadline-ms 0.8`", deadline)}
    for name, (_, extra) in runs.items():
        if lac("run", *common, "--realtime", *extra, "--out", str(out / name)):
            raise SystemExit(f"{name} failed")
    # the bench's fixed Python loop: how fast the machine ran (lower is faster)
    print(f"# machine reference before the launches: {machine_reference_ms():.1f} ms")
    launches = []
    for i in range(1, args.pairs + 1):
        print("#", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
        for tag, label, extra in (
            ("c", f"`ros launch` {i}", []),
            ("d", f"`ros launch --deadline-ms 0.8` {i}", deadline),
        ):
            code = lac("ros", "launch", *common, *extra, *on_sample, "--out", str(out / f"ros-{tag}-{i}"))
            launches.append((f"ros-{tag}-{i}", label, "rt" if tag == "c" else "rt-dl", code))
    print("#", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    print(f"# machine reference after the launches: {machine_reference_ms():.1f} ms")
    print()
    print(
        "| | min distance [m] | flange RMS / max error [mm] | `/joint_states` [Hz] | plans [Hz] "
        "| sample to plan, median / p99 [ms] | to the sim, median / p99 [ms] | solve, median / p99 [ms] "
        "| joints from `run`, max [rad] | slips / rejected / holds / failed / best effort / off grid "
        "| solved ahead / unused / applied |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")

    def metrics(name: str) -> dict:
        return json.loads((out / name / "metrics.json").read_text())["metrics"]

    def errors(m: dict) -> str:
        return f"{m['min_distance_m']:.5f} | {1e3 * m['position_rms_m']:.4f} / {1e3 * m['position_max_m']:.4f}"

    for name, (label, _) in runs.items():
        m = metrics(name)
        print(
            f"| {label} | {errors(m)} | - | 100 | - | - | {m['solve_ms_median']:.2f} / - | - "
            f"| - / - / - / {m['failed_solves']} / {m['best_effort_solves']} / - | - |"
        )
    for name, label, ref, code in launches:
        if code != 0 or not (out / name / "metrics.json").exists():
            print(f"| {label} | exit status {code} (see {out / name}) |")
            continue
        m, r = metrics(name), json.loads((out / name / "ros.json").read_text())
        q, q_ref = np.load(out / name / "log.npz")["q"], np.load(out / ref / "log.npz")["q"]
        n = min(len(q), len(q_ref))
        print(
            f"| {label} | {errors(m)} | {r['joint_states_rate_hz']:.0f} | {r['plan_rate_hz']:.1f} "
            f"| {r['latency_sample_to_plan_ms_median']:.2f} / {r['latency_sample_to_plan_ms_p99']:.2f} "
            f"| {r['latency_from_write_ms_median']:.2f} / {r['latency_from_write_ms_p99']:.2f} "
            f"| {m['solve_ms_median']:.2f} / {m['solve_ms_p99']:.2f} | {np.abs(q[:n] - q_ref[:n]).max():.1e} "
            f"| {r['clock_slips']} / {r['plans_rejected']} / {r['plan_holds']} / {m['failed_solves']} / "
            f"{m['best_effort_solves']} / {r.get('plans_off_grid', '-')} "
            f"| {r.get('plans_solved_ahead', '-')} / {r.get('solves_ahead_unused', '-')} / {r['plans_applied']} |"
        )


if __name__ == "__main__":
    main()
