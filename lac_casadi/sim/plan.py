"""The desired configuration over time: a plan's knots, and the safety rate limit of the applied q_d."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["QD_RATE_SLACK", "Plan", "VelocityLimits", "blend_switch", "rate_limit_q_d"]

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


def blend_switch(old: Plan, new: Plan, i: int, dt: float) -> Plan:
    """``new``, taking effect at control step i, with its start bent so that q_d and its velocity
    carry on from ``old`` (a velocity-continuous plan switch).

    A piecewise-linear plan makes q_d's velocity jump at every switch: the old plan's slope
    gives way to the new plan's first one. Here the new plan's knots up to the first one at
    least half a knot interval after t = i dt, t_a, are replaced by the cubic Hermite segment

        H(s) = h00(s) p_0 + h10(s) h v_0 + h01(s) p_a + h11(s) h v_a,   s = (t' - t) / h, h = t_a - t

    with h00 = 2s^3 - 3s^2 + 1, h10 = s^3 - 2s^2 + s, h01 = -2s^3 + 3s^2, h11 = s^3 - s^2, from
    p_0 = old(t) at the velocity v_0 = (old(t) - old(t - dt)) / dt (the finite difference the
    loops apply as dq_d) to p_a = new(t_a) at the slope v_a of the new plan's segment after t_a
    (0 after its last knot, where the plan holds). H is sampled at every control step, as
    knots (i + j) dt, so that the loops' linear interpolation returns H there exactly; the new
    plan's knots from t_a on are kept. A plan with fewer than two knots, or none far enough
    after t, is returned as it is.

    Args:
        old: The plan in effect until step i.
        new: The plan that takes effect at step i.
        i: The control step of the switch.
        dt: The control step [s].

    Returns:
        The plan to apply from step i (its speed between knots may exceed ``new``'s where v_0
        differs from the new plan's slope; the rate limit still bounds the applied q_d).
    """
    ts, vs = new.times, new.values
    t = i * dt
    if len(ts) < 2:
        return new
    later = np.flatnonzero(ts >= t + 0.5 * (ts[1] - ts[0]))
    if not later.size:
        return new
    a = int(later[0])
    t_a, p_a = ts[a], vs[a]
    v_a = (vs[a + 1] - p_a) / (ts[a + 1] - t_a) if a + 1 < len(ts) else np.zeros_like(p_a)
    p_0 = old(t)
    v_0 = (p_0 - old(t - dt)) / dt
    h = t_a - t
    inner = (i + np.arange(1, int(np.ceil(h / dt)) + 1)) * dt
    inner = inner[inner < t_a - 1e-9 * dt]
    s = ((inner - t) / h)[:, None]
    s2, s3 = s * s, s * s * s
    bent = (2 * s3 - 3 * s2 + 1) * p_0 + (s3 - 2 * s2 + s) * h * v_0 + (3 * s2 - 2 * s3) * p_a + (s3 - s2) * h * v_a
    return Plan(np.concatenate([[t], inner, ts[a:]]), np.vstack([p_0[None], bent, vs[a:]]))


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
