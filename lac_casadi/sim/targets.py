"""The flange targets a run follows: the trajectory interface sim reads, sampled once per run.

The target accelerations are not part of the interface: :meth:`Targets.sample` takes them as the
finite difference of the sampled twists over the control grid, so any trajectory provides them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["PoseSampler", "Targets", "Trajectory", "twist_derivative"]

# (p (n_arms, 3) [m], R (n_arms, 3, 3), v (n_arms, 6) world twist [m/s, rad/s]), or batched with a leading axis.
PoseSample = tuple[np.ndarray, np.ndarray, np.ndarray]


@runtime_checkable
class PoseSampler(Protocol):
    """Desired flange poses over time, one time at a time (the least a run needs)."""

    def sample(self, t: float) -> PoseSample:
        """``(p (n_arms, 3) [m], R (n_arms, 3, 3), v (n_arms, 6) [m/s, rad/s])`` at time ``t`` [s]."""
        ...


@runtime_checkable
class Trajectory(PoseSampler, Protocol):
    """Desired flange poses that can also be sampled at many times at once
    (:class:`~lac_casadi.tasks.trajectory.PoseTrajectory` is one)."""

    def sample_many(self, ts: np.ndarray) -> PoseSample:
        """:meth:`sample` at every time of ``ts`` (T,): p (T, n_arms, 3), R (T, n_arms, 3, 3), v (T, n_arms, 6)."""
        ...


@dataclass(frozen=True)
class Targets:
    """The targets of every control step, sampled once: row i is control step i.

    Attributes:
        positions: (T, n_arms, 3) flange positions [m].
        rotations: (T, n_arms, 3, 3) flange rotations (world from flange).
        twists: (T, n_arms, 6) world twists [m/s, rad/s].
        accelerations: (T, n_arms, 6) world accelerations, the time derivative of ``twists``
            [m/s^2, rad/s^2] (:func:`twist_derivative` over the control grid).
    """

    positions: np.ndarray
    rotations: np.ndarray
    twists: np.ndarray
    accelerations: np.ndarray

    @classmethod
    def sample(cls, trajectory: PoseSampler, n_steps: int, dt: float) -> Targets:
        """The targets at the control steps 0 .. n_steps - 1 of ``dt`` [s]: batched when ``trajectory``
        is a :class:`Trajectory`, else one :meth:`PoseSampler.sample` call per step. The
        accelerations are :func:`twist_derivative` of the sampled twists with ``dt``."""
        ts = np.arange(n_steps) * dt
        if isinstance(trajectory, Trajectory):
            p, R, v = trajectory.sample_many(ts)
        else:
            rows = [trajectory.sample(float(t)) for t in ts]
            p, R, v = (np.array([r[k] for r in rows]) for k in range(3))
        return cls(p, R, v, twist_derivative(v, dt))

    def __len__(self) -> int:
        return len(self.positions)


def twist_derivative(twists: np.ndarray, dt: float) -> np.ndarray:
    """The time derivative of twists sampled every ``dt`` [s] along axis 0 [m/s^2, rad/s^2].

    numpy's ``gradient``: central differences (v_(i+1) - v_(i-1)) / (2 dt) inside, whose error is
    dt^2 / 6 max|d^3 v / dt^3|; one-sided (v_1 - v_0) / dt and (v_(T-1) - v_(T-2)) / dt at the
    two ends, error dt / 2 max|d^2 v / dt^2|. A single row has no derivative: zero.
    """
    v = np.asarray(twists, dtype=float)
    if len(v) < 2:
        return np.zeros_like(v)
    return np.gradient(v, dt, axis=0)
