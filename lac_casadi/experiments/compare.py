"""Side-by-side closed-loop comparison: scenarios x modes x horizons (x weight ablations).

Every combination is one :func:`~lac_casadi.sim.simulate.simulate` run with the
same metrics as ``lac-casadi run``. The sweep runs in-process (``workers=1``),
on a local process pool, or on a Dask distributed cluster; each run is
independent and deterministic (without ``realtime``), so all three give the
same rows. Generated solvers are built once, before the sweep, into the shared
cache, and every worker loads them from there.

Besides the run metrics each row has the *closed-loop cost*: the planner's
objective (the scenario's full weights, whatever the ablation) evaluated on the
executed configurations q(t), sampled at the look-ahead rate, per step. It
scores every mode, ``none`` and ``mink`` included, on the same scale.

Modes ``none`` and ``mink`` do not depend on N; they give one row per
scenario (N shown as ``-``).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import LacError, closest_names
from ..sim.simulate import MODES

__all__ = [
    "ABLATIONS",
    "CompareJob",
    "expand_jobs",
    "format_table",
    "parse_horizons",
    "prepare_solvers",
    "run_job",
    "run_sweep",
    "write_outputs",
]

# (label, Weights field switched off); "all" keeps every objective.
ABLATIONS = (
    ("all", None),
    ("no f2 manipulability", "manipulability"),
    ("no f3 joint limits", "joint_limits"),
    ("no f4 collision", "collision"),
    ("no f5 jerk", "jerk"),
)
PLANNER_MODES = ("sequential", "horizon", "rti")  # the modes that solve the look-ahead NLP
HORIZONLESS = ("none", "mink")
TIMING_KEYS = ("solve_ms_median", "solve_ms_p99", "real_time_factor", "wall_s")
COST_TERMS = ("pose", "manipulability", "joint_limits", "collision", "jerk")


@dataclass(frozen=True)
class CompareJob:
    """One closed-loop run of a sweep (picklable: it travels to the workers)."""

    index: int
    scenario: str
    mode: str
    horizon: int | None  # None for the modes that have no horizon
    ablation: str = "all"
    weights_file: str | None = None
    realtime: bool = False
    duration: float | None = None  # None: the scenario's
    generated_dir: str = "generated"
    use_generated: bool = True
    robot: str | None = None  # a robot spec path; None: the bundled dual iiwa 14

    @property
    def label(self) -> str:
        n = "-" if self.horizon is None else str(self.horizon)
        return f"{self.scenario} / {self.mode} / N={n}" + ("" if self.ablation == "all" else f" / {self.ablation}")


def parse_horizons(text: str) -> list[int]:
    """``"1,5,10"`` -> ``[1, 5, 10]``; each must be an integer >= 1."""
    out = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            value = int(part)
        except ValueError:
            raise LacError(
                f"horizon {part!r} is not an integer; give N as a comma-separated list, e.g. 1,5,10"
            ) from None
        if value < 1:
            raise LacError(f"horizon {value} must be >= 1 (N is the number of look-ahead steps)")
        out.append(value)
    return out


def expand_jobs(
    scenarios,
    modes,
    horizons,
    *,
    ablate: bool = False,
    weights_file: str | None = None,
    realtime: bool = False,
    duration: float | None = None,
    generated_dir: str = "generated",
    use_generated: bool = True,
    robot: str | None = None,
) -> list[CompareJob]:
    """Every run of the sweep, validated.

    Raises:
        LacError: an unknown scenario or mode (listing the valid ones), a bad horizon, or a missing weights file.
    """
    from ..tasks.scenarios import list_scenarios, load_weights

    valid = list_scenarios()
    scenarios, modes = list(scenarios), list(modes)
    if not scenarios or not modes:
        raise LacError("give at least one scenario and one mode")
    for s in scenarios:
        if not s.endswith(".toml") and s not in valid:
            raise LacError(f"unknown scenario {s!r}; " + closest_names(s, valid) + " Or give a scenario .toml path")
        if s.endswith(".toml") and not Path(s).is_file():
            raise LacError(f"scenario file not found: {s}")
    for m in modes:
        if m not in MODES:
            raise LacError(f"unknown mode {m!r}; valid modes are: {', '.join(MODES)}")
    hs = []
    for h in horizons:
        if isinstance(h, bool) or not isinstance(h, (int, np.integer)):
            if isinstance(h, float) and h.is_integer():
                h = int(h)
            else:
                raise LacError(f"horizon {h!r} is not an integer; N counts look-ahead steps")
        if h < 1:
            raise LacError(f"horizon {h} must be >= 1 (N is the number of look-ahead steps)")
        hs.append(int(h))
    if any(m in PLANNER_MODES for m in modes) and not hs:
        raise LacError("give at least one horizon for the planner modes")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise LacError(f"duration = {duration!r}; it must be > 0 [s]")
    if weights_file is not None:
        load_weights(weights_file)  # fail before the sweep, not in every worker
        weights_file = str(Path(weights_file).resolve())
    gen = str(Path(generated_dir).resolve())
    if robot is not None:
        from ..robots.model import load_robot

        load_robot(robot)  # fail before the sweep
        robot = str(Path(robot).resolve())
    ablations = ABLATIONS if ablate else ABLATIONS[:1]
    jobs = []
    for s in scenarios:
        for m in modes:
            for h in [None] if m in HORIZONLESS else hs:
                for label, _ in ablations if m in PLANNER_MODES else ABLATIONS[:1]:
                    jobs.append(
                        CompareJob(
                            len(jobs), s, m, h, label, weights_file, realtime, duration, gen, use_generated, robot
                        )
                    )
    return jobs


def _settings(job: CompareJob, scenario):
    from ..sim.simulate import RunSettings

    duration = job.duration or max(scenario.duration, scenario.trajectory.duration + 0.5)
    return RunSettings(
        duration=duration,
        mode=job.mode,
        lac_rate=scenario.lac_rate,
        horizon=job.horizon or scenario.horizon,
        realtime=job.realtime,
        use_generated=job.use_generated,
        generated_dir=job.generated_dir,
    )


def prepare_solvers(jobs: list[CompareJob], say=print) -> list[str]:
    """Build (or find in the cache) the generated solver of every horizon/rti run, once, before the sweep."""
    from ..codegen import generate
    from ..robots.model import load_robot
    from ..sim.simulate import GENERATED_KIND, planner_problem
    from ..tasks.scenarios import load_scenario

    done, lines, robots = set(), [], {}
    for job in jobs:
        if job.mode not in ("horizon", "rti") or not job.use_generated:
            continue
        if job.robot not in robots:
            robots[job.robot] = load_robot(job.robot)
        robot = robots[job.robot]
        settings = _settings(job, load_scenario(job.scenario, robot=robot))
        key = (job.robot, job.mode, settings.horizon, settings.lac_rate, job.generated_dir)
        if key in done:
            continue
        done.add(key)
        kind = GENERATED_KIND[job.mode]
        t0 = time.perf_counter()
        build = generate(planner_problem(robot, settings), kind, out=job.generated_dir, progress=False, log=False)
        what = "cached" if build.reused else "built"
        line = f"solver {kind} N={settings.horizon}: {what} ({time.perf_counter() - t0:.1f} s)"
        lines.append(line)
        say(line)
    return lines


_COST_PROBLEMS: dict = {}


def closed_loop_cost(robot, log: dict, trajectory, weights, lac_rate: float, timestep: float = 0.001) -> dict:
    """The planner's weighted objective on the executed q(t), per look-ahead step.

    q(t) is sampled at the look-ahead rate and scored in windows of 10 steps,
    each with the three preceding samples as its jerk history.

    Returns:
        ``{"closed_loop_cost": total / steps, "cost_<term>": ... per term}``; NaN when the run was too short.
    """
    from ..sim.simulate import RunSettings, planner_problem

    every = max(1, int(round(1.0 / (lac_rate * timestep))))
    key = (robot.name, str(robot.source), every)
    if key not in _COST_PROBLEMS:
        _COST_PROBLEMS[key] = planner_problem(robot, RunSettings(lac_rate=lac_rate, horizon=10), timestep=timestep)
    problem = _COST_PROBLEMS[key]
    q, t = np.asarray(log["q"])[::every], np.asarray(log["t"])[::every]
    N = problem.horizon
    totals, steps = dict.fromkeys(COST_TERMS, 0.0), 0
    for j in range(3, len(q) - N + 1, N):
        samples = [trajectory.sample(tk) for tk in t[j : j + N]]
        req = problem.request(
            q[j - 1], q[j - 3 : j], np.array([s[0] for s in samples]), np.array([s[1] for s in samples])
        )
        _, terms, _, _, _ = problem.evaluate(q[j : j + N], req, weights)
        for k in COST_TERMS:
            totals[k] += terms[k]
        steps += N
    if not steps:
        return {"closed_loop_cost": float("nan"), **{f"cost_{k}": float("nan") for k in COST_TERMS}}
    return {"closed_loop_cost": sum(totals.values()) / steps, **{f"cost_{k}": v / steps for k, v in totals.items()}}


def run_job(job: CompareJob) -> dict:
    """Run one combination; never raises: an error becomes the row's status."""
    t0 = time.perf_counter()
    row = {**asdict(job), "status": "ok", "metrics": {}, "extra": {}, "notices": [], "series": {}}
    try:
        from ..robots.model import load_robot
        from ..sim.simulate import simulate
        from ..tasks.scenarios import load_scenario, load_weights

        robot = load_robot(job.robot)
        scenario = load_scenario(job.scenario, robot=robot)
        full = load_weights(job.weights_file, scenario.weights) if job.weights_file else scenario.weights
        weights = full
        off = dict(ABLATIONS)[job.ablation]
        if off is not None:
            weights = replace(full, **{off: 0.0})
        row["weights"] = asdict(weights)
        settings = _settings(job, scenario)
        res = simulate(
            robot,
            scenario.trajectory,
            scenario.q_init,
            settings,
            weights=weights,
            gains=scenario.gains,
            attach_bar=scenario.bar,
        )
        row["metrics"] = dict(res.metrics)
        row["extra"] = dict(res.extra)
        row["notices"] = list(res.notices)
        row["horizon"] = job.horizon
        if len(res.log["t"]):
            row["extra"].update(closed_loop_cost(robot, res.log, scenario.trajectory, full, scenario.lac_rate))
        row["series"] = {
            "t": res.log["sample_t"].tolist(),
            "min_distance": res.log["sample_min_distance"].tolist(),
        }
        if res.stopped_early:
            row["status"] = f"stopped: {res.stopped_early}"
    except Exception as exc:  # noqa: BLE001 - one failing run must not end the sweep
        row["status"] = f"error: {type(exc).__name__}: {exc}"
    row["metrics"]["wall_s"] = time.perf_counter() - t0
    return row


def _error_row(job: CompareJob, exc: BaseException) -> dict:
    return {
        **asdict(job),
        "status": f"error: {type(exc).__name__}: {exc}",
        "metrics": {},
        "extra": {},
        "notices": [],
        "series": {},
    }


def run_sweep(jobs: list[CompareJob], workers: int | None = None, scheduler: str | None = None, progress=print) -> list:
    """Run every job; the rows come back in job order.

    Args:
        workers: Processes (default: the CPU count); 1 runs in this process.
        scheduler: A Dask scheduler address, or ``"local"`` for a throw-away LocalCluster of ``workers`` processes.
        progress: ``f(line)`` after each finished run.
    """
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise LacError(f"workers = {workers}; it must be >= 1")
    rows: list = [None] * len(jobs)
    t0 = time.perf_counter()

    where = {id(job): k for k, job in enumerate(jobs)}

    def done(job, row):
        rows[where[id(job)]] = row
        n = sum(r is not None for r in rows)
        wall = row["metrics"].get("wall_s", float("nan"))
        status = "ok" if row["status"] == "ok" else row["status"][:120]
        progress(f"[{n}/{len(jobs)}] {job.label}: {status} ({wall:.1f} s; {time.perf_counter() - t0:.0f} s elapsed)")

    if scheduler is not None:
        _run_dask(jobs, workers, scheduler, done)
    elif workers == 1 or len(jobs) == 1:
        for job in jobs:
            done(job, run_job(job))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: workers start clean (no inherited solver libraries or thread pools)
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
            futures = {pool.submit(run_job, job): job for job in jobs}
            for fut in as_completed(futures):
                job = futures[fut]  # the submitted object itself: its position is known
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: BLE001 - a worker that died takes only its run
                    row = _error_row(job, exc)
                done(job, row)
    return rows


INSTALL_CLUSTER = 'pip install -e ".[cluster]"  (or: pip install "dask[distributed]")'


def _run_dask(jobs, workers, scheduler, done):
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise LacError(f"--scheduler needs the optional extra [cluster]: {INSTALL_CLUSTER} ({exc})") from None
    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="5s")
        except (OSError, TimeoutError) as exc:
            raise LacError(
                f"could not reach the Dask scheduler at {scheduler!r} ({exc}); start one with "
                "`dask scheduler` and give its address, e.g. tcp://host:8786, or use --scheduler local"
            ) from None
    try:
        futures = client.map(run_job, jobs, pure=False)
        index = {f.key: job for f, job in zip(futures, jobs)}
        for fut in as_completed(futures):
            job = index[fut.key]
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 - a lost worker takes only its run
                row = _error_row(job, exc)
            done(job, row)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# --- output -------------------------------------------------------------------------------

COLUMNS = (
    ("min_distance_m", "min dist [mm]", 1e3, ".1f"),
    ("position_max_m", "pos max [mm]", 1e3, ".2f"),
    ("position_rms_m", "pos rms [mm]", 1e3, ".2f"),
    ("orientation_max_rad", "ori max [mrad]", 1e3, ".2f"),
    ("min_mu", "min mu", 1.0, ".4f"),
    ("min_limit_margin_rad", "limit margin [deg]", 180 / math.pi, ".1f"),
    ("limit_violations", "limit viol.", 1, "d"),
    ("torque_clip_steps", "clip steps", 1, "d"),
    ("closed_loop_cost", "closed-loop cost", 1.0, ".4g"),
    ("solve_ms_median", "solve med [ms]", 1.0, ".2f"),
    ("solve_ms_p99", "solve p99 [ms]", 1.0, ".2f"),
    ("failed_solves", "failed", 1, "d"),
    ("best_effort_solves", "best effort", 1, "d"),
    ("real_time_factor", "RTF", 1.0, ".2f"),
)


def _value(row: dict, key: str):
    if key in row["metrics"]:
        return row["metrics"][key]
    return row["extra"].get(key)


def _fmt(value, scale, spec) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if spec == "d":
        return str(int(value))
    return format(value * scale, spec)


def format_table(rows: list[dict]) -> str:
    """The sweep as a markdown table: one row per run, the metrics as columns."""
    head = ["scenario", "mode", "N", "weights"] + [c[1] for c in COLUMNS] + ["status"]
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "|".join([" --- "] * 4 + [" ---: "] * len(COLUMNS) + [" --- "]) + "|",
    ]
    for r in rows:
        cells = [r["scenario"], r["mode"], "-" if r["horizon"] is None else str(r["horizon"]), r["ablation"]]
        cells += [_fmt(_value(r, key), scale, spec) for key, _, scale, spec in COLUMNS]
        cells.append(r["status"].replace("|", "/"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _flat(row: dict) -> dict:
    out = {k: row[k] for k in ("scenario", "mode", "horizon", "ablation", "realtime", "status")}
    out.update(row["metrics"])
    out.update(row["extra"])
    return out


def write_outputs(rows: list[dict], out: str | Path) -> list[Path]:
    """Write ``compare.md``, ``compare.csv``, ``compare.json`` and the PNG plots into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    (out / "compare.md").write_text(format_table(rows) + "\n", encoding="utf-8")
    files.append(out / "compare.md")
    flat = [_flat(r) for r in rows]
    keys: list[str] = []
    for f in flat:
        keys += [k for k in f if k not in keys]
    with open(out / "compare.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        for f in flat:
            writer.writerow(f)
    files.append(out / "compare.csv")

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    (out / "compare.json").write_text(json.dumps({"rows": clean(rows)}, indent=1), encoding="utf-8")
    files.append(out / "compare.json")
    files += _plots(rows, out)
    return files


def _run_name(r: dict) -> str:
    n = "" if r["horizon"] is None else f" N={r['horizon']}"
    return f"{r['mode']}{n}" + ("" if r["ablation"] == "all" else f" ({r['ablation']})")


def _plots(rows: list[dict], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    ok = [r for r in rows if r["metrics"].get("min_distance_m") is not None and r["status"] == "ok"]
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))

    # 1. a metric per scenario across modes
    shown = [c for c in COLUMNS if c[0] in ("min_distance_m", "position_max_m", "min_mu", "min_limit_margin_rad")]
    shown.append(("closed_loop_cost", "closed-loop cost", 1.0, ".4g"))
    fig, axes = plt.subplots(
        len(shown), len(scenarios), figsize=(max(5, 4.5 * len(scenarios)), 2.4 * len(shown)), squeeze=False
    )
    for j, sc in enumerate(scenarios):
        mine = [r for r in ok if r["scenario"] == sc]
        names = [_run_name(r) for r in mine]
        for i, (key, title, scale, _) in enumerate(shown):
            ax = axes[i][j]
            vals = [(_value(r, key) or float("nan")) * scale for r in mine]
            ax.bar(range(len(vals)), vals, color=[f"C{list(MODES).index(r['mode'])}" for r in mine])
            ax.set_xticks(range(len(vals)), names if i == len(shown) - 1 else [""] * len(vals), rotation=70, fontsize=7)
            finite = [v for v in vals if math.isfinite(v)]
            if key == "closed_loop_cost" and finite and min(finite) > 0:
                ax.set_yscale("log")
            ax.set_ylabel(title, fontsize=8)
            if i == 0:
                ax.set_title(sc)
    fig.tight_layout()
    files.append(out / "metrics.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)

    # 2. solve time and closed-loop cost against N, per formulation
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for sc_i, sc in enumerate(scenarios):
        for mode in PLANNER_MODES:
            pts = sorted(
                (r["horizon"], r["metrics"]["solve_ms_median"], _value(r, "closed_loop_cost"))
                for r in ok
                if r["scenario"] == sc and r["mode"] == mode and r["ablation"] == "all"
            )
            if not pts:
                continue
            n, ms, cost = zip(*pts)
            style = dict(color=f"C{MODES.index(mode)}", marker="os^"[sc_i % 3], label=f"{mode} ({sc})")
            a1.plot(n, ms, **style)
            a2.plot(n, cost, **style)
        for mode in HORIZONLESS:
            for r in ok:
                if r["scenario"] == sc and r["mode"] == mode:
                    c = _value(r, "closed_loop_cost")
                    if c is not None:
                        a2.axhline(c, color=f"C{MODES.index(mode)}", ls="--", lw=1, label=f"{mode} ({sc})")
    a1.set(xlabel="horizon N", ylabel="median solve time per update [ms]")
    a2.set(xlabel="horizon N", ylabel="closed-loop cost per step")
    for ax in (a1, a2):  # log scale only where there is something positive to show
        ys = [y for line in ax.get_lines() for y in np.asarray(line.get_ydata(), dtype=float)]
        if ys and all(math.isfinite(y) and y > 0 for y in ys):
            ax.set_yscale("log")
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    fig.tight_layout()
    files.append(out / "scaling.png")
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)

    # 3. minimum distance over time: none against horizon on the collision scenario
    picks = [
        r
        for r in ok
        if r["scenario"] == "collision" and r["mode"] in ("none", "horizon") and r["ablation"] == "all" and r["series"]
    ]
    if picks:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for r in picks:
            s = r["series"]
            ax.plot(s["t"], 1e3 * np.asarray(s["min_distance"], dtype=float), label=_run_name(r))
        ax.set(xlabel="t [s]", ylabel="min inter-arm distance [mm]", title="collision: none vs horizon")
        ax.axhline(0, color="k", lw=0.8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        files.append(out / "min_distance_collision.png")
        fig.savefig(files[-1], dpi=90)
        plt.close(fig)
    return files
