"""The reliability campaign, in full: fuzzed inputs, 100 external pushes, injected faults, budget, soak.

    python benchmarks/reliability.py [--soak-minutes 10] [--pushes 100]

Prints one table: cases tried, crashes, limit violations, NaN states, worst
recovery time and memory growth. The short versions of each part are in the
test suite (tests/test_fuzz.py, tests/test_reliability.py).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def fuzz() -> dict:
    """The fuzz suite in a subprocess; a crash is any failing test."""
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", str(ROOT / "tests" / "test_fuzz.py")],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    m = re.search(r"fuzz cases: (\d+)", proc.stdout)
    failed = re.search(r"(\d+) failed", proc.stdout)
    return {"cases": int(m.group(1)) if m else 0, "crashes": int(failed.group(1)) if failed else proc.returncode}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--soak-minutes", type=float, default=10.0)
    ap.add_argument("--pushes", type=int, default=100, help="pushes in all, half on collision, half on bar")
    args = ap.parse_args()

    from lac_casadi.codegen import generate
    from lac_casadi.experiments.reliability import fault_run, push_run
    from lac_casadi.robots import load_robot
    from lac_casadi.sim.simulate import RunSettings, planner_problem, simulate
    from lac_casadi.tasks.scenarios import load_scenario

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import soak as soak_script

    robot = load_robot()
    generate(planner_problem(robot, RunSettings(horizon=10)), "rti", progress=False, log=False)
    rows = []  # (part, cases, crashes, limit violations, NaN states, worst recovery [s], memory growth, note)
    t0 = time.perf_counter()

    f = fuzz()
    rows.append(("fuzzed inputs", f["cases"], f["crashes"], "-", "-", "-", "-", "every entry point"))
    print(f"fuzz done ({time.perf_counter() - t0:.0f} s)", flush=True)

    per_run, total = 10, 0
    for name in ("collision", "bar"):
        sc = load_scenario(name, robot=robot)
        worst, viol, nans, unrec, stops = 0.0, 0, 0, 0, 0
        n_runs = max(1, args.pushes // 2 // per_run)
        for k in range(n_runs):
            out = push_run(robot, sc, per_run, seed=100 * k + len(name))
            worst, viol, nans = (
                max(worst, out["worst_recovery_s"]),
                viol + out["limit_violations"],
                nans + out["nan_states"],
            )
            unrec += out["unrecovered"]
            stops += out["stopped_early"] is not None
            total += out["pushes"]
        rows.append(
            (
                f"pushes on {name} (<= 50 N, 50-300 ms)",
                n_runs * per_run,
                stops,
                viol,
                nans,
                f"{worst:.2f}",
                "-",
                f"{unrec} not within 1 cm after 2 s",
            )
        )
        print(f"pushes on {name} done ({time.perf_counter() - t0:.0f} s)", flush=True)

    sc = load_scenario("collision", robot=robot)
    base = simulate(
        robot,
        sc.trajectory,
        sc.q_init,
        RunSettings(duration=sc.duration, mode="rti"),
        weights=sc.weights,
        gains=sc.gains,
    ).metrics
    for rate in (0.1, 0.5):
        for kind in ("fail", "nan", "overrun"):
            out = fault_run(robot, sc, rate, kind, seed=7)
            caught = out["failed_solves"] == out["injected_faults"]
            rows.append(
                (
                    f"injected {kind} faults, {int(100 * rate)} %",
                    out["updates"],
                    int(out["stopped_early"] is not None),
                    out["limit_violations"],
                    out["nan_q_d"],
                    "-",
                    "-",
                    f"{out['injected_faults']} injected, {'all' if caught else 'NOT all'} caught; flange error "
                    f"{1e3 * out['position_max_m']:.1f} mm (no faults {1e3 * base['position_max_m']:.1f}), "
                    f"min distance {1e3 * out['min_distance_m']:.1f} mm ({1e3 * base['min_distance_m']:.1f})",
                )
            )
    print(f"faults done ({time.perf_counter() - t0:.0f} s)", flush=True)

    budget = simulate(
        robot,
        sc.trajectory,
        sc.q_init,
        RunSettings(duration=1.0, mode="rti", budget_ms=1e-3),
        weights=sc.weights,
        gains=sc.gains,
    )
    rows.append(
        (
            "budget 0.001 ms (every update cut)",
            len(budget.log["solve_ms"]),
            int(budget.stopped_early is not None),
            budget.metrics["limit_violations"],
            int(not (budget.log["q_d"] == sc.q_init).all()),
            "-",
            "-",
            f"{budget.metrics['failed_solves']} cut, start plan kept",
        )
    )

    s = soak_script.run(args.soak_minutes, 10)
    rows.append(
        (
            f"soak {args.soak_minutes:g} min realtime (random targets)",
            s["updates"],
            s["nan_states"],
            s["limit_violations"],
            s["nan_states"],
            "-",
            f"{100 * s['memory_growth']:+.1f} %",
            f"solve median {s['solve_ms_median_first']:.2f} -> {s['solve_ms_median_last']:.2f} ms; "
            f"RSS {s['rss_mb_after_warmup']:.0f} -> {s['rss_mb_end']:.0f} MB; "
            f"{s['failed_solves']} failed solves kept the last plan",
        )
    )
    print(f"soak done ({time.perf_counter() - t0:.0f} s)\n", flush=True)

    head = ("part", "cases", "crashes", "limit violations", "NaN states", "worst recovery s", "memory growth", "notes")
    print("| " + " | ".join(head) + " |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    for r in rows:
        print("| " + " | ".join(str(x) for x in r) + " |")
    bad = (
        sum(int(r[2]) for r in rows)
        + sum(int(r[3]) for r in rows if r[3] != "-")
        + sum(int(r[4]) for r in rows if r[4] != "-")
    )
    print(f"\ncrashes + limit violations + NaN states: {bad}")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
