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
scores every mode, ``none`` and ``mink`` included, on the same scale. Most of it is a
floor no configuration goes below (:meth:`~lac_casadi.nlp.LacProblem.stage_cost_floor`:
the saturated collision term and the manipulability term's bound), so the tables show
the cost above that floor.

Modes ``none`` and ``mink`` do not depend on N; they give one row per
scenario (N shown as ``-``).

A run that fails is recorded, never raised: invalid input found in the worker (a
:class:`~lac_casadi.errors.LacError`) gives the status ``error: <type>: <message>``; any
other exception is a crash of the run (a programming error) and gives ``crash: <type>:
<message>`` with its traceback in the row's ``traceback``. Neither is a solver failure,
which is a metric of a run that finished (``failed_solves``).

The jobs are in :mod:`.compare_jobs`, the outputs in :mod:`.compare_report`; this module
runs them and re-exports both.
"""

from __future__ import annotations

import importlib.util
import os
import platform
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..control.impedance import ControllerGains
from ..errors import DependencyError, InputError, LacError
from ..paths import cache_dir
from ..symbolic.threads import CASADI_LOCK
from .compare_jobs import ABLATIONS, HORIZONLESS, LAWS, PLANNER_MODES, CompareJob, expand_jobs, parse_horizons
from .compare_report import COLUMNS, OVER_NONE, format_table, with_increase_over_none, write_outputs

if TYPE_CHECKING:
    from ..nlp import LacProblem, Weights
    from ..robots.model import RobotModel
    from ..sim.simulate import RunSettings
    from ..tasks.scenarios import Scenario
    from ..tasks.trajectory import PoseTrajectory

__all__ = [
    "LAWS",
    "ABLATIONS",
    "COLUMNS",
    "HORIZONLESS",
    "OVER_NONE",
    "PLANNER_MODES",
    "CompareJob",
    "CompareOutcome",
    "closed_loop_cost",
    "compare",
    "law_gains",
    "expand_jobs",
    "format_table",
    "machine_summary",
    "parse_horizons",
    "prepare_solvers",
    "run_job",
    "run_sweep",
    "with_increase_over_none",
    "write_outputs",
]

TIMING_KEYS = ("solve_ms_median", "solve_ms_p99", "real_time_factor", "wall_s")
COST_TERMS = ("pose", "manipulability", "joint_limits", "collision", "jerk")
Row = dict[str, Any]
Say = Callable[[str], None]


def law_gains(gains: ControllerGains, law: str) -> ControllerGains:
    """The controller of a run under ``law`` (of :data:`~lac_casadi.experiments.compare_jobs.LAWS`).

    ``"default"`` is the scenario's own controller; ``"method"`` the method's law
    (:meth:`ControllerGains.method`, its pseudo-inverse damping included) with the scenario's
    stiffnesses and damping.
    """
    if law == "default":
        return gains
    method = ControllerGains.method()
    keep = {f.name: getattr(gains, f.name) for f in fields(ControllerGains) if f.name not in _LAW_FIELDS}
    return replace(method, **keep)


# the fields that make a control law (the rest, stiffness and damping, stay the scenario's)
_LAW_FIELDS = (
    "projector",
    "feedforward",
    "bias_compensation",
    "damping_compensation",
    "acceleration_feedforward",
    "pinv_damping",
)


def _settings(job: CompareJob, scenario: Scenario) -> RunSettings:
    """The run settings of a job on its scenario."""
    from ..sim.simulate import RunSettings

    duration = job.duration or max(scenario.duration, scenario.trajectory.duration + 0.5)
    return RunSettings(
        duration=duration,
        mode=job.mode,
        lac_rate=scenario.lac_rate,
        horizon=job.horizon or scenario.horizon,
        realtime=job.realtime,
        use_generated=job.use_generated,
        generated_dir=str(cache_dir(job.generated_dir)),
    )


def prepare_solvers(jobs: list[CompareJob], say: Say | None = print) -> list[str]:
    """Build (or find in the cache) the generated solver of every horizon/rti run, once, before the sweep."""
    from ..codegen import generate
    from ..robots import load_robot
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
        key = (job.robot, job.mode, settings.horizon, settings.lac_rate, settings.generated_dir)
        if key in done:
            continue
        done.add(key)
        kind = GENERATED_KIND[job.mode]
        t0 = time.perf_counter()
        build = generate(planner_problem(robot, settings), kind, out=settings.generated_dir, progress=False, log=False)
        what = "cached" if build.reused else "built"
        line = f"solver {kind} N={settings.horizon}: {what} ({time.perf_counter() - t0:.1f} s)"
        lines.append(line)
        if say is not None:
            say(line)
    return lines


_COST_PROBLEMS: dict[tuple[str, str, int], LacProblem] = {}  # one per robot and rate, per process


def closed_loop_cost(
    robot: RobotModel,
    log: dict[str, np.ndarray],
    trajectory: PoseTrajectory,
    weights: Weights,
    lac_rate: float,
    timestep: float = 0.001,
) -> dict[str, float]:
    """The planner's weighted objective on the executed q(t), per look-ahead step.

    q(t) is sampled at the look-ahead rate and scored in windows of 10 steps,
    each with the three preceding samples as its jerk history.

    Returns:
        ``{"closed_loop_cost": total / steps, "cost_floor": LacProblem.stage_cost_floor,
        "cost_above_floor": their difference, "cost_<term>": ... per term}``; the costs are NaN when the
        run was too short.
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
    floor = problem.stage_cost_floor(weights)
    if not steps:
        nan = float("nan")
        terms = {f"cost_{k}": nan for k in COST_TERMS}
        return {"closed_loop_cost": nan, "cost_floor": floor, "cost_above_floor": nan, **terms}
    cost = sum(totals.values()) / steps
    return {
        "closed_loop_cost": cost,
        "cost_floor": floor,
        "cost_above_floor": cost - floor,
        **{f"cost_{k}": v / steps for k, v in totals.items()},
    }


def run_job(job: CompareJob) -> Row:
    """Run one combination; never raises: a failure becomes the row's status (see the module notes)."""
    row: Row = {**asdict(job), "status": "ok", "metrics": {}, "extra": {}, "notices": [], "series": {}}
    with CASADI_LOCK:  # the threads of one Dask worker run their jobs one at a time (see CASADI_LOCK)
        t0 = time.perf_counter()
        _run_job_into(job, row)
        row["metrics"]["wall_s"] = time.perf_counter() - t0
    return row


def _run_job_into(job: CompareJob, row: Row) -> None:
    """Simulate ``job`` into ``row``; a failure becomes the row's status."""
    try:
        _simulate_job(job, row)
    except LacError as exc:  # invalid input met in the worker (a scenario file, a weights file, a spec)
        row["status"] = f"error: {type(exc).__name__}: {exc}"
    except Exception as exc:  # noqa: BLE001 - the crash boundary of one run: recorded with its traceback, so one
        # broken run does not end the sweep, and counted as a crash, never as a solver failure
        row.update(_crash_fields(exc))


def _crash_fields(exc: BaseException) -> Row:
    """The status and traceback text of a run that crashed."""
    text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return {"status": f"crash: {type(exc).__name__}: {exc}", "traceback": text}


def _simulate_job(job: CompareJob, row: Row) -> None:
    """Load, simulate and score one job, filling ``row`` in place."""
    from ..robots import load_robot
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
        gains=law_gains(scenario.gains, job.law),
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


def _lost_row(job: CompareJob, exc: BaseException) -> Row:
    """The row of a run whose worker was lost (it died, or its connection closed): a crash of that run."""
    return {**asdict(job), "metrics": {}, "extra": {}, "notices": [], "series": {}, **_crash_fields(exc)}


def run_sweep(
    jobs: list[CompareJob],
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Say | None = print,
) -> list[Row]:
    """Run every job; the rows come back in job order.

    Args:
        jobs: The runs (:func:`expand_jobs`).
        workers: Processes (default: the CPU count); 1 runs in this process.
        scheduler: A Dask scheduler address, or ``"local"`` for a throw-away LocalCluster of ``workers`` processes.
        progress: ``f(line)`` after each finished run (``None``: silent).

    Raises:
        InputError: ``workers`` < 1.
        DependencyError: ``scheduler`` without Dask installed.
        LacError: a scheduler that cannot be reached.
    """
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise InputError(f"workers = {workers}; it must be >= 1")
    rows: list[Row | None] = [None] * len(jobs)
    t0 = time.perf_counter()
    where = {id(job): k for k, job in enumerate(jobs)}

    def done(job: CompareJob, row: Row) -> None:
        rows[where[id(job)]] = row
        n = sum(r is not None for r in rows)
        wall = row["metrics"].get("wall_s", float("nan"))
        status = "ok" if row["status"] == "ok" else row["status"][:120]
        if progress is not None:
            progress(
                f"[{n}/{len(jobs)}] {job.label}: {status} ({wall:.1f} s; {time.perf_counter() - t0:.0f} s elapsed)"
            )

    if scheduler is not None:
        _run_dask(jobs, workers, scheduler, done)
    elif workers == 1 or len(jobs) == 1:
        for job in jobs:
            done(job, run_job(job))
    else:
        _run_pool(jobs, workers, done)
    return rows  # type: ignore[return-value]  # every slot is filled by done()


def _run_pool(jobs: list[CompareJob], workers: int, done: Callable[[CompareJob, Row], None]) -> None:
    """The jobs on a local process pool; a worker process that dies takes only its run."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    # spawn: workers start clean (no inherited solver libraries or thread pools)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx) as pool:
        futures = {pool.submit(run_job, job): job for job in jobs}
        for fut in as_completed(futures):
            job = futures[fut]  # the submitted object itself: its position is known
            try:
                row = fut.result()  # run_job records every failure of the run itself
            except BrokenProcessPool as exc:  # the worker process died (a signal, out of memory)
                row = _lost_row(job, exc)
            done(job, row)


INSTALL_CLUSTER = 'pip install -e ".[cluster]"  (or: pip install "dask[distributed]")'


def _run_dask(jobs: list[CompareJob], workers: int, scheduler: str, done: Callable[[CompareJob, Row], None]) -> None:
    """The jobs on a Dask cluster; a lost worker takes only its run."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
        from distributed import KilledWorker
        from distributed.comm import CommClosedError
    except ImportError as exc:
        raise DependencyError(f"--scheduler needs the optional extra [cluster]: {INSTALL_CLUSTER} ({exc})") from None
    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="15s")
        except (OSError, TimeoutError) as exc:
            raise InputError(
                f"could not reach the Dask scheduler at {scheduler!r} ({exc}); start one with "
                "`dask scheduler` and give its address, e.g. tcp://host:8786, or use --scheduler local"
            ) from None
    try:
        futures = client.map(run_job, jobs, pure=False)
        index = {f.key: job for f, job in zip(futures, jobs)}
        for fut in as_completed(futures):
            job = index[fut.key]
            try:
                row = fut.result()  # run_job records every failure of the run itself
            except (KilledWorker, CommClosedError, OSError) as exc:  # the worker or its connection was lost
                row = _lost_row(job, exc)
            done(job, row)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def machine_summary() -> str:
    """The machine a sweep ran on: processor, CPU count and Python version, in one line."""
    return (
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}"
    )


@dataclass(frozen=True)
class CompareOutcome:
    """What :func:`compare` ran and wrote.

    Attributes:
        rows: One row per run, in job order (:func:`run_job`).
        files: The files written (:func:`write_outputs`).
        skipped_modes: Modes left out because an optional package is missing.
    """

    rows: list[Row]
    files: list[Path]
    skipped_modes: tuple[str, ...] = ()

    @property
    def failed(self) -> list[Row]:
        """The rows of runs that did not finish cleanly (an error, a crash, or a run stopped early)."""
        return [r for r in self.rows if r["status"] != "ok"]


def _split(text: str | Sequence[str]) -> list[str]:
    """``"a, b,"`` -> ``["a", "b"]``; a sequence is taken as it is."""
    items = text.split(",") if isinstance(text, str) else list(text)
    return [s.strip() for s in items if s.strip()]


def _available_modes(modes: list[str], say: Say) -> tuple[list[str], tuple[str, ...]]:
    """The modes whose optional packages are installed, and the ones skipped (each skip said once)."""
    if "mink" in modes and importlib.util.find_spec("mink") is None:
        from ..sim.peers import INSTALL_PEERS

        say(f"skipping mode mink: it needs the optional extra [peers]: {INSTALL_PEERS}")
        return [m for m in modes if m != "mink"], ("mink",)
    return modes, ()


def compare(
    scenarios: str | Sequence[str],
    modes: str | Sequence[str],
    horizons: str | Sequence[int],
    *,
    out: str | Path,
    ablate: bool = False,
    weights_file: str | None = None,
    realtime: bool = False,
    duration: float | None = None,
    generated_dir: str | Path | None = None,
    use_generated: bool = True,
    robot: str | None = None,
    laws: str | Sequence[str] = ("default",),
    workers: int | None = None,
    scheduler: str | None = None,
    say: Say = print,
) -> CompareOutcome:
    """``lac-casadi compare``: expand the sweep, build its solvers, run it and write its outputs into ``out``.

    ``scenarios``, ``modes`` and ``horizons`` may be comma-separated text, as on the command
    line. Mode ``mink`` is skipped, with a line said, when its optional package is missing.
    Every other argument is :func:`expand_jobs`'s or :func:`run_sweep`'s.

    Raises:
        InputError, SpecError: invalid input, before anything runs (:func:`expand_jobs`).
    """
    modes, skipped = _available_modes(_split(modes), say)
    hs = parse_horizons(horizons) if isinstance(horizons, str) else list(horizons)
    jobs = expand_jobs(
        _split(scenarios),
        modes,
        hs,
        ablate=ablate,
        weights_file=weights_file,
        realtime=realtime,
        duration=duration,
        generated_dir=generated_dir,
        use_generated=use_generated,
        robot=robot,
        laws=_split(laws),
    )
    where = f"Dask scheduler {scheduler}" if scheduler else f"{workers or os.cpu_count()} processes"
    say(f"compare: {len(jobs)} runs on {where}")
    prepare_solvers(jobs, say=say)
    rows = run_sweep(jobs, workers=workers, scheduler=scheduler, progress=say)
    return CompareOutcome(rows, write_outputs(rows, out), skipped)
