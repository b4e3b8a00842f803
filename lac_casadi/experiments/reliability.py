"""Reliability campaign: external pushes, injected solver faults and a soak, measured in the closed loop.

Each function runs :func:`~lac_casadi.sim.simulate.simulate` and returns plain
figures (dicts of numbers); ``benchmarks/reliability.py`` and
``benchmarks/soak.py`` run the full campaign, the tests short versions.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..robots.model import RobotModel
from ..sim.simulate import FaultInjection, RunSettings, simulate

if TYPE_CHECKING:
    from ..tasks.scenarios import Scenario
    from ..tasks.trajectory import PoseTrajectory

__all__ = ["Push", "fault_run", "push_run", "push_schedule", "random_targets", "recovery_times", "rss_bytes", "soak"]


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


def push_run(
    robot: RobotModel,
    scenario: Scenario,
    n: int,
    seed: int,
    *,
    mode: str = "rti",
    use_generated: bool = True,
    **kw: Any,
) -> dict[str, Any]:
    """``n`` pushes during one scenario run (held at its final pose after the trajectory ends)."""
    spacing = kw.pop("spacing", 2.5)
    pushes = push_schedule(robot, n, seed, spacing=spacing, **kw)
    duration = max(scenario.duration, pushes[-1].t_start + spacing)
    res = simulate(
        robot,
        scenario.trajectory,
        scenario.q_init,
        RunSettings(duration=duration, mode=mode, horizon=scenario.horizon, use_generated=use_generated),
        weights=scenario.weights,
        gains=scenario.gains,
        attach_bar=scenario.bar,
        external_force=_force_fn(pushes),
    )
    rec = recovery_times(res.log["t"], res.log["pos_err"], pushes)
    nan_states = 0 if res.stopped_early is None else 1
    return {
        "pushes": len(pushes),
        "worst_recovery_s": float(rec.max()),
        "unrecovered": int(np.sum(rec > 2.0)),
        "limit_violations": res.metrics["limit_violations"],
        "nan_states": nan_states + int(not np.all(np.isfinite(res.log["q"]))),
        "max_force_n": float(max(np.linalg.norm(p.force) for p in pushes)),
        "position_max_m": res.metrics["position_max_m"],
        "min_distance_m": res.metrics["min_distance_m"],
        "failed_solves": res.metrics["failed_solves"],
        "stopped_early": res.stopped_early,
    }


def fault_run(
    robot: RobotModel, scenario: Scenario, rate: float, kind: str, *, seed: int = 0, mode: str = "rti", **kw: Any
) -> dict[str, Any]:
    """One scenario run with a fraction ``rate`` of the solves corrupted (see :class:`FaultInjection`)."""
    budget = kw.pop("budget_ms", 1000.0 if kind in ("overrun", "mixed") else None)
    settings = RunSettings(
        duration=kw.pop("duration", scenario.duration),
        mode=mode,
        horizon=scenario.horizon,
        budget_ms=budget,
        faults=FaultInjection(rate, kind, seed),
        **kw,
    )
    res = simulate(
        robot,
        scenario.trajectory,
        scenario.q_init,
        settings,
        weights=scenario.weights,
        gains=scenario.gains,
        attach_bar=scenario.bar,
    )
    return {
        "updates": len(res.log["solve_ms"]),
        "failed_solves": res.metrics["failed_solves"],
        "injected_faults": res.extra.get("injected_faults", 0),
        "nan_q_d": int(np.sum(~np.isfinite(res.log["q_d"]))),
        "position_max_m": res.metrics["position_max_m"],
        "min_distance_m": res.metrics["min_distance_m"],
        "limit_violations": res.metrics["limit_violations"],
        "stopped_early": res.stopped_early,
    }


def rss_bytes() -> int:
    """Resident set size of this process [bytes] (Linux)."""
    import os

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

    Memory is the process RSS, sampled every simulated second; growth is
    measured from the end of the warm-up (the first 10 % of the run).
    """
    traj = random_targets(robot, q_home, duration, seed)
    samples = []  # (fraction, rss [bytes])

    def progress(fraction: float) -> None:
        if not samples or fraction - samples[-1][0] >= 1.0 / max(duration, 1.0):
            samples.append((fraction, rss_bytes()))

    t0 = time.perf_counter()
    res = simulate(
        robot,
        traj,
        q_home,
        RunSettings(duration=duration, mode=mode, horizon=horizon, realtime=True, log_every=100, **kw),
        progress=progress,
    )
    wall = time.perf_counter() - t0
    samples.append((1.0, rss_bytes()))
    frac = np.array([f for f, _ in samples])
    rss = np.array([r for _, r in samples], dtype=float)
    warm = rss[np.searchsorted(frac, 0.1)]
    ms = res.log["solve_ms"]
    k = len(ms)
    first, last = ms[k // 10 : k // 10 + max(k // 5, 1)], ms[-max(k // 5, 1) :]
    return {
        "simulated_s": duration,
        "wall_s": wall,
        "updates": k,
        "memory_growth": float(rss[-1] / warm - 1.0),
        "rss_mb_after_warmup": float(warm / 2**20),
        "rss_mb_end": float(rss[-1] / 2**20),
        "solve_ms_median_first": float(np.median(first)) if k else 0.0,
        "solve_ms_median_last": float(np.median(last)) if k else 0.0,
        "limit_violations": res.metrics["limit_violations"],
        "failed_solves": res.metrics["failed_solves"],
        "position_max_m": res.metrics["position_max_m"],
        "min_distance_m": res.metrics["min_distance_m"],
        "nan_states": int(res.stopped_early is not None),
    }
