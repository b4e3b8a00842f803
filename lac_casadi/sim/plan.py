"""The desired configuration over time: a plan's knots, and the safety rate limit of the applied q_d."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["QD_RATE_SLACK", "Plan", "VelocityLimits", "rate_limit_q_d"]

# A step beyond the rate limit by more than this factor is clamped (loop.c's LAC_QD_RATE_SLACK).
QD_RATE_SLACK = 1.0 + 1e-9


class Plan:
    """A piecewise-linear q_d(t) through knots; held constant outside them.

    Args:
        times: (K,) knot times [s], increasing.
        values: (K, nq) q_d at the knots [rad].
    """

    def __init__(self, times: np.ndarray, values: np.ndarray) -> None:
        self.times, self.values = np.asarray(times, dtype=float), np.asarray(values, dtype=float)

    def __call__(self, t: float) -> np.ndarray:
        """q_d(t) (nq,) [rad]: linear between the knots around ``t``, the first or last knot outside."""
        ts = self.times
        if t <= ts[0]:
            return self.values[0].copy()
        if t >= ts[-1]:
            return self.values[-1].copy()
        k = int(np.searchsorted(ts, t, side="right")) - 1
        s = (t - ts[k]) / (ts[k + 1] - ts[k])
        return (1 - s) * self.values[k] + s * self.values[k + 1]


def rate_limit_q_d(q_d: np.ndarray, previous: np.ndarray, max_step: np.ndarray) -> tuple[np.ndarray, bool]:
    """The applied q_d: ``q_d`` moved at most ``max_step`` from the q_d applied at the step before.

    Per joint j, ``previous[j] + clip(q_d[j] - previous[j], -max_step[j], max_step[j])`` where the
    step exceeds ``max_step[j]`` by more than the factor :data:`QD_RATE_SLACK` (a plan that runs at
    its limit reaches it up to rounding, which is not a jump); a joint the clip leaves alone keeps
    ``q_d[j]`` itself (not ``previous + (q_d - previous)``,
    which can differ in the last bit), so q_d is the plan's exactly wherever the limit is
    idle. The compiled loop (``lac_rate_limit`` in ``codegen/loop.c``) does the same
    operations, bit for bit.

    Args:
        q_d: (nq,) the plan's q_d at this step [rad].
        previous: (nq,) the q_d applied at the step before (q_init before the first) [rad].
        max_step: (nq,) the largest change in one step [rad]; ``inf`` for no limit.

    Returns:
        ``(q_d, limited)``: the applied q_d (nq,) [rad], and whether the limit changed it.
    """
    delta = q_d - previous
    lim = max_step * QD_RATE_SLACK
    above, below = delta > lim, delta < -lim
    if not (above.any() or below.any()):
        return q_d, False
    return np.where(above, previous + max_step, np.where(below, previous - max_step, q_d)), True


@dataclass(frozen=True)
class VelocityLimits:
    """The joint speeds a run's q_d keeps to: a fraction of the model's velocity limits.

    Attributes:
        v_max: (nq,) the model's joint velocity limits [rad/s] (``inf`` or <= 0: none).
        fraction: The planner's velocity fraction (:class:`~lac_casadi.nlp.ProblemConfig`) [-].
        dt: The control step [s].
    """

    v_max: np.ndarray
    fraction: float
    dt: float

    @property
    def limited(self) -> np.ndarray:
        """(nq,) which joints have a velocity limit."""
        return np.isfinite(self.v_max) & (self.v_max > 0)

    @property
    def q_d_step(self) -> np.ndarray:
        """(nq,) the safety rate limit of the applied q_d [rad per control step] (``inf``: none)."""
        return np.where(self.limited, self.v_max, np.inf) * self.fraction * self.dt

    def speed_ratio(self, plan: Plan) -> float | None:
        """The plan's fastest joint speed between knots over ``fraction * v_max`` [-]; ``None``
        when no joint has a limit."""
        has_limit = self.limited
        speed = np.abs(np.diff(plan.values, axis=0))[:, has_limit] / np.diff(plan.times)[:, None]
        if not speed.size:
            return None
        return float(np.max(speed / (self.v_max[has_limit] * self.fraction)))
