"""The flange targets between the poses of a received target path: a cubic Hermite spline.

A path is K stamped poses. Between the poses k and k + 1, at s = (t - t_k) / h, h = t_(k+1) - t_k,
the position and the rotation vector r (of R R_k^T, world axes) follow

    x(s) = h00(s) x_k + h10(s) h m_k + h01(s) x_(k+1) + h11(s) h m_(k+1)

with h00 = 2s^3 - 3s^2 + 1, h10 = s^3 - 2s^2 + s, h01 = 3s^2 - 2s^3, h11 = s^3 - s^2 and the
slopes m_k the derivative at t_k of the polynomial through the five poses around k (the
nearest five at the ends; all of them in a shorter path), so that the twist is continuous
across poses. Slopes of that order matter for the acceleration: a slope off by e bends the
segment's second derivative by up to 4 e / h, so central differences of three poses (error
h^2 / 6 max|d^3x/dt^3|) leave an acceleration error of order h max|d^3x/dt^3|, a few percent of
the target's acceleration at h = 10 ms, against order h^2 with five. R = exp(r) R_k; the twist is
(dp/dt, dr/dt) and the acceleration (d^2p/dt^2, d^2r/dt^2) (world axes; dr/dt is the angular
velocity up to second order in |r|, which stays below one pose interval's rotation). Before
the first pose and after the last the target holds that pose at rest.

:meth:`ArmPath.sample_many` evaluates many times at once from every segment's coefficients,
computed once when the path arrives (batched rotation logarithms and exponentials); its slow
twin :meth:`ArmPath.sample` evaluates one time with Pinocchio's ``log3`` / ``exp3``.

The times enter only as whole-nanosecond differences within a segment or a slope's stencil
(s = (t - t_k) / (t_(k+1) - t_k), h and the stencils' offsets from integer stamps): two paths that
share poses (the trajectory node's, one period apart) give the same targets, bit for bit, at a
time whose segment and slope stencils they share, wherever their first poses are.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..errors import InputError

__all__ = ["SLOPE_POSES", "ArmPath", "TargetPaths", "exp_so3", "log_so3", "slope_weights"]

# The poses each knot's slope is the derivative of the interpolating polynomial of.
SLOPE_POSES = 5

# Beyond this angle [rad] a rotation's logarithm is taken one by one with Pinocchio: the batched
# formula divides by sin(angle), which vanishes at pi.
NEAR_PI = np.pi - 1e-2


def log_so3(rotations: np.ndarray) -> np.ndarray:
    """The rotation vectors (n, 3) of rotations (n, 3, 3): r = angle / (2 sin angle) vee(R - R^T)."""
    R = np.asarray(rotations, dtype=float)
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1) / 2.0
    sin = np.sin(angle)
    small = angle < 1e-6
    factor = np.where(small, 1.0 + angle * angle / 6.0, angle / np.where(small, 1.0, sin))
    out = factor[:, None] * vee
    for j in np.flatnonzero(angle > NEAR_PI):
        out[j] = pin.log3(R[j])
    return out


def exp_so3(vectors: np.ndarray) -> np.ndarray:
    """The rotations (n, 3, 3) of rotation vectors (n, 3) (Rodrigues' formula)."""
    r = np.asarray(vectors, dtype=float)
    angle = np.linalg.norm(r, axis=1)
    small = angle < 1e-6
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1.0 - angle**2 / 6.0, np.sin(angle) / safe)
    b = np.where(small, 0.5 - angle**2 / 24.0, (1.0 - np.cos(angle)) / (safe * safe))
    K = np.zeros((len(r), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = r[:, 2], -r[:, 1], r[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _slope_weights(rel: np.ndarray) -> np.ndarray:
    """(K, n) weights from each knot's stencil, its times relative to the knot (K, n)."""
    n = rel.shape[1]
    w = np.zeros(rel.shape)
    # L_i'(t_j) = sum over m != i of 1 / (t_i - t_m) times the product over q != i, m of (t_j - t_q) / (t_i - t_q),
    # with every time relative to t_j (so t_j - t_q = -rel_q)
    for i in range(n):
        for m in range(n):
            if m == i:
                continue
            term = 1.0 / (rel[:, i] - rel[:, m])
            for q in range(n):
                if q not in (i, m):
                    term = term * (-rel[:, q]) / (rel[:, i] - rel[:, q])
            w[:, i] += term
    return w


_WEIGHTS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def slope_weights(times: np.ndarray, poses: int = SLOPE_POSES, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The slope of each knot as weights of poses: ``(lo (K,), w (K, n))`` with
    m_j = sum_i w[j, i] x_(lo[j] + i), n = min(poses, K): the derivative at t_j of the polynomial
    through the n knots from lo[j] (Lagrange's basis), exact for polynomials of degree n - 1.

    Each knot's weights come from its stencil's offsets ``times[lo[j] + i] - times[j]`` alone, taken
    in the type of ``times`` (whole nanoseconds for integer stamps: exact) and then multiplied by
    ``scale`` (1e-9 for seconds): knots with the same offsets get the same weights, bit for bit.
    Cached by the offsets (the trajectory node's paths repeat one spacing).

    Raises:
        InputError: ``poses`` below 2.
    """
    if poses < 2:
        raise InputError(f"a slope needs at least 2 poses; got slope_poses={poses}")
    t = np.asarray(times)
    K = len(t)
    n = min(int(poses), K)
    lo = np.clip(np.arange(K) - n // 2, 0, K - n)
    offsets = t[lo[:, None] + np.arange(n)] - t[:, None]  # (K, n): each knot's stencil, from the knot
    key = (n, float(scale), offsets.dtype.str, offsets.tobytes())
    got = _WEIGHTS.get(key)
    if got is None:
        if len(_WEIGHTS) > 64:
            _WEIGHTS.clear()
        got = _WEIGHTS[key] = (lo, _slope_weights(offsets * scale))
    return got


class ArmPath:
    """One arm's received path.

    Args:
        times_ns: (K,) increasing stamps [ns since the epoch].
        positions: (K, 3) flange positions [m].
        rotations: (K, 3, 3) flange rotations (world from flange).
        slope_poses: The poses each slope is taken from (:func:`slope_weights`; 3 gives central
            differences).
    """

    def __init__(
        self, times_ns: np.ndarray, positions: np.ndarray, rotations: np.ndarray, *, slope_poses: int = SLOPE_POSES
    ) -> None:
        self.slope_poses = int(slope_poses)
        self.stamps = np.asarray(times_ns, dtype=np.int64)  # [ns]; times enter as differences of these
        self.t0_ns = int(self.stamps[0])
        self.positions, self.rotations = np.asarray(positions, float), np.asarray(rotations, float)
        self._segment: tuple[int, np.ndarray] | None = None
        self._all = self._all_coefficients() if len(self.stamps) > 1 else np.zeros((0, 4, 6))

    @property
    def end_ns(self) -> int:
        """The last pose's stamp [ns]."""
        return int(self.stamps[-1])

    def _h(self, k: np.ndarray | int) -> np.ndarray | float:
        """The length of segment k [s], from its stamps' difference."""
        return (self.stamps[k + 1] - self.stamps[k]) * 1e-9

    def _coefficients(self, k: int) -> np.ndarray:
        """(4, 6): x_k, h m_k, x_(k+1), h m_(k+1) of segment k (position, then rotation vector)."""
        if self._segment is not None and self._segment[0] == k:
            return self._segment[1]
        R_k = self.rotations[k]
        lo, w = slope_weights(self.stamps, self.slope_poses, 1e-9)
        x = {
            j: np.concatenate([self.positions[j], pin.log3(self.rotations[j] @ R_k.T)])
            for j in range(lo[k], lo[k + 1] + w.shape[1])
        }

        def slope(j: int) -> np.ndarray:
            return sum(w[j, i] * x[lo[j] + i] for i in range(w.shape[1]))

        h = self._h(k)
        coef = np.stack([x[k], h * slope(k), x[k + 1], h * slope(k + 1)])
        self._segment = (k, coef)
        return coef

    def _all_coefficients(self) -> np.ndarray:
        """(K - 1, 4, 6): :meth:`_coefficients` of every segment, batched."""
        P, R = self.positions, self.rotations
        last = len(self.stamps) - 1
        k = np.arange(last)
        lo, w = slope_weights(self.stamps, self.slope_poses, 1e-9)
        n = w.shape[1]
        R_kT = np.transpose(R[k], (0, 2, 1))
        # (K - 1, n + 1, 6): the poses lo_k .. lo_k + n (the stencils of knots k and k + 1) in
        # segment k's coordinates: p_j, log(R_j R_k^T)
        j = np.minimum(lo[k][:, None] + np.arange(n + 1), last)
        logs = log_so3((R[j] @ R_kT[:, None]).reshape(-1, 3, 3)).reshape(last, n + 1, 3)  # one batch
        X = np.concatenate([P[j], logs], axis=2)
        X[k, k - lo[k], 3:] = 0.0  # log(R_k R_k^T) = 0
        rows = k[:, None]
        m_k = np.einsum("ki,kic->kc", w[k], X[rows, np.arange(n)])
        m_after = np.einsum("ki,kic->kc", w[k + 1], X[rows, (lo[k + 1] - lo[k])[:, None] + np.arange(n)])
        h = self._h(k)[:, None]
        return np.stack([X[k, k - lo[k]], h * m_k, X[k, k + 1 - lo[k]], h * m_after], axis=1)

    def sample_many(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`sample` at each of ``t_ns`` (T,): p (T, 3), R (T, 3, 3), twists and accelerations (T, 6)."""
        t, ts = np.asarray(t_ns, dtype=np.int64), self.stamps
        if len(ts) == 1:
            n = len(t)
            return np.tile(self.positions[0], (n, 1)), np.tile(self.rotations[0], (n, 1, 1)), *np.zeros((2, n, 6))
        # Outside the path, segment 0 at s = 0 or the last one at s = 1 is the end pose; it holds at rest.
        k = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2)
        h = self._h(k)
        s = np.clip((t - ts[k]) / (ts[k + 1] - ts[k]), 0.0, 1.0)  # whole-ns differences
        rate = ((t > ts[0]) & (t < ts[-1])) / h  # ds/dt, 0 where the target holds
        s2, s3 = s * s, s * s * s
        value = np.stack([2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, 3 * s2 - 2 * s3, s3 - s2], axis=1)
        slope = np.stack([6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, 6 * s - 6 * s2, 3 * s2 - 2 * s], axis=1)
        curve = np.stack([12 * s - 6, 6 * s - 4, 6 - 12 * s, 6 * s - 2], axis=1)
        # (T, 3, 4): the weights of the value, its first and its second derivative in t
        weights = np.stack([value, slope * rate[:, None], curve * (rate * rate)[:, None]], axis=1)
        x, v, a = np.einsum("tmj,tjc->mtc", weights, self._all[k])
        R = exp_so3(x[:, 3:]) @ self.rotations[k]
        # at and after the last pose it is that pose, bit for bit as :meth:`sample` gives it (s = 1 of
        # the last segment reaches it only to rounding): two paths that share a pose give the same targets there
        R[t >= ts[-1]] = self.rotations[-1]
        return x[:, :3], R, v, a

    def sample(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(p (3,) [m], R (3, 3), twist (6,) [m/s, rad/s], acceleration (6,) [m/s^2, rad/s^2])`` at ``t_ns``."""
        t, ts = int(t_ns), self.stamps
        if t <= ts[0] or len(ts) == 1:
            return self.positions[0].copy(), self.rotations[0].copy(), np.zeros(6), np.zeros(6)
        if t >= ts[-1]:
            return self.positions[-1].copy(), self.rotations[-1].copy(), np.zeros(6), np.zeros(6)
        k = int(np.searchsorted(ts, t, side="right")) - 1
        h = self._h(k)
        s = (t - int(ts[k])) / int(ts[k + 1] - ts[k])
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
        self.version = 0  # counts the updates, so that targets sampled ahead know when they are out of date

    def update(self, arm: str, path: ArmPath) -> None:
        """Replace ``arm``'s path."""
        self.paths[arm] = path
        self.version += 1

    @property
    def complete(self) -> bool:
        """Every arm has a path."""
        return all(a in self.paths for a in self.arms)

    def covers(self, t_ns: int) -> bool:
        """Every arm has a path that reaches ``t_ns``."""
        return self.complete and all(self.paths[a].end_ns >= t_ns for a in self.arms)

    def sample_many(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every arm's targets at each of ``t_ns`` (T,): p (T, n_arms, 3), R (T, n_arms, 3, 3), twists, accelerations.

        The batched twin of :meth:`sample`.
        """
        rows = [self.paths[a].sample_many(t_ns) for a in self.arms]
        return tuple(np.stack([r[j] for r in rows], axis=1) for j in range(4))  # type: ignore[return-value]

    def sample(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every arm's target at ``t_ns``: p (n_arms, 3), R (n_arms, 3, 3), twist and acceleration (n_arms, 6)."""
        rows = [self.paths[a].sample(t_ns) for a in self.arms]
        return tuple(np.array([r[j] for r in rows]) for j in range(4))  # type: ignore[return-value]
