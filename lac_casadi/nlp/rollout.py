"""A kinematic rollout: repeated look-ahead updates along a target trajectory, without simulation.

The robot is assumed to follow each plan's first step exactly. This isolates
the planner (warm starts, iteration counts, solve times) from the controller;
the closed loop with dynamics lives in the runtime.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .config import Weights
from .problem import LacProblem
from .result import LacResult
from .solvers import Solver

__all__ = ["RolloutResult", "circle_targets", "interpolated_targets", "rollout"]

TargetFn = Callable[[float], tuple[np.ndarray, np.ndarray]]


def circle_targets(problem: LacProblem, q_start: np.ndarray, radius: float = 0.05, period: float = 2.0) -> TargetFn:
    """Flange targets that start at ``q_start``'s flange poses and circle in the world y-z plane.

    The arms circle in mirror image (left counter-clockwise seen from the
    front, right clockwise); orientations are held.

    Returns:
        ``target(t) -> (p, R)`` with p (n_arms, 3) [m] and R (n_arms, 3, 3).
    """
    p0, R0 = [], []
    for arm in problem.robot.arms:
        p, R = problem.sym.fk(arm.flange_frame)(q_start)
        p0.append(np.asarray(p).ravel())
        R0.append(np.asarray(R))
    p0, R0 = np.array(p0), np.array(R0)
    signs = np.array([1.0 if k % 2 == 0 else -1.0 for k in range(len(p0))])
    omega = 2 * np.pi / period

    def target(t: float):
        s, c = np.sin(omega * t), 1 - np.cos(omega * t)
        offset = np.stack([np.zeros_like(signs), signs * s, np.full_like(signs, c)], axis=1)
        return p0 + radius * offset, R0

    return target


def interpolated_targets(problem: LacProblem, q_from: np.ndarray, q_to: np.ndarray, duration: float) -> TargetFn:
    """Flange targets moving from ``q_from``'s flange poses to ``q_to``'s over ``duration`` [s], then held.

    Positions follow a smooth (cosine) profile, rotations the geodesic between
    the two orientations with the same profile. The nullspace is free: only
    the flange poses are prescribed, not the configuration ``q_to``.
    """
    import pinocchio as pin

    def poses(q):
        out = []
        for arm in problem.robot.arms:
            p, R = problem.sym.fk(arm.flange_frame)(q)
            out.append((np.asarray(p).ravel(), np.asarray(R)))
        return out

    a, b = poses(q_from), poses(q_to)
    logs = [pin.log3(Ra.T @ Rb) for (_, Ra), (_, Rb) in zip(a, b)]

    def target(t: float):
        s = 0.5 - 0.5 * np.cos(np.pi * min(max(t / duration, 0.0), 1.0))
        p = np.array([pa + s * (pb - pa) for (pa, _), (pb, _) in zip(a, b)])
        R = np.array([Ra @ pin.exp3(s * w) for (_, Ra), w in zip(a, logs)])
        return p, R

    return target


@dataclass(frozen=True)
class RolloutResult:
    """Per-update results of a rollout."""

    results: tuple[LacResult, ...]

    @property
    def wall_times(self) -> np.ndarray:
        """Solve time of each update [s]."""
        return np.array([r.wall_time for r in self.results])

    @property
    def iterations(self) -> np.ndarray:
        """Solver iterations of each update."""
        return np.array([r.iterations for r in self.results])

    @property
    def success_rate(self) -> float:
        """Fraction of updates that succeeded."""
        return float(np.mean([r.success for r in self.results]))

    @property
    def closed_loop_costs(self) -> np.ndarray:
        """Weighted cost of each executed step (the first step of each plan)."""
        return np.array([r.stage_costs[0] for r in self.results])

    @property
    def executed_min_distance(self) -> float:
        """Smallest inter-arm capsule distance over the executed steps [m]."""
        return float(min(r.metrics.min_distance[0] for r in self.results))

    @property
    def commanded(self) -> np.ndarray:
        """(n_updates, nq) the first step of each plan, as commanded."""
        return np.array([r.q_traj[0] for r in self.results])


def rollout(
    problem: LacProblem,
    solver: Solver,
    q_start: np.ndarray,
    targets: TargetFn,
    n_updates: int,
    *,
    weights: Weights | None = None,
    warm_start: bool = True,
) -> RolloutResult:
    """Run ``n_updates`` look-ahead updates, each one horizon step (``dt``) after the last.

    Args:
        problem: The problem.
        solver: A solver of that problem.
        q_start: Configuration at t = 0; the robot is at rest there.
        targets: ``target(t) -> (p, R)`` flange targets at time t [s].
        n_updates: Number of updates.
        weights: Objective weights (defaults if ``None``).
        warm_start: Start each update from the previous plan shifted by one
            step; otherwise from the current configuration (cold).
    """
    dt, N = problem.config.dt, problem.horizon
    q_start = problem.robot.check_q(q_start, "q_start")
    history = [q_start.copy(), q_start.copy(), q_start.copy()]
    results, prev = [], None
    for u in range(n_updates):
        # times by step index: the same instant gets bitwise the same target in every update
        steps = [targets((u + k + 1) * dt) for k in range(N)]
        request = problem.request(
            history[-1], np.array(history[-3:]), np.array([s[0] for s in steps]), np.array([s[1] for s in steps])
        )
        result = solver.solve(request, weights, warm=prev if warm_start else None, skip_checks=True)
        results.append(result)
        prev = result
        history.append(result.q_traj[0].copy())
    return RolloutResult(tuple(results))
