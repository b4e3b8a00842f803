"""The bench's motions: the elbows-close rollout of the table and the rollout where limits bind.

Both are flange targets for :func:`~lac_casadi.nlp.rollout` on the bundled dual iiwa 14:
the left arm as given, the right arm its mirror image (:func:`dual_arm`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..nlp import LacProblem, interpolated_targets

__all__ = [
    "ELBOWS_CLOSE",
    "HOME",
    "MIRROR",
    "TargetFn",
    "bench_cycle_targets",
    "bench_start_and_targets",
    "binding_start_and_targets",
    "dual_arm",
]

TargetFn = Callable[[float], tuple[np.ndarray, np.ndarray]]
"""``target(t) -> (p (n_arms, 3) [m], R (n_arms, 3, 3))``: the flange targets at time t [s]."""

HOME = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0])
# The left arm of a configuration whose upper arms are 2 cm apart (right arm mirrored).
ELBOWS_CLOSE = np.array([-0.392874, 1.694395, 0.624663, -1.113512, 0.00018, 1.4099, 0.0])
MIRROR = np.array([-1, 1, -1, 1, -1, 1, -1])  # joint signs of the right arm's mirror image


def dual_arm(arm: np.ndarray) -> np.ndarray:
    """Dual-arm configuration: the left arm as given, the right arm its mirror image."""
    return np.concatenate([arm, arm * MIRROR])


def bench_start_and_targets(problem: LacProblem, duration: float = 1.0) -> tuple[np.ndarray, TargetFn]:
    """The bench's start configuration and target trajectory."""
    return dual_arm(HOME), interpolated_targets(problem, dual_arm(HOME), dual_arm(ELBOWS_CLOSE), duration)


def bench_cycle_targets(problem: LacProblem, duration: float = 1.0, hold: float = 0.5) -> tuple[np.ndarray, TargetFn]:
    """The bench's motion (:func:`bench_start_and_targets`) there and back, repeated.

    Over ``duration`` [s] to the elbows-close pose, held for ``hold`` [s], back over
    ``duration``, held, and so on (period 2 (duration + hold)), so that a long rollout keeps
    moving instead of holding the end pose after the first second.
    """
    q0, forth = bench_start_and_targets(problem, duration)
    back = interpolated_targets(problem, dual_arm(ELBOWS_CLOSE), q0, duration)
    half = duration + hold

    def target(t: float) -> tuple[np.ndarray, np.ndarray]:
        phase = t % (2 * half)
        return forth(phase) if phase < half else back(phase - half)

    return q0, target


def _path_targets(problem: LacProblem, q_path: Callable[[float], np.ndarray], period: float) -> TargetFn:
    """Flange targets that are the FK poses of the periodic joint path ``q_path(t)``, memoised per instant."""
    fks = [problem.sym.fk(arm.flange_frame) for arm in problem.robot.arms]
    cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def target(t: float) -> tuple[np.ndarray, np.ndarray]:
        phase = round(t % period, 9)  # the rollout samples a grid: its instants repeat every period
        if phase not in cache:
            poses = [fk(q_path(phase)) for fk in fks]
            cache[phase] = (
                np.array([np.asarray(p).ravel() for p, _ in poses]),
                np.array([np.asarray(R) for _, R in poses]),
            )
        return cache[phase]

    return target


def binding_start_and_targets(
    problem: LacProblem, *, overshoot: float = np.radians(0.5), speed_factor: float = 2.0
) -> tuple[np.ndarray, TargetFn]:
    """Start and targets of a rollout in which joint bounds and velocity limits bind.

    The targets are the flange poses of a joint-space path (the problem's own FK), period 2 s:

    * 0.0-0.3 s: the left elbow (joint 4) moves from 10 deg inside its lower bound to
      ``overshoot`` [rad] beyond it (cosine profile, below its velocity limit);
    * 0.3-1.0 s: held there, while the right arm swings joints 1 and 2 through one sine
      period of 0.5 s (0.4-0.9 s) whose peak joint speeds are ``speed_factor`` times the
      velocity limits (``LacProblem.max_step() / dt``);
    * 1.0-1.3 s: the elbow returns; 1.4-1.9 s: the left arm swings the same way.

    The elbow angle of the iiwa is fixed by the flange pose (the shoulder-wrist distance),
    so the held targets put it on its bound: a target exactly at the bound would be held
    about 3e-4 rad inside by the joint-limit band of eq. 9, hence the small overshoot, which
    moves the flange by a few mm (within ``pose_tolerance``); every other target is exactly
    reachable. During the swings the targets need joint speeds above the limits.

    Returns:
        ``(q_start, target)``: the start at rest [rad] and ``target(t) -> (p, R)``.
    """
    lower, _ = problem.bounds()
    n_arm = len(HOME)
    start_arm = HOME.copy()
    start_arm[3] = lower[3] + np.radians(10.0)
    q_start = dual_arm(start_arm)
    to_limit = np.zeros_like(q_start)
    to_limit[3] = lower[3] - overshoot - q_start[3]
    speed = problem.max_step() / problem.config.dt  # [rad/s]
    omega = 2 * np.pi / 0.5  # [rad/s] one swing period of 0.5 s
    swing = np.where(np.isfinite(speed), speed_factor * speed / omega, 0.0)
    swings = []
    for first in (n_arm, 0):  # right arm, then left
        a = np.zeros_like(q_start)
        a[first : first + 2] = swing[first : first + 2]
        swings.append(a)

    def ramp(s: float) -> float:
        return 0.5 - 0.5 * np.cos(np.pi * min(max(s, 0.0), 1.0))

    def pulse(t: float, t0: float) -> float:
        return float(np.sin(omega * (t - t0))) if t0 <= t <= t0 + 0.5 else 0.0

    def q_path(t: float) -> np.ndarray:
        elbow = ramp(t / 0.3) - ramp((t - 1.0) / 0.3)
        return q_start + elbow * to_limit + pulse(t, 0.4) * swings[0] + pulse(t, 1.4) * swings[1]

    return q_start, _path_targets(problem, q_path, 2.0)
