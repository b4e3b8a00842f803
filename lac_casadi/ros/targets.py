"""The flange targets between the poses of a received target path: a cubic Hermite spline.

A path is K stamped poses. Between the poses k and k + 1, at s = (t - t_k) / h, h = t_(k+1) - t_k,
the position and the rotation vector r (of R R_k^T, world axes) follow

    x(s) = h00(s) x_k + h10(s) h m_k + h01(s) x_(k+1) + h11(s) h m_(k+1)

with h00 = 2s^3 - 3s^2 + 1, h10 = s^3 - 2s^2 + s, h01 = 3s^2 - 2s^3, h11 = s^3 - s^2 and the
slopes m_k the central differences (x_(k+1) - x_(k-1)) / (t_(k+1) - t_(k-1)) (one-sided at the
ends), so that the twist is continuous across poses. R = exp(r) R_k; the twist is
(dp/dt, dr/dt) and the acceleration (d^2p/dt^2, d^2r/dt^2) (world axes; dr/dt is the angular
velocity up to second order in |r|, which stays below one pose interval's rotation). Before
the first pose and after the last the target holds that pose at rest.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

__all__ = ["ArmPath", "TargetPaths"]


class ArmPath:
    """One arm's received path.

    Args:
        times_ns: (K,) increasing stamps [ns since the epoch].
        positions: (K, 3) flange positions [m].
        rotations: (K, 3, 3) flange rotations (world from flange).
    """

    def __init__(self, times_ns: np.ndarray, positions: np.ndarray, rotations: np.ndarray) -> None:
        self.t0_ns = int(times_ns[0])
        self.times = (np.asarray(times_ns, dtype=np.int64) - self.t0_ns) * 1e-9  # [s] after t0_ns
        self.positions, self.rotations = np.asarray(positions, float), np.asarray(rotations, float)
        self._segment: tuple[int, np.ndarray] | None = None

    @property
    def end_ns(self) -> int:
        """The last pose's stamp [ns]."""
        return self.t0_ns + int(round(self.times[-1] * 1e9))

    def _coefficients(self, k: int) -> np.ndarray:
        """(4, 6): x_k, h m_k, x_(k+1), h m_(k+1) of segment k (position, then rotation vector)."""
        if self._segment is not None and self._segment[0] == k:
            return self._segment[1]
        ts, R_k = self.times, self.rotations[k]
        lo, hi = max(k - 1, 0), min(k + 2, len(ts) - 1)
        x = {j: np.concatenate([self.positions[j], pin.log3(self.rotations[j] @ R_k.T)]) for j in range(lo, hi + 1)}

        def slope(j: int) -> np.ndarray:
            a, b = max(j - 1, lo), min(j + 1, hi)
            return (x[b] - x[a]) / (ts[b] - ts[a])

        h = ts[k + 1] - ts[k]
        coef = np.stack([x[k], h * slope(k), x[k + 1], h * slope(k + 1)])
        self._segment = (k, coef)
        return coef

    def sample(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(p (3,) [m], R (3, 3), twist (6,) [m/s, rad/s], acceleration (6,) [m/s^2, rad/s^2])`` at ``t_ns``."""
        t, ts = (t_ns - self.t0_ns) * 1e-9, self.times
        if t <= ts[0] or len(ts) == 1:
            return self.positions[0].copy(), self.rotations[0].copy(), np.zeros(6), np.zeros(6)
        if t >= ts[-1]:
            return self.positions[-1].copy(), self.rotations[-1].copy(), np.zeros(6), np.zeros(6)
        k = int(np.searchsorted(ts, t, side="right")) - 1
        h = ts[k + 1] - ts[k]
        s = (t - ts[k]) / h
        c = self._coefficients(k)
        s2, s3 = s * s, s * s * s
        x = np.array([2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, 3 * s2 - 2 * s3, s3 - s2]) @ c
        v = np.array([6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, 6 * s - 6 * s2, 3 * s2 - 2 * s]) @ c / h
        a = np.array([12 * s - 6, 6 * s - 4, 6 - 12 * s, 6 * s - 2]) @ c / (h * h)
        return x[:3], pin.exp3(x[3:]) @ self.rotations[k], v, a


class TargetPaths:
    """The latest received path of every arm.

    Args:
        arms: The arm names, in the model's order.
    """

    def __init__(self, arms: list[str]) -> None:
        self.arms = list(arms)
        self.paths: dict[str, ArmPath] = {}

    def update(self, arm: str, path: ArmPath) -> None:
        """Replace ``arm``'s path."""
        self.paths[arm] = path

    @property
    def complete(self) -> bool:
        """Every arm has a path."""
        return all(a in self.paths for a in self.arms)

    def covers(self, t_ns: int) -> bool:
        """Every arm has a path that reaches ``t_ns``."""
        return self.complete and all(self.paths[a].end_ns >= t_ns for a in self.arms)

    def sample(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every arm's target at ``t_ns``: p (n_arms, 3), R (n_arms, 3, 3), twist and acceleration (n_arms, 6)."""
        rows = [self.paths[a].sample(t_ns) for a in self.arms]
        return tuple(np.array([r[j] for r in rows]) for j in range(4))  # type: ignore[return-value]
