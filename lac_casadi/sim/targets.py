"""The flange targets a run follows: the trajectory interface sim reads, sampled once per run."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["PoseSampler", "Targets", "Trajectory"]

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
    """

    positions: np.ndarray
    rotations: np.ndarray
    twists: np.ndarray

    @classmethod
    def sample(cls, trajectory: PoseSampler, n_steps: int, dt: float) -> Targets:
        """The targets at the control steps 0 .. n_steps - 1 of ``dt`` [s]: batched when ``trajectory``
        is a :class:`Trajectory`, else one :meth:`PoseSampler.sample` call per step."""
        ts = np.arange(n_steps) * dt
        if isinstance(trajectory, Trajectory):
            return cls(*trajectory.sample_many(ts))
        rows = [trajectory.sample(float(t)) for t in ts]
        return cls(*(np.array([r[k] for r in rows]) for k in range(3)))

    def __len__(self) -> int:
        return len(self.positions)
