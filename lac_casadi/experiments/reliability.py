"""Reliability campaign: external pushes, injected solver faults, a cut time budget and a soak, in the closed loop.

Each function runs :func:`~lac_casadi.sim.simulate.simulate` and returns plain
figures (dicts of numbers); ``benchmarks/reliability.py`` and
``benchmarks/soak.py`` run the full campaign, the tests short versions.

What the figures count:

* ``limit_violations``: control steps with a joint beyond its limit (every step, either loop).
* ``nonfinite_log_rows``: rows of the time-series log whose q, q_d or tau holds a NaN or an
  infinity (one row every ``log_rows_every`` control steps; a run whose state or torques go
  non-finite also stops, see ``stopped_early``).
* ``outcomes``: every solve of the planner's solver, before any injected fault, by
  :func:`solver_outcome` (``gn-rti``'s one-step cap is a completed RTI step, not a failure).
* ``min_distance_m``: the smallest capsule pair distance over the distance samples, taken every
  ``distance_every`` control steps (:attr:`RunSettings.distance_every`), not every step.
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..codegen.emit import gn_tolerances
from ..robots.model import RobotModel
from ..sim.choice import pick_solver, planner_problem
from ..sim.notices import Notices
from ..sim.simulate import FaultInjection, RunResult, RunSettings, simulate

if TYPE_CHECKING:
    from ..nlp import LacProblem, LacResult, PlanRequest, Solver, Weights
    from ..tasks.scenarios import Scenario
    from ..tasks.trajectory import PoseTrajectory

__all__ = [
    "CAP_REACHED",
    "CONVERGED",
    "FAILED",
    "OUTCOMES",
    "Push",
    "RecordingSolver",
    "budget_run",
    "discard_causes",
    "fault_run",
    "nonfinite_log_rows",
    "push_run",
    "push_schedule",
    "random_targets",
    "recovery_times",
    "rss_bytes",
    "soak",
    "solver_outcome",
]

CONVERGED, CAP_REACHED, FAILED = "converged", "cap reached", "failed"
OUTCOMES = (CONVERGED, CAP_REACHED, FAILED)
# The status texts of a usable plan returned at the iteration cap (CasADi's sqpmethod, the
# generated sqpmethod kinds, Ipopt, SciPy SLSQP); a sequential solve names each step's.
_CAP_STATUSES = ("Maximum_Iterations_Exceeded", "Iteration limit reached")


def solver_outcome(solver: Solver, result: LacResult) -> str:
    """How one solve ended: :data:`CONVERGED`, :data:`CAP_REACHED` or :data:`FAILED`.

    A result that is neither a success nor best effort failed (what the loop discards).
    ``gn-rti`` (mode ``rti``) takes one Gauss-Newton step by design: it succeeds when the step was
    taken (the QP solved, every evaluation finite, the plan inside the joint bounds and velocity
    limits), with the status ``Solve_Succeeded``, so reaching its one-step cap is a success. Such
    a result converged when the step's inf-norm (``last_stats.step_inf``) is within ``gn``'s step
    tolerance (:func:`~lac_casadi.codegen.emit.gn_tolerances`), and reached its cap otherwise.
    Any other usable result reached the cap when its status says so.

    Args:
        solver: The solver that produced ``result``, right after the solve (its ``last_stats``
            are that solve's).
        result: The solve's result.
    """
    if not (result.success or result.best_effort):
        return FAILED
    stats = solver.last_stats
    if solver.method == "gn-rti" and stats is not None:
        return CONVERGED if stats.step_inf <= gn_tolerances(solver.options)[0] else CAP_REACHED
    return CAP_REACHED if any(s in result.status for s in _CAP_STATUSES) else CONVERGED


class RecordingSolver:
    """A solver for :func:`simulate` that counts the outcome of every solve (:func:`solver_outcome`).

    Args:
        solver: The solver that solves.

    Attributes:
        outcomes: Solves by outcome (every key of :data:`OUTCOMES`).
    """

    def __init__(self, solver: Solver) -> None:
        self.solver = solver
        self.outcomes: Counter[str] = Counter({k: 0 for k in OUTCOMES})

    @property
    def problem(self) -> LacProblem:
        """The wrapped solver's problem."""
        return self.solver.problem

    @property
    def name(self) -> str:
        """The wrapped solver's ``<formulation>/<label>``."""
        return self.solver.name

    def solve(
        self,
        request: PlanRequest,
        weights: Weights | None = None,
        warm: LacResult | None = None,
        *,
        skip_checks: bool = False,
        evaluate: bool = True,
    ) -> LacResult:
        """The wrapped solver's :meth:`~lac_casadi.nlp.Solver.solve`, counted."""
        res = self.solver.solve(request, weights, warm, skip_checks=skip_checks, evaluate=evaluate)
        self.outcomes[solver_outcome(self.solver, res)] += 1
        return res


def _recording_solver(robot: RobotModel, settings: RunSettings) -> RecordingSolver:
    """The solver a run of ``settings`` would pick (:func:`~lac_casadi.sim.choice.pick_solver`), counted."""
    return RecordingSolver(pick_solver(planner_problem(robot, settings), settings, Notices()))


def nonfinite_log_rows(log: dict[str, np.ndarray]) -> int:
    """Rows of a run's time-series log whose q, q_d or tau holds a NaN or an infinity."""
    bad = np.zeros(len(log["t"]), dtype=bool)
    for key in ("q", "q_d", "tau"):
        values = np.asarray(log[key], dtype=float)
        if values.size:
            bad |= ~np.all(np.isfinite(values.reshape(len(values), -1)), axis=1)
    return int(bad.sum())


def discard_causes(failures: list[tuple[float, str]]) -> dict[str, int]:
    """Discarded solves by cause, from their statuses (:class:`~lac_casadi.sim.schedule.PlanSchedule`).

    ``injected failure`` (a result an injected fault flagged failed), ``non-finite plan`` (a plan
    flagged usable but not finite: what an injected NaN fault makes), ``over budget`` (a solve
    slower than the time budget, or one an injected overrun made so) and ``solver`` (any other:
    the solver's own failures).
    """
    causes = {"injected failure": 0, "non-finite plan": 0, "over budget": 0, "solver": 0}
    for _, status in failures:
        if status.startswith("injected fault"):
            causes["injected failure"] += 1
        elif status.startswith("non-finite plan discarded"):
            causes["non-finite plan"] += 1
        elif status.startswith("over budget"):
            causes["over budget"] += 1
        else:
            causes["solver"] += 1
    return causes


def _run_figures(res: RunResult, settings: RunSettings, solver: RecordingSolver) -> dict[str, Any]:
    """The figures every part reports of a run."""
    return {
        "solver": solver.name,
        "updates": len(res.log["solve_ms"]),
        "outcomes": dict(solver.outcomes),
        "failed_solves": res.metrics["failed_solves"],
        "limit_violations": res.metrics["limit_violations"],
        "nonfinite_log_rows": nonfinite_log_rows(res.log),
        "log_rows": len(res.log["t"]),
        "log_rows_every": settings.log_every,
        "position_max_m": res.metrics["position_max_m"],
        "min_distance_m": res.metrics["min_distance_m"],
        "distance_every": settings.distance_every,
        "stopped_early": res.stopped_early,
    }


@dataclass(frozen=True)
class Push:
    """A constant force on one body for a while."""

    t_start: float  # [s]
    t_end: float  # [s]
    body: str
    force: tuple[float, float, float]  # world frame [N]


def push_schedule(
    robot: RobotModel,
    n: int,
    seed: int,
    *,
    start: float = 0.5,
    spacing: float = 2.5,
    max_force: float = 50.0,
    duration: tuple[float, float] = (0.05, 0.3),
) -> list[Push]:
    """``n`` seeded pushes, one every ``spacing`` s from ``start``: up to ``max_force`` N on a random moving link."""
    rng = np.random.default_rng(seed)
    arm_ids = set(robot.joint_ids)
    links = []
    for cap in robot.capsules:  # the links that carry a capsule and are moved by an arm joint
        if robot.joint_ancestors(robot.pin_model.frames[robot.frame_id(cap.link)].parentJoint) & arm_ids:
            links.append(cap.link)
    pushes = []
    for k in range(n):
        t0 = start + k * spacing
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        force = rng.uniform(0.2, 1.0) * max_force * direction
        pushes.append(Push(t0, t0 + rng.uniform(*duration), links[int(rng.integers(len(links)))], tuple(force)))
    return pushes


def _force_fn(pushes: list[Push]) -> Callable[[float], tuple[str, np.ndarray] | None]:
    """The external force of the pushes at time t [s]: (body, force [N]) or ``None``."""

    def f(t: float) -> tuple[str, np.ndarray] | None:
        for p in pushes:
            if p.t_start <= t < p.t_end:
                return p.body, np.asarray(p.force)
        return None

    return f


def recovery_times(t: np.ndarray, error: np.ndarray, pushes: list[Push], tol: float = 0.01) -> np.ndarray:
    """Per push: the time from its end until the flange error is below ``tol`` for good (until the next push).

    ``inf`` when it never gets there before the next push (or the end of the log).
    """
    err = np.asarray(error).max(axis=1) if np.ndim(error) == 2 else np.asarray(error)
    out = []
    for k, p in enumerate(pushes):
        stop = pushes[k + 1].t_start if k + 1 < len(pushes) else t[-1] + 1e-9
        window = (t >= p.t_end) & (t < stop)
        if not window.any():
            out.append(np.inf)
            continue
        tw, ew = t[window], err[window]
        if ew[-1] >= tol:
            out.append(np.inf)
            continue
        above = np.flatnonzero(ew >= tol)
        out.append(0.0 if above.size == 0 else float(tw[above[-1] + 1] - p.t_end))
    return np.array(out)


def _scenario_run(
    robot: RobotModel, scenario: Scenario, settings: RunSettings, **kw: Any
) -> tuple[RunResult, RecordingSolver]:
    """One run of ``scenario`` under ``settings`` (``kw``: more of :func:`simulate`'s arguments), with
    the solver the settings pick (:func:`~lac_casadi.sim.choice.pick_solver`) counting its solves."""
    solver = _recording_solver(robot, settings)
    res = simulate(
        robot,
        scenario.trajectory,
        scenario.q_init,
        settings,
        weights=scenario.weights,
        gains=scenario.gains,
        attach_bar=scenario.bar,
        solver=solver,
        **kw,
    )
    return res, solver


def push_run(
    robot: RobotModel,
    scenario: Scenario,
    n: int,
    seed: int,
    *,
    mode: str = "rti",
    use_generated: bool = True,
    build_generated: bool = False,
    **kw: Any,
) -> dict[str, Any]:
    """``n`` pushes during one scenario run (held at its final pose after the trajectory ends).

    ``use_generated`` and ``build_generated`` are :class:`RunSettings`'; ``kw`` goes to
    :func:`push_schedule`.

    Returns the figures of every part (see the module notes) and ``pushes``, ``worst_recovery_s``,
    ``unrecovered`` (pushes after which the flange error was not back below 1 cm within 2 s, or
    not before the next push) and ``max_force_n``.
    """
    spacing = kw.pop("spacing", 2.5)
    pushes = push_schedule(robot, n, seed, spacing=spacing, **kw)
    duration = max(scenario.duration, pushes[-1].t_start + spacing)
    settings = RunSettings(
        duration=duration,
        mode=mode,
        horizon=scenario.horizon,
        use_generated=use_generated,
        build_generated=build_generated,
    )
    res, solver = _scenario_run(robot, scenario, settings, external_force=_force_fn(pushes))
    rec = recovery_times(res.log["t"], res.log["pos_err"], pushes)
    return {
        **_run_figures(res, settings, solver),
        "pushes": len(pushes),
        "worst_recovery_s": float(rec.max()),
        "unrecovered": int(np.sum(rec > 2.0)),
        "max_force_n": float(max(np.linalg.norm(p.force) for p in pushes)),
    }


def fault_run(
    robot: RobotModel, scenario: Scenario, rate: float, kind: str, *, seed: int = 0, mode: str = "rti", **kw: Any
) -> dict[str, Any]:
    """One scenario run with a fraction ``rate`` of the solves corrupted (see :class:`FaultInjection`).

    Returns the figures of every part (see the module notes), ``injected_faults`` and
    ``discarded`` (the discarded solves by cause, :func:`discard_causes`): every injected fault is
    caught when the causes other than ``solver`` add up to ``injected_faults``.
    """
    budget = kw.pop("budget_ms", 1000.0 if kind in ("overrun", "mixed") else None)
    settings = RunSettings(
        duration=kw.pop("duration", scenario.duration),
        mode=mode,
        horizon=scenario.horizon,
        budget_ms=budget,
        faults=FaultInjection(rate, kind, seed),
        **kw,
    )
    res, solver = _scenario_run(robot, scenario, settings)
    return {
        **_run_figures(res, settings, solver),
        "injected_faults": int(res.extra.get("injected_faults", 0)),
        "discarded": discard_causes(res.failures),
    }


def budget_run(
    robot: RobotModel, scenario: Scenario, budget_ms: float, duration: float, *, mode: str = "rti", **kw: Any
) -> dict[str, Any]:
    """One scenario run with a time budget of ``budget_ms`` [ms] for every solve.

    Returns the figures of every part (see the module notes), ``discarded`` (by cause,
    :func:`discard_causes`) and ``q_d_max_offset_rad``: the largest |q_d - q_init| over the log
    [rad], zero when every update was cut and q_d stayed at the start plan.
    """
    settings = RunSettings(duration=duration, mode=mode, horizon=scenario.horizon, budget_ms=budget_ms, **kw)
    res, solver = _scenario_run(robot, scenario, settings)
    q_d = np.asarray(res.log["q_d"], dtype=float)
    offset = float(np.max(np.abs(q_d - scenario.q_init))) if q_d.size else 0.0
    return {
        **_run_figures(res, settings, solver),
        "discarded": discard_causes(res.failures),
        "q_d_max_offset_rad": offset,
    }


def rss_bytes(*, trim: bool = False) -> int:
    """Resident set size of this process [bytes] (Linux).

    Args:
        trim: First collect garbage and hand the C heap's free memory back to the system
            (glibc's ``malloc_trim``), so that memory freed but kept by the allocator is not
            counted.
    """
    import ctypes
    import gc
    import os

    if trim:
        gc.collect()
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    with open("/proc/self/statm", encoding="ascii") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def random_targets(
    robot: RobotModel, q_home: np.ndarray, duration: float, seed: int, every: float = 2.0
) -> PoseTrajectory:
    """Min-jerk flange motion through the poses of random collision-free configurations near ``q_home``.

    The targets are reachable by construction: each is the forward kinematics
    of a configuration within 0.4 rad of home, inside the limits (15° margin),
    whose capsules keep 8 cm apart.
    """
    from ..control.impedance import ImpedanceController
    from ..symbolic.kinematics import SymbolicModel
    from ..tasks.trajectory import min_jerk

    rng = np.random.default_rng(seed)
    ctrl, sym = ImpedanceController(robot), SymbolicModel(robot)
    margin = np.radians(15.0)
    times, pos, rot = [0.0], [], []
    p, R = ctrl.flange_poses(q_home)
    pos.append(p)
    rot.append(R)
    t = 0.0
    while t + every <= duration:
        for _ in range(200):
            q = np.clip(q_home + rng.uniform(-0.4, 0.4, robot.nq), robot.lower + margin, robot.upper - margin)
            if not len(robot.pairs) or float(np.min(np.asarray(sym.capsule_distances(q)))) > 0.08:
                break
        t += every
        p, R = ctrl.flange_poses(q)
        times.append(t)
        pos.append(p)
        rot.append(R)
    return min_jerk(times, pos, rotations=rot)


def soak(
    robot: RobotModel,
    q_home: np.ndarray,
    duration: float,
    *,
    seed: int = 0,
    mode: str = "rti",
    horizon: int = 10,
    **kw: Any,
) -> dict[str, Any]:
    """A long realtime run on random reachable targets: memory, solve-time drift and limits.

    Memory is the process RSS after a warm-up run (one tenth as long, other targets) and after
    the soak run, both once the run's arrays are freed and the C heap trimmed
    (:func:`rss_bytes`): a run preallocates its logs and fills them as it goes, so RSS sampled
    during a run grows with the log even without a leak. The
    time-series log keeps one row every 100 control steps (``log_rows_every``); the metrics see
    every step.

    Returns the figures of every part (see the module notes) and ``simulated_s``, ``wall_s``,
    ``memory_growth`` (the RSS after the soak run over the RSS after the warm-up run, minus one),
    both RSS [MB], and the median solve time [ms] over the first fifth after the first 10 % and
    over the last fifth.
    """
    settings = RunSettings(duration=duration, mode=mode, horizon=horizon, realtime=True, log_every=100, **kw)
    solver = _recording_solver(robot, settings)
    warm_up = dataclasses.replace(settings, duration=0.1 * duration)
    simulate(robot, random_targets(robot, q_home, warm_up.duration, seed + 1), q_home, warm_up, solver=solver.solver)
    rss_warm = rss_bytes(trim=True)
    traj = random_targets(robot, q_home, duration, seed)
    t0 = time.perf_counter()
    res = simulate(robot, traj, q_home, settings, solver=solver)
    wall = time.perf_counter() - t0
    ms = res.log["solve_ms"]
    k = len(ms)
    first, last = ms[k // 10 : k // 10 + max(k // 5, 1)], ms[-max(k // 5, 1) :]
    figures = {
        **_run_figures(res, settings, solver),
        "simulated_s": duration,
        "wall_s": wall,
        "solve_ms_median_first": float(np.median(first)) if k else 0.0,
        "solve_ms_median_last": float(np.median(last)) if k else 0.0,
    }
    del traj, res, ms, first, last  # the run's arrays: what is left after them is what the run kept
    rss_end = rss_bytes(trim=True)
    figures["memory_growth"] = float(rss_end / rss_warm - 1.0)
    figures["rss_mb_after_warmup"], figures["rss_mb_end"] = float(rss_warm / 2**20), float(rss_end / 2**20)
    return figures
