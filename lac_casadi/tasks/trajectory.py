"""Desired flange-pose trajectories for both arms: min-jerk waypoints, a circle, a line, or a CSV file.

Every trajectory is a list of knots (time, per-arm position and unit
quaternion (w, x, y, z)) and an interpolation profile between them:
``"linear"`` (positions linear, orientations by slerp, as the CSV format
asks) or ``"min-jerk"`` (the same paths traversed with the quintic
10 s^3 - 15 s^4 + 6 s^5 timing, at rest at every knot). Before the first knot
and after the last the pose is held.
"""

from __future__ import annotations

import csv
import math
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from ..errors import InputError, SpecError
from ..geometry import matrix_to_quat, quat_to_matrix

__all__ = ["CSV_COLUMNS", "PoseTrajectory", "circle", "line", "load_csv", "min_jerk"]

ArrayLike = npt.ArrayLike
"""Anything numpy turns into an array of floats."""
Sample = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(positions, rotations, twists) of every arm at one instant or at several."""

MAX_POSITION = 10.0  # [m]: a target farther from the world origin is taken for a unit error

CSV_COLUMNS = (
    "t,left_x,left_y,left_z,left_qw,left_qx,left_qy,left_qz,right_x,right_y,right_z,right_qw,right_qx,right_qy,right_qz"
).split(",")


def _normalised(quat: np.ndarray, where: str) -> np.ndarray:
    n = np.linalg.norm(quat, axis=-1, keepdims=True)
    if np.any(n < 1e-9):
        raise InputError(f"{where}: a quaternion is zero; give unit quaternions (w, x, y, z)")
    if np.any(np.abs(n - 1) > 1e-6):
        warnings.warn(f"{where}: quaternions with norms {n.min():.4g}..{n.max():.4g} were normalised", stacklevel=3)
    return quat / n


class PoseTrajectory:
    """Flange poses of every arm over time.

    Args:
        times: (K,) strictly increasing knot times [s].
        positions: (K, n_arms, 3) flange positions [m], world frame.
        quats: (K, n_arms, 4) flange orientations, unit quaternions (w, x, y, z).
        profile: ``"linear"`` or ``"min-jerk"`` between knots.
    """

    def __init__(self, times: ArrayLike, positions: ArrayLike, quats: ArrayLike, profile: str = "linear") -> None:
        self.times = np.asarray(times, dtype=float)
        self.positions = np.asarray(positions, dtype=float)
        quats = np.asarray(quats, dtype=float)
        K = len(self.times)
        if (
            K < 1
            or self.positions.shape[:1] != (K,)
            or self.positions.shape[2:] != (3,)
            or quats.shape[:2] != (K, self.positions.shape[1])
            or quats.shape[2:] != (4,)
        ):
            raise InputError(
                f"trajectory knots need times (K,), positions (K, n_arms, 3) and quaternions (K, n_arms, 4); got "
                f"{self.times.shape}, {self.positions.shape}, {quats.shape}"
            )
        if not (np.all(np.isfinite(self.times)) and np.all(np.isfinite(self.positions)) and np.all(np.isfinite(quats))):
            raise InputError("trajectory knots contain NaN or inf")
        if K > 1 and np.any(np.diff(self.times) <= 0):
            k = int(np.argmax(np.diff(self.times) <= 0)) + 1
            raise InputError(f"trajectory times must increase strictly; knot {k} at t = {self.times[k]} does not")
        if profile not in ("linear", "min-jerk"):
            raise InputError(f"unknown trajectory profile {profile!r}; use 'linear' or 'min-jerk'")
        quats = _normalised(quats, "trajectory")
        # Keep consecutive quaternions in the same hemisphere so that slerp takes the short way.
        for k in range(1, K):
            flip = np.sum(quats[k] * quats[k - 1], axis=-1) < 0
            quats[k, flip] *= -1
        self.quats = quats
        self.rotations = quat_to_matrix(quats)
        self.profile = profile
        self._logs = [
            [pin.log3(self.rotations[k, a].T @ self.rotations[k + 1, a]) for a in range(self.n_arms)]
            for k in range(K - 1)
        ]

    @property
    def n_arms(self) -> int:
        """Number of arms."""
        return self.positions.shape[1]

    @property
    def duration(self) -> float:
        """Time of the last knot [s]."""
        return float(self.times[-1])

    def sample(self, t: float) -> Sample:
        """(p (n_arms, 3), R (n_arms, 3, 3), v (n_arms, 6)) at time t: pose and world twist [m/s, rad/s]."""
        times = self.times
        if t <= times[0] or len(times) == 1:
            return self.positions[0].copy(), self.rotations[0].copy(), np.zeros((self.n_arms, 6))
        if t >= times[-1]:
            return self.positions[-1].copy(), self.rotations[-1].copy(), np.zeros((self.n_arms, 6))
        k = int(np.searchsorted(times, t, side="right")) - 1
        T = times[k + 1] - times[k]
        tau = (t - times[k]) / T
        if self.profile == "min-jerk":
            s = tau**3 * (10 - 15 * tau + 6 * tau**2)
            ds = 30 * tau**2 * (1 - tau) ** 2 / T
        else:
            s, ds = tau, 1.0 / T
        dp = self.positions[k + 1] - self.positions[k]
        p = self.positions[k] + s * dp
        R = np.empty((self.n_arms, 3, 3))
        v = np.empty((self.n_arms, 6))
        for a in range(self.n_arms):
            w = self._logs[k][a]
            R[a] = self.rotations[k, a] @ pin.exp3(s * w)
            v[a, :3] = dp[a] * ds
            v[a, 3:] = self.rotations[k, a] @ w * ds  # body-axis rotation rate, in world axes
        return p, R, v

    def sample_many(self, ts: ArrayLike) -> Sample:
        """:meth:`sample` at every time of ``ts`` (T,) at once.

        Returns:
            p (T, n_arms, 3), R (T, n_arms, 3, 3), v (T, n_arms, 6).
        """
        ts = np.asarray(ts, dtype=float).reshape(-1)
        na, times = self.n_arms, self.times
        n = len(ts)
        p = np.empty((n, na, 3))
        R = np.empty((n, na, 3, 3))
        v = np.zeros((n, na, 6))
        if len(times) == 1:
            p[:], R[:] = self.positions[0], self.rotations[0]
            return p, R, v
        before, after = ts <= times[0], ts >= times[-1]
        p[before], R[before] = self.positions[0], self.rotations[0]
        p[after], R[after] = self.positions[-1], self.rotations[-1]
        inside = ~(before | after)
        t = ts[inside]
        k = np.searchsorted(times, t, side="right") - 1
        T = times[k + 1] - times[k]
        tau = (t - times[k]) / T
        if self.profile == "min-jerk":
            s = tau**3 * (10 - 15 * tau + 6 * tau**2)
            ds = 30 * tau**2 * (1 - tau) ** 2 / T
        else:
            s, ds = tau, 1.0 / T
        dp = self.positions[k + 1] - self.positions[k]
        p[inside] = self.positions[k] + s[:, None, None] * dp
        logs = np.asarray(self._logs)[k]  # (m, n_arms, 3)
        Rk = self.rotations[k]
        # exp3(s w) by Rodrigues' formula, vectorised
        phi = s[:, None, None] * logs
        th = np.linalg.norm(phi, axis=-1)
        small = th < 1e-8
        th_s = np.where(small, 1.0, th)
        a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th_s) / th_s)
        b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th_s)) / th_s**2)
        K = np.zeros(phi.shape[:-1] + (3, 3))
        K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
        K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = phi[..., 2], -phi[..., 1], phi[..., 0]
        E = np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)
        R[inside] = Rk @ E
        v_in = np.empty((len(t), na, 6))
        v_in[..., :3] = dp * ds[:, None, None] if np.ndim(ds) else dp * ds
        v_in[..., 3:] = np.einsum("mnij,mnj->mni", Rk, logs) * (ds[:, None, None] if np.ndim(ds) else ds)
        v[inside] = v_in
        return p, R, v


def min_jerk(
    times: ArrayLike, positions: ArrayLike, rotations: ArrayLike | None = None, quats: ArrayLike | None = None
) -> PoseTrajectory:
    """Min-jerk motion through waypoints, at rest at each (give rotations (K, n_arms, 3, 3) or quats)."""
    if quats is None:
        quats = np.array([[matrix_to_quat(R) for R in step] for step in np.asarray(rotations, dtype=float)])
    return PoseTrajectory(times, positions, quats, profile="min-jerk")


def line(p_start: ArrayLike, p_end: ArrayLike, rotations: ArrayLike, t_start: float, t_end: float) -> PoseTrajectory:
    """Each flange on a straight line from ``p_start`` to ``p_end`` (n_arms, 3), min-jerk timed, orientation held."""
    quats = np.array([matrix_to_quat(R) for R in np.asarray(rotations, dtype=float)])
    return PoseTrajectory([t_start, t_end], [p_start, p_end], [quats, quats], profile="min-jerk")


def circle(
    centers: ArrayLike,
    radius: float,
    normal: Sequence[float],
    rotations: ArrayLike,
    period: float,
    duration: float,
    phase_signs: Sequence[float] | None = None,
    start: float = 0.0,
) -> PoseTrajectory:
    """Each flange on a circle of ``radius`` [m] about its center (n_arms, 3), in the plane normal to ``normal``.

    The flange starts at ``center + radius * u`` (u perpendicular to normal)
    at ``start`` and goes round every ``period`` [s] until ``duration``;
    ``phase_signs`` (n_arms,) of +-1 mirrors the direction per arm.
    """
    centers = np.asarray(centers, dtype=float)
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    signs = np.ones(len(centers)) if phase_signs is None else np.asarray(phase_signs, dtype=float)
    times = np.arange(start, duration + 1e-12, 0.01)
    ang = 2 * math.pi * (times - start) / period
    pos = centers[None] + radius * (np.cos(ang)[:, None, None] * u + (np.sin(ang)[:, None] * signs)[:, :, None] * w)
    quats = np.array([matrix_to_quat(R) for R in np.asarray(rotations, dtype=float)])
    return PoseTrajectory(times, pos, np.broadcast_to(quats, (len(times), *quats.shape)).copy(), profile="linear")


def load_csv(path: str | Path) -> PoseTrajectory:
    """Read a dual-arm trajectory CSV (header :data:`CSV_COLUMNS`; s, m, unit quaternions w first, world frame).

    Raises:
        SpecError: for a missing file, a wrong header, or a cell that is not a
            finite number, naming the line and the column.
    """
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"trajectory file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise SpecError(f"{path}: not a UTF-8 text file ({exc})") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise SpecError(f"{path}: empty file; the first line must be the header {','.join(CSV_COLUMNS)}")
    header = [c.strip() for c in rows[0]]
    if header != CSV_COLUMNS:
        raise SpecError(f"{path} line 1: the header must be exactly {','.join(CSV_COLUMNS)}; got {','.join(header)}")
    data = []
    for line_no, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(CSV_COLUMNS):
            raise SpecError(f"{path} line {line_no}: {len(row)} columns, expected {len(CSV_COLUMNS)}")
        values = []
        for col, cell in zip(CSV_COLUMNS, row):
            try:
                v = float(cell)
            except ValueError:
                raise SpecError(f"{path} line {line_no}, column '{col}': {cell.strip()!r} is not a number") from None
            if not math.isfinite(v):
                raise SpecError(f"{path} line {line_no}, column '{col}': {cell.strip()!r} is not finite")
            values.append(v)
        data.append(values)
    if not data:
        raise SpecError(f"{path}: no data rows after the header")
    arr = np.array(data)
    bad = np.flatnonzero(np.diff(arr[:, 0]) <= 0)
    if bad.size:
        raise SpecError(f"{path} line {bad[0] + 3}, column 't': times must increase strictly")
    pos = np.stack([arr[:, 1:4], arr[:, 8:11]], axis=1)
    quat = np.stack([arr[:, 4:8], arr[:, 11:15]], axis=1)
    far = np.abs(pos).max(axis=(1, 2)) > MAX_POSITION
    if np.any(far):
        k = int(np.argmax(far))
        raise SpecError(
            f"{path} line {k + 2}: a position of {np.abs(pos[k]).max():g} m is farther than {MAX_POSITION:g} m "
            "from the world origin; positions are in metres (millimetres given?)"
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        norms = np.linalg.norm(quat, axis=-1)
    if np.any(norms < 1e-9):
        k = int(np.argwhere(norms < 1e-9)[0][0])
        raise SpecError(f"{path} line {k + 2}: a quaternion is zero; give unit quaternions (w, x, y, z)")
    if np.any(np.abs(norms - 1) > 1e-6):
        k = int(np.argwhere(np.abs(norms - 1) > 1e-6)[0][0])
        warnings.warn(f"{path}: non-unit quaternions (first on line {k + 2}) were normalised", stacklevel=2)
        quat = quat / norms[..., None]
    return PoseTrajectory(arr[:, 0], pos, quat, profile="linear")
