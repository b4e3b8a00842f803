"""The targets of a run: the target accelerations against the analytic second derivative of a min-jerk segment.

:meth:`Targets.sample` takes the accelerations as numpy's ``gradient`` of the sampled twists over
the control grid. On a min-jerk segment of duration T from x0 to x0 + D (position or rotation
vector), x(t) = x0 + D s(tau), tau = (t - t0) / T, s = 10 tau^3 - 15 tau^4 + 6 tau^5, the
exact acceleration is D s''(tau) / T^2. The error bounds of the differences (h = dt):

- central, where the stencil [t - h, t + h] lies inside one polynomial piece:
  h^2 / 6 max|x''''| = h^2 / 6 * 360 |D| / T^4 (max|s''''| = 360);
- across a knot, where the jerk jumps, and one-sided at the ends: h / 2 max|x'''| = h / 2 * 60 |D| / T^3
  (max|s'''| = 60).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from lac_casadi.sim.targets import Targets, twist_derivative
from lac_casadi.tasks.trajectory import min_jerk

DT = 1e-3  # [s]: the control step
ROUNDING = 1e-12  # [m/s^2]: twist rounding ~1e-16 |v| amplified by 1 / dt, with room


def _segment(t0: float, t1: float):
    """A two-arm min-jerk segment from t0 to t1 [s]: (trajectory, D (2, 6) of position and rotation vector)."""
    R0 = np.array([pin.exp3(np.array([0.3, -0.2, 0.1])), pin.exp3(np.array([-0.1, 0.4, 0.2]))])
    w = np.array([[0.4, -0.3, 0.5], [-0.2, 0.6, 0.1]])  # [rad]: body-frame rotation vectors of the motion
    R1 = np.array([R0[a] @ pin.exp3(w[a]) for a in range(2)])
    p0 = np.array([[0.5, 0.3, 1.0], [0.5, -0.3, 1.0]])
    dp = np.array([[0.08, -0.12, 0.05], [-0.1, 0.04, -0.06]])  # [m]
    traj = min_jerk([t0, t1], [p0, p0 + dp], rotations=[R0, R1])
    # the world angular velocity is R0 w s'(tau) / T: a fixed world axis, so D = R0 w
    D = np.concatenate([dp, np.einsum("aij,aj->ai", R0, w)], axis=1)
    return traj, D


def _analytic(ts: np.ndarray, t0: float, t1: float, D: np.ndarray) -> np.ndarray:
    """D s''(tau) / T^2 inside the segment, zero outside: (len(ts), 2, 6) [m/s^2, rad/s^2]."""
    T = t1 - t0
    tau = np.clip((ts - t0) / T, 0.0, 1.0)
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / T**2
    return dds[:, None, None] * D[None]


@pytest.mark.parametrize("t0, t1, steps", [(0.1, 0.4, 600), (0.0, 0.3, 250)])
def test_target_acceleration_matches_the_min_jerk_second_derivative(t0, t1, steps):
    """Inside, across both knots, and at the grid's ends (the second case starts and ends mid-motion)."""
    traj, D = _segment(t0, t1)
    targets = Targets.sample(traj, steps, DT)
    ts = np.arange(steps) * DT
    exact = _analytic(ts, t0, t1, D)
    err = np.linalg.norm(targets.accelerations - exact, axis=2)  # (steps, 2)
    T, size = t1 - t0, np.linalg.norm(D, axis=1)  # size: |D| per arm
    central = DT**2 / 6 * 360 * size / T**4
    one_sided = DT / 2 * 60 * size / T**3
    near_knot = np.zeros(steps, dtype=bool)
    for knot in (t0, t1):
        near_knot |= np.abs(ts - knot) <= DT * (1 + 1e-9)
    near_knot[[0, -1]] = True  # the one-sided differences of the grid's ends
    assert np.all(err[~near_knot] <= central + ROUNDING), err[~near_knot].max(axis=0) / central
    assert np.all(err[near_knot] <= one_sided + ROUNDING), err[near_knot].max(axis=0) / one_sided
    peak = np.linalg.norm(exact, axis=2).max(axis=0)
    assert np.all(central < 1e-3 * peak) and np.all(one_sided < 0.05 * peak), "bounds small against the values"
    # the per-step sampler (the PoseSampler path) gives the same twists, so the same accelerations
    single = Targets.sample(_OneAtATime(traj), steps, DT)
    assert np.allclose(single.accelerations, targets.accelerations, rtol=0, atol=1e-9)


class _OneAtATime:
    """A PoseSampler only (no sample_many)."""

    def __init__(self, traj):
        self.traj = traj

    def sample(self, t):
        return self.traj.sample(t)


def test_twist_derivative_of_one_row_is_zero():
    assert np.array_equal(twist_derivative(np.ones((1, 2, 6)), DT), np.zeros((1, 2, 6)))
    assert twist_derivative(np.zeros((0, 2, 6)), DT).shape == (0, 2, 6)
