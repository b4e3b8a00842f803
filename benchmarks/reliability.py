"""The reliability campaign, in full: fuzzed inputs, external pushes, injected faults, a cut time budget, a soak.

    python benchmarks/reliability.py [--soak-minutes 10] [--pushes 100] [--out docs/results/reliability]

Prints one table; with ``--out PATH`` also writes it to PATH.md (the command line at the top)
and the figures to PATH.json. What each column counts is in ``LEGEND``. The short versions of
each part are in the test suite (tests/test_fuzz.py, tests/experiments/test_reliability.py).

The fuzz runs tests/test_fuzz.py in a pytest subprocess with this file loaded as a plugin
(``-p reliability``): it replaces the fuzz's ``run_case`` by one that records a crash (any
exception other than a ``LacError`` with a message) with its text, one per case, and goes on
with the next case, where the test alone stops at the first.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
# The plugin's output file, named by the campaign in the pytest subprocess's environment.
FUZZ_REPORT_ENV = "LAC_RELIABILITY_FUZZ_REPORT"
PER_RUN = 10  # pushes per push run (one every 2.5 s)

HEAD = (
    "part",
    "cases",
    "crashes",
    "runs stopped early",
    "steps beyond a joint limit",
    "non-finite log rows",
    "solves converged / cap reached / failed",
    "worst recovery [s]",
    "min distance [m], sampled",
    "memory growth",
    "notes",
)
LEGEND = """\
What each column counts:

- **cases**: what the part tried: fuzzed inputs (one call of an entry point each), pushes, or
  look-ahead updates (one solve each).
- **crashes**: exceptions other than a `LacError` with a message. The fuzz counts one per
  crashing case; the other parts one per run that raised (the campaign records it and goes on).
- **runs stopped early**: runs that ended before their duration because the state diverged or
  the controller's torques went non-finite.
- **steps beyond a joint limit**: control steps (1 kHz, every step of every run) with a joint
  beyond its position limit.
- **non-finite log rows**: rows of the runs' time-series logs with a NaN or an infinity in q,
  q_d or tau. The logs keep every control step, except the soak's, which keeps one in 100.
- **solves converged / cap reached / failed**: every solve of the planner's solver, before any
  injected fault (the notes name the solver). Mode `rti` plans with `gn-rti`: one Gauss-Newton
  step per update by design. Such a solve succeeds when the step was taken (the QP solved, every
  evaluation finite, the plan inside the joint bounds and velocity limits), so reaching its
  one-step iteration cap is a completed RTI step, not a failure; it is *converged* when that step
  moved no joint by more than `gn`'s step tolerance ({step_tol:g} rad), and *cap reached*
  otherwise. (The in-process `rti`, CasADi's sqpmethod with one step, reports the cap in its
  status.) *failed*: the solves the loop discarded for the solver's own reasons.
- **worst recovery**: the longest time from the end of a push until the flange error stays
  below 1 cm (until the next push).
- **min distance**: the smallest capsule pair distance, sampled every `RunSettings.distance_every`
  = {distance_every} control steps (metrics.json's `min_distance_m`), not at every step.
- **memory growth**: the soak's process RSS after its run over the RSS after a warm-up run one
  tenth as long, both with the run's arrays freed and the C heap trimmed (in a process of its own).
"""


# --- the fuzz, and the pytest plugin it runs with ---------------------------------------------------


def guarded(fn: Callable[[], Any]) -> tuple[Any, str | None]:
    """``(fn(), None)``, or ``(None, text)`` when ``fn`` raised anything but a ``LacError`` (a crash)."""
    from lac_casadi.errors import LacError

    try:
        return fn(), None
    except LacError:
        raise
    except Exception as exc:  # noqa: BLE001 - the crash boundary of one case or run: recorded with its
        # text and counted as a crash, so one crash does not hide the cases after it
        return None, f"{type(exc).__name__}: {exc}"[:300]


def _recording_run_case(module: Any, crashes: list[dict], hangs: list[dict]) -> Callable:
    """tests/test_fuzz.py's ``run_case``, with a crash recorded (``COUNTS[(kind, "crash")]``) instead of
    raised, and a case slower than the fuzz's ``HANG_S`` recorded as a hang."""
    from lac_casadi.errors import LacError

    def run_case(kind: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()

        def case() -> tuple[str, Any]:
            try:
                return "result", fn()
            except LacError as exc:
                if not str(exc).strip():
                    return "crash", f"LacError without a message ({type(exc).__name__})"
                return "LacError", None

        value, crash = guarded(case)
        outcome, out = ("crash", crash) if crash is not None else value
        if outcome == "crash":
            crashes.append({"kind": kind, "error": out})
            out = None
        module.COUNTS[(kind, outcome)] += 1
        dt = time.perf_counter() - t0
        module.SLOWEST[kind] = max(module.SLOWEST.get(kind, 0.0), dt)
        if dt >= module.HANG_S:
            hangs.append({"kind": kind, "seconds": dt})
        return out

    return run_case


_CRASHES: list[dict] = []
_HANGS: list[dict] = []
_FUZZ_MODULES: list[Any] = []


def pytest_collection_modifyitems(session: Any, config: Any, items: list) -> None:
    """pytest hook: the fuzz module's ``run_case`` records crashes (see the module notes)."""
    for module in {item.module for item in items if hasattr(item, "module")}:
        if hasattr(module, "run_case") and hasattr(module, "COUNTS"):
            module.run_case = _recording_run_case(module, _CRASHES, _HANGS)
            _FUZZ_MODULES.append(module)


def pytest_sessionfinish(session: Any, exitstatus: int) -> None:
    """pytest hook: the fuzz's cases by outcome, its crashes and pytest's own counts, as JSON."""
    path = os.environ.get(FUZZ_REPORT_ENV)
    if not path:
        return
    counts: Counter = Counter()
    for module in _FUZZ_MODULES:
        for (_, outcome), n in module.COUNTS.items():
            counts[outcome] += n
    # every case ends in exactly one of these; the fuzz's other COUNTS keys count something else
    # (the CLI fuzz adds ("cli", "exit <code>") for each of its cases besides its outcome)
    outcomes = {k: counts[k] for k in ("result", "LacError", "crash") if counts[k]}
    report = {
        "cases": sum(outcomes.values()),
        "by_outcome": outcomes,
        "other_counts": {k: n for k, n in counts.items() if k not in outcomes},
        "crashes": _CRASHES,
        "hangs": _HANGS,
        "tests": session.testscollected,
        "tests_failed": session.testsfailed,
        "exit_status": int(exitstatus),
    }
    Path(path).write_text(json.dumps(report, indent=1), encoding="utf-8")


def fuzz(test_file: Path = ROOT / "tests" / "test_fuzz.py") -> dict:
    """The fuzz tests of ``test_file`` in a pytest subprocess, crashes recorded per case (see the module notes).

    Returns ``cases``, ``by_outcome`` (cases by outcome: ``result``, ``LacError``, ``crash``),
    ``crashes`` (``{"kind", "error"}`` of each), ``hangs`` (``{"kind", "seconds"}``), and pytest's
    ``tests``, ``tests_failed`` and ``exit_status``.
    """
    with tempfile.TemporaryDirectory() as folder:
        report = Path(folder) / "fuzz.json"
        env = {**os.environ, FUZZ_REPORT_ENV: str(report)}
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT / "benchmarks"), env.get("PYTHONPATH")]))
        args = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "reliability"]
        proc = subprocess.run([*args, str(test_file)], capture_output=True, text=True, cwd=ROOT, env=env)
        if not report.exists():
            sys.exit(
                f"the fuzz wrote no report (exit {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
            )
        return json.loads(report.read_text(encoding="utf-8"))


def fuzz_row(f: dict) -> dict:
    """The table row of the fuzz."""
    kinds = Counter(c["error"].split(":")[0] for c in f["crashes"])
    outcomes = ", ".join(f"{k} {n}" for k, n in sorted(f["by_outcome"].items()))
    exits = ", ".join(f"{k} {n}" for k, n in sorted(f["other_counts"].items()) if k.startswith("exit"))
    return {
        "part": "fuzzed inputs (every entry point, every solver kind)",
        "cases": f"{f['cases']} inputs",
        "crashes": len(f["crashes"]),
        "notes": f"{outcomes} (CLI cases: {exits or 'none'}); crash types: {dict(kinds) or 'none'}; "
        f"{len(f['hangs'])} hangs; pytest: {f['tests_failed']} of {f['tests']} fuzz tests failed",
        "bad": len(f["crashes"]) + len(f["hangs"]) + f["tests_failed"],
    }


# --- the closed-loop parts ----------------------------------------------------------------------------


def _summed(runs: list[dict], key: str) -> int:
    return sum(int(r[key]) for r in runs)


def _outcomes(runs: list[dict]) -> str:
    from lac_casadi.experiments.reliability import OUTCOMES

    return " / ".join(str(sum(r["outcomes"][k] for r in runs)) for k in OUTCOMES)


def loop_row(part: str, cases: str, runs: list[dict], crashes: int, **extra: Any) -> dict:
    """A table row of runs of :mod:`lac_casadi.experiments.reliability` (the columns every part shares)."""
    stopped = sum(r["stopped_early"] is not None for r in runs)
    viol, nonfinite = _summed(runs, "limit_violations"), _summed(runs, "nonfinite_log_rows")
    row = {
        "part": part,
        "cases": cases,
        "crashes": crashes,
        "runs stopped early": stopped,
        "steps beyond a joint limit": viol,
        "non-finite log rows": nonfinite,
        "solves converged / cap reached / failed": _outcomes(runs) if runs else "-",
        "min distance [m], sampled": f"{min(r['min_distance_m'] for r in runs):.4f}" if runs else "-",
        "bad": crashes + stopped + viol + nonfinite,
        **extra,
    }
    return row


def push_rows(robot: Any, pushes: int, results: dict) -> list[dict]:
    """Seeded pushes on collision and on bar, ``pushes`` in all, half on each."""
    from lac_casadi.experiments.reliability import push_run
    from lac_casadi.tasks.scenarios import load_scenario

    rows = []
    for name in ("collision", "bar"):
        sc = load_scenario(name, robot=robot)
        runs, crashes = [], []
        for k in range(max(1, pushes // 2 // PER_RUN)):
            out, crash = guarded(partial(push_run, robot, sc, PER_RUN, seed=100 * k + len(name), build_generated=True))
            if crash is None:
                runs.append(out)
            else:
                crashes.append(crash)
        results[f"pushes_{name}"] = {"runs": runs, "crashes": crashes}
        worst = max((r["worst_recovery_s"] for r in runs), default=float("nan"))
        solver = runs[0]["solver"] if runs else "-"
        rows.append(
            loop_row(
                f"pushes on {name} (<= 50 N, 50-300 ms)",
                f"{_summed(runs, 'pushes')} pushes",
                runs,
                len(crashes),
                **{
                    "worst recovery [s]": f"{worst:.2f}",
                    "notes": f"{_summed(runs, 'unrecovered')} not back within 1 cm after 2 s; {solver}; "
                    f"{_summed(runs, 'updates')} updates",
                },
            )
        )
    return rows


def fault_rows(robot: Any, results: dict) -> list[dict]:
    """Injected fail / NaN / overrun faults at 10 % and 50 % of the solves on collision."""
    from lac_casadi.experiments.reliability import fault_run
    from lac_casadi.tasks.scenarios import load_scenario

    sc = load_scenario("collision", robot=robot)
    base, crash = guarded(lambda: fault_run(robot, sc, 0.0, "fail", build_generated=True))
    results["faults_none"] = base if crash is None else {"crash": crash}
    rows = []
    for rate in (0.1, 0.5):
        for kind in ("fail", "nan", "overrun"):
            out, crash = guarded(partial(fault_run, robot, sc, rate, kind, seed=7, build_generated=True))
            results[f"faults_{kind}_{int(100 * rate)}"] = out if crash is None else {"crash": crash}
            runs = [] if out is None else [out]
            caught = 0 if out is None else sum(v for k, v in out["discarded"].items() if k != "solver")
            uncaught = 0 if out is None else out["injected_faults"] - caught
            ref = f" (no faults {1e3 * base['position_max_m']:.3g})" if base is not None else ""
            note = "-" if out is None else (
                f"{out['injected_faults']} injected, {caught} discarded as injected "
                f"({', '.join(f'{k} {v}' for k, v in out['discarded'].items())}); flange error "
                f"{1e3 * out['position_max_m']:.3g} mm{ref}; {out['solver']}"
            )  # fmt: skip
            row = loop_row(
                f"injected {kind} faults, {int(100 * rate)} %",
                f"{out['updates'] if out else '-'} updates",
                runs,
                int(crash is not None),
                notes=note,
            )
            row["bad"] += abs(uncaught)
            rows.append(row)
    return rows


def budget_row(robot: Any, results: dict) -> dict:
    """A time budget below any solve time: every update cut, q_d held at the start plan."""
    from lac_casadi.experiments.reliability import budget_run
    from lac_casadi.tasks.scenarios import load_scenario

    sc = load_scenario("collision", robot=robot)
    out, crash = guarded(lambda: budget_run(robot, sc, 1e-3, 1.0, build_generated=True))
    results["budget"] = out if crash is None else {"crash": crash}
    if out is None:
        return loop_row("budget 0.001 ms (every update cut)", "-", [], 1, notes=crash)
    cut = out["discarded"]["over budget"]
    row = loop_row(
        "budget 0.001 ms (every update cut)",
        f"{out['updates']} updates",
        [out],
        0,
        notes=f"{cut} of {out['updates']} cut; q_d's largest offset from the start plan "
        f"{out['q_d_max_offset_rad']:.3g} rad; {out['solver']}",
    )
    row["bad"] += (out["updates"] - cut) + int(out["q_d_max_offset_rad"] > 0)
    return row


def run_soak(minutes: float) -> dict:
    """benchmarks/soak.py in a subprocess, so that its memory figures are its own process's."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "soak.json"
        cmd = [sys.executable, str(ROOT / "benchmarks" / "soak.py"), "--minutes", repr(minutes), "--json", str(path)]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if not path.exists():  # soak.py exits 1 for a failed soak, after writing its figures
            raise RuntimeError(f"soak.py exited {proc.returncode} without figures: {proc.stderr[-2000:]}")
        return json.loads(path.read_text(encoding="utf-8"))


def soak_row(minutes: float, results: dict) -> dict:
    """The soak: ``minutes`` simulated minutes of random targets, realtime scheduling."""
    s, crash = guarded(partial(run_soak, minutes))
    results["soak"] = s if crash is None else {"crash": crash}
    part = f"soak {minutes:g} simulated min, realtime scheduling (random targets)"
    if s is None:
        return loop_row(part, "-", [], 1, notes=crash)
    row = loop_row(
        part,
        f"{s['updates']} updates",
        [s],
        0,
        **{
            "memory growth": f"{100 * s['memory_growth']:+.1f} %",
            "notes": f"{s['wall_s'] / 60:.1f} min wall; solve median {s['solve_ms_median_first']:.3f} -> "
            f"{s['solve_ms_median_last']:.3f} ms; RSS {s['rss_mb_after_warmup']:.0f} -> {s['rss_mb_end']:.0f} MB; "
            f"log every {s['log_rows_every']} steps; {s['solver']}",
        },
    )
    row["bad"] += int(s["memory_growth"] >= 0.05)
    return row


# --- the table --------------------------------------------------------------------------------------


def table(rows: list[dict]) -> str:
    """The rows as a markdown table (a missing column is "-")."""
    lines = ["| " + " | ".join(HEAD) + " |", "| --- |" + " ---: |" * (len(HEAD) - 2) + " --- |"]
    lines += ["| " + " | ".join(str(r.get(h, "-")) for h in HEAD) + " |" for r in rows]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--soak-minutes", type=float, default=10.0, help="simulated minutes of the soak (default 10)")
    ap.add_argument("--pushes", type=int, default=100, help="pushes in all, half on collision, half on bar")
    ap.add_argument("--out", type=Path, help="write the table to OUT.md and the figures to OUT.json")
    args = ap.parse_args()

    from lac_casadi.codegen import generate
    from lac_casadi.codegen.emit import gn_tolerances
    from lac_casadi.nlp import SolverOptions
    from lac_casadi.robots import load_robot
    from lac_casadi.sim.simulate import RunSettings, planner_problem
    from lac_casadi.tasks.scenarios import load_scenario

    robot = load_robot()
    for horizon in sorted({load_scenario(n, robot=robot).horizon for n in ("collision", "bar")}):
        generate(planner_problem(robot, RunSettings(horizon=horizon)), "gn-rti", progress=False, log=False)
    t0 = time.perf_counter()
    results: dict[str, Any] = {}

    def done(what: str) -> None:
        print(f"{what} done ({time.perf_counter() - t0:.0f} s)", flush=True)

    results["fuzz"] = fuzz()
    rows = [fuzz_row(results["fuzz"])]
    done("fuzz")
    rows += push_rows(robot, args.pushes, results)
    done("pushes")
    rows += fault_rows(robot, results)
    done("faults")
    rows.append(budget_row(robot, results))
    rows.append(soak_row(args.soak_minutes, results))
    done("soak")

    bad = sum(r["bad"] for r in rows)
    step_tol = gn_tolerances(SolverOptions())[0]
    text = table(rows) + "\n\n" + LEGEND.format(distance_every=RunSettings().distance_every, step_tol=step_tol)
    text += (
        "\nProblems (crashes, hangs and failed tests of the fuzz, runs stopped early, steps beyond a joint "
        "limit, non-finite log rows, injected faults not discarded, budget updates not cut, soak memory "
        f"growth of 5 % or more): {bad}\n"
    )
    print("\n" + text)
    if args.out is not None:
        command = "python benchmarks/reliability.py " + shlex.join(sys.argv[1:])
        wall = f"{(time.perf_counter() - t0) / 60:.0f} min"
        md = f"# Reliability campaign\n\n```bash\n{command}\n```\n\n({wall} wall in all.)\n\n{text}"
        args.out.with_suffix(".md").write_text(md, encoding="utf-8")
        figures = {"command": command, "rows": rows, "results": results}
        args.out.with_suffix(".json").write_text(json.dumps(figures, indent=1, default=str) + "\n", encoding="utf-8")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
