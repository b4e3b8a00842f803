"""Messages to arrays and back, with every check a received message passes before it is used.

A received message that is malformed (joint names that do not match the model, missing, extra
or repeated joints, wrong array lengths, NaN or inf, a path too short or with quaternions that
are not unit) raises :class:`BadMessage` (reported as ERROR); one that is well formed but stale,
out of order or from the future raises :class:`LateMessage` (reported as WARN). Either way the
message is not used. Joints are matched by name, never by position.

Quaternions are (w, x, y, z) in the arrays here and x, y, z, w on the wire (geometry_msgs).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence

import numpy as np

from ..errors import InputError
from ..geometry import quat_to_matrix
from .dds import duration_msg, duration_seconds, stamp_ns, time_msg
from .messages import (
    DiagnosticArray,
    DiagnosticStatus,
    Header,
    JointState,
    JointTrajectory,
    JointTrajectoryPoint,
    KeyValue,
    Path,
    Point,
    Pose,
    PoseStamped,
    Quaternion,
)

__all__ = [
    "ERROR",
    "LIMIT_TOLERANCE",
    "MAX_AHEAD_S",
    "OK",
    "QUATERNION_TOLERANCE",
    "STALE",
    "WARN",
    "WORLD_FRAME",
    "BadMessage",
    "LateMessage",
    "StampGuard",
    "diagnostic_array",
    "joint_state_msg",
    "newest_path",
    "path_msg",
    "PlanEncoder",
    "plan_msg",
    "plan_slopes",
    "quats_of",
    "read_joint_state",
    "read_path",
    "read_plan",
    "status",
]

# diagnostic_msgs/DiagnosticStatus levels.
OK, WARN, ERROR, STALE = 0, 1, 2, 3
# How far a received quaternion's norm may be from 1 [-].
QUATERNION_TOLERANCE = 1e-3
WORLD_FRAME = "world"
# How far a received stamp may lie ahead of the receiver's clock [s]: the nodes of one machine
# stamp at most about a control step (1 ms) ahead; more is a clock offset between machines.
MAX_AHEAD_S = 0.01
# How far a received plan's positions may lie beyond the joint limits [rad] (the planner's plans
# keep them to within 1e-8 rad).
LIMIT_TOLERANCE = 1e-6


class BadMessage(InputError):
    """A malformed message: not used, reported as ERROR."""


class LateMessage(InputError):
    """A stale, out-of-order or future-stamped message: not used, reported as WARN."""


def _joint_index(received: Sequence[str], names: Sequence[str], field: str) -> np.ndarray:
    """For each model joint, its position in ``received`` (matched by name)."""
    received = list(received)
    if len(set(received)) != len(received):
        dup = sorted({n for n in received if received.count(n) > 1})
        raise BadMessage(f"{field} repeats joints {dup}; name each joint once")
    at = {n: k for k, n in enumerate(received)}
    missing = [n for n in names if n not in at]
    extra = [n for n in received if n not in set(names)]
    if missing or extra:
        parts = ([f"missing joints {missing}"] if missing else []) + ([f"unknown joints {extra}"] if extra else [])
        raise BadMessage(f"{field}: {'; '.join(parts)}; the model's joints are {list(names)}")
    return np.array([at[n] for n in names], dtype=int)


def _finite(values: np.ndarray, what: str, labels: Sequence[str] | None = None) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        k = int(np.flatnonzero(bad.reshape(-1))[0])
        where = f" ({labels[k % len(labels)]})" if labels else ""
        raise BadMessage(f"{what} has a non-finite value {float(values.reshape(-1)[k])} at index {k}{where}")


def joint_state_msg(
    names: Sequence[str], t_ns: int, q: np.ndarray, dq: np.ndarray | None = None, tau: np.ndarray | None = None
) -> JointState:
    """A sensor_msgs/JointState: positions [rad], velocities [rad/s], efforts [N m] at ``t_ns``."""
    return JointState(
        header=Header(stamp=time_msg(t_ns), frame_id=""),
        name=list(names),
        position=np.asarray(q, dtype=float).tolist(),
        velocity=[] if dq is None else np.asarray(dq, dtype=float).tolist(),
        effort=[] if tau is None else np.asarray(tau, dtype=float).tolist(),
    )


def read_joint_state(msg: JointState, names: Sequence[str]) -> tuple[int, np.ndarray, np.ndarray | None]:
    """``(stamp [ns], q (nq,) [rad], dq (nq,) [rad/s] or None)`` in the model's joint order.

    Efforts are not used; they must be one per name or none (NaN there, which some drivers send
    for joints without torque sensing, is accepted).

    Raises:
        BadMessage: Names that do not match the model, lengths that differ from ``name``, NaN or inf
            in the positions or velocities.
    """
    idx = _joint_index(msg.name, names, "joint_states.name")
    n = len(msg.name)
    if len(msg.position) != n:
        raise BadMessage(f"joint_states has {n} names but {len(msg.position)} positions; give one per name")
    if len(msg.velocity) not in (0, n):
        raise BadMessage(f"joint_states has {n} names but {len(msg.velocity)} velocities; give one per name or none")
    if len(msg.effort) not in (0, n):
        raise BadMessage(f"joint_states has {n} names but {len(msg.effort)} efforts; give one per name or none")
    q = np.asarray(msg.position, dtype=float)[idx]
    _finite(q, "joint_states.position", list(names))
    dq = None
    if len(msg.velocity):
        dq = np.asarray(msg.velocity, dtype=float)[idx]
        _finite(dq, "joint_states.velocity", list(names))
    return stamp_ns(msg.header.stamp), q, dq


class StampGuard:
    """Accepts a stream's stamps only when they are fresh and increasing.

    Args:
        what: The stream's name, for the messages.
        max_age_s: The oldest a stamp may be on arrival [s].
        max_ahead_s: How far a stamp may lie in the future [s] (:data:`MAX_AHEAD_S`). An accepted
            stamp is the one later stamps must follow, so a stamp far ahead would make every
            genuine one until then look out of order: it is refused instead.
    """

    def __init__(self, what: str, max_age_s: float, max_ahead_s: float = MAX_AHEAD_S) -> None:
        self.what, self.max_age_ns, self.max_ahead_ns = what, int(max_age_s * 1e9), int(max_ahead_s * 1e9)
        self.last_ns: int | None = None

    def check(self, t_ns: int, now: int) -> None:
        """Accept the stamp ``t_ns`` received at ``now`` [ns since the epoch].

        Raises:
            LateMessage: Older than ``max_age_s``, not after the last accepted stamp, or too far ahead.
        """
        if now - t_ns > self.max_age_ns:
            raise LateMessage(
                f"{self.what}: stale stamp, {(now - t_ns) / 1e6:.1f} ms old (at most "
                f"{self.max_age_ns / 1e6:.0f} ms); check the publisher's clock"
            )
        if t_ns - now > self.max_ahead_ns:
            raise LateMessage(
                f"{self.what}: stamp {(t_ns - now) / 1e6:.1f} ms in the future (at most "
                f"{self.max_ahead_ns / 1e6:.0f} ms); check the publisher's clock"
            )
        if self.last_ns is not None and t_ns <= self.last_ns:
            raise LateMessage(
                f"{self.what}: out-of-order stamp, {(self.last_ns - t_ns) / 1e6:.3f} ms before the last one accepted"
            )
        self.last_ns = t_ns


def path_msg(times_ns: Sequence[int], positions: np.ndarray, quats_wxyz: np.ndarray, frame: str = WORLD_FRAME) -> Path:
    """A nav_msgs/Path of K poses: stamps [ns], positions (K, 3) [m], quaternions (K, 4) (w, x, y, z)."""
    poses = []
    for t, p, qt in zip(times_ns, np.asarray(positions, float), np.asarray(quats_wxyz, float), strict=True):
        pose = Pose(
            position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=Quaternion(x=float(qt[1]), y=float(qt[2]), z=float(qt[3]), w=float(qt[0])),
        )
        poses.append(PoseStamped(header=Header(stamp=time_msg(t), frame_id=frame), pose=pose))
    return Path(header=Header(stamp=time_msg(times_ns[0]), frame_id=frame), poses=poses)


def read_path(msg: Path, min_poses: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(stamps (K,) [ns], positions (K, 3) [m], rotations (K, 3, 3))`` of a target path.

    Raises:
        BadMessage: Fewer than ``min_poses`` poses, a frame other than ``world``, stamps that do
            not increase, NaN or inf, or a quaternion whose norm is off 1 by more than
            :data:`QUATERNION_TOLERANCE`.
    """
    k = len(msg.poses)
    if k < min_poses:
        raise BadMessage(f"target path too short: {k} poses, the horizon needs at least {min_poses}")
    frames = {msg.header.frame_id} | {ps.header.frame_id for ps in msg.poses}
    if not frames <= {WORLD_FRAME, ""}:
        raise BadMessage(f"target path in frame(s) {sorted(frames - {''})}; give the poses in '{WORLD_FRAME}'")
    times = np.array([stamp_ns(ps.header.stamp) for ps in msg.poses], dtype=np.int64)
    if np.any(np.diff(times) <= 0):
        raise BadMessage("target path stamps do not increase; stamp each pose later than the one before")
    p = np.array([[ps.pose.position.x, ps.pose.position.y, ps.pose.position.z] for ps in msg.poses], dtype=float)
    o = [ps.pose.orientation for ps in msg.poses]
    quats = np.array([[q.w, q.x, q.y, q.z] for q in o], dtype=float)
    _finite(p, "target path positions")
    _finite(quats, "target path orientations")
    norms = np.linalg.norm(quats, axis=1)
    off = np.abs(norms - 1.0) > QUATERNION_TOLERANCE
    if off.any():
        j = int(np.flatnonzero(off)[0])
        raise BadMessage(f"target path pose {j}: quaternion norm {norms[j]:.6f}, not 1; give unit quaternions")
    return times, p, quat_to_matrix(quats)


def newest_path(
    msgs: Sequence[Path], min_poses: int, guard: StampGuard, now: int, reject: Callable[[Exception], None]
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The newest good path of ``msgs`` (oldest first), as :func:`read_path` returns it, or ``None``.

    Each one is checked (:func:`read_path`, then ``guard`` at ``now``); each refused one goes to
    ``reject`` (a :class:`BadMessage` or :class:`LateMessage`). A node that took a burst of paths
    interpolates only the one this returns.
    """
    newest = None
    for msg in msgs:
        try:
            checked = read_path(msg, min_poses)
            guard.check(int(checked[0][0]), now)
        except (BadMessage, LateMessage) as exc:
            reject(exc)
            continue
        newest = checked
    return newest


def plan_msg(names: Sequence[str], t_ns: int, times_s: np.ndarray, values: np.ndarray) -> JointTrajectory:
    """A trajectory_msgs/JointTrajectory: knots ``values`` (K, nq) [rad] at ``times_s`` (K,) after ``t_ns``.

    The velocities are each segment's slope [rad/s] (zero at the last knot, where the plan holds).
    """
    values = np.asarray(values, dtype=float)
    slopes = plan_slopes(np.asarray(times_s, dtype=float), values)
    points = [
        JointTrajectoryPoint(positions=q, velocities=s, time_from_start=duration_msg(ts))
        for q, s, ts in zip(values.tolist(), slopes.tolist(), np.asarray(times_s, dtype=float).tolist(), strict=True)
    ]
    return JointTrajectory(header=Header(stamp=time_msg(t_ns), frame_id=""), joint_names=list(names), points=points)


def plan_slopes(times_s: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Each plan segment's slope [rad/s] at its first knot (zero at the last knot, where the plan holds)."""
    slopes = np.empty_like(values)
    slopes[:-1] = (values[1:] - values[:-1]) / (times_s[1:] - times_s[:-1])[:, None]
    slopes[-1] = 0.0
    return slopes


class PlanEncoder:
    """The CDR bytes of :func:`plan_msg` written straight from the arrays, for plans of one shape.

    The planner publishes a plan of the same joint names and knot count at every update. The
    message's layout then never changes: the encoder lays it out once (with the codec of
    :mod:`~lac_casadi.ros.cdr`) and keeps it as a prefix (the header, the names, the point count)
    and the points as rows of 8-byte words; per plan it fills the rows' positions, slopes and
    times and joins the bytes, without building the message's point objects. The bytes are those
    of ``plan_msg(...).serialize()`` (the tests compare them, and with Cyclone DDS's serializer);
    :func:`~lac_casadi.ros.dds.write_cdr` publishes them.

    Layout of one point (plain CDR; P is its positions' first byte, which the alignment of
    doubles puts at a multiple of 8 after the encapsulation header): positions at P, the
    velocities' count (and 4 bytes of padding) at P + 8 nq, the velocities at P + 8 nq + 8, the
    empty accelerations' and effort's counts at P + 16 nq + 8, time_from_start (int32 sec, uint32
    nanosec) at P + 16 nq + 16, the next point's count and padding at P + 16 nq + 24, and its
    positions at P + 16 nq + 32, whatever the names before them. So the points, from the first
    one's positions on, are rows of 2 nq + 4 words (the last row one word short).

    Args:
        names: The joint names, in the order of the values' columns.
        n_points: The knot count of every plan.

    Raises:
        InputError: No names, or fewer than two knots.
    """

    def __init__(self, names: Sequence[str], n_points: int) -> None:
        if not names or n_points < 2:
            raise InputError(f"a plan needs joint names and at least 2 knots; got {len(names)} names, {n_points} knots")
        self.names = list(names)
        self.n_points = int(n_points)
        nq = len(self.names)
        zeros = [0.0] * nq
        proto = JointTrajectory(
            header=Header(stamp=time_msg(0), frame_id=""),
            joint_names=self.names,
            points=[JointTrajectoryPoint(positions=zeros, velocities=zeros) for _ in range(self.n_points)],
        )
        template = bytes(proto.serialize())
        width = 2 * nq + 4
        first = len(template) - (self.n_points * width - 1) * 8  # the first point's positions
        self._prefix = template[:first]
        self._rows = np.frombuffer(template[first:] + bytes(8), dtype="<f8").reshape(self.n_points, width).copy()

    def encode(self, t_ns: int, times_s: np.ndarray, values: np.ndarray) -> bytes:
        """The message of ``plan_msg(names, t_ns, times_s, values)`` as CDR with its header.

        Raises:
            InputError: ``values`` not (n_points, nq), or ``times_s`` not (n_points,).
        """
        values = np.asarray(values, dtype=float)
        times_s = np.asarray(times_s, dtype=float)
        nq = len(self.names)
        if values.shape != (self.n_points, nq) or times_s.shape != (self.n_points,):
            raise InputError(
                f"PlanEncoder for {self.n_points} knots of {nq} joints got values of shape {values.shape} "
                f"and times of shape {times_s.shape}"
            )
        rows = self._rows.copy()
        rows[:, :nq] = values
        rows[:, nq + 1 : 2 * nq + 1] = plan_slopes(times_s, values)
        ns = np.rint(times_s * 1e9).astype(np.int64)
        sec = ns // 1_000_000_000
        rows.view("<i8")[:, 2 * nq + 2] = sec + ((ns - sec * 1_000_000_000) << 32)  # int32 sec, uint32 nanosec
        sec0, nanosec0 = divmod(int(t_ns), 1_000_000_000)
        return self._prefix[:4] + _STAMP.pack(sec0, nanosec0) + self._prefix[12:] + rows.tobytes()[:-8]


_STAMP = struct.Struct("<iI")


def read_plan(
    msg: JointTrajectory,
    names: Sequence[str],
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> tuple[int, np.ndarray, np.ndarray]:
    """``(stamp [ns], times (K,) [s] after it, values (K, nq) [rad] in the model's joint order)``.

    Args:
        msg: The plan.
        names: The model's joint names.
        lower, upper: (nq,) the model's joint limits [rad]; a position beyond them by more than
            :data:`LIMIT_TOLERANCE` is refused (``None``: not checked).

    Raises:
        BadMessage: Names that do not match the model, no points, a point whose positions (or
            velocities) have another length than ``joint_names``, NaN or inf, a position beyond
            the joint limits, or times that do not increase.
    """
    idx = _joint_index(msg.joint_names, names, "nullspace_plan.joint_names")
    if not msg.points:
        raise BadMessage("nullspace_plan has no points")
    n = len(msg.joint_names)
    for k, pt in enumerate(msg.points):
        if len(pt.positions) != n or len(pt.velocities) not in (0, n):
            raise BadMessage(
                f"nullspace_plan point {k} has {len(pt.positions)} positions and {len(pt.velocities)} velocities "
                f"for {n} joint names; give one per name"
            )
    values = np.array([pt.positions for pt in msg.points], dtype=float)[:, idx]
    _finite(values, "nullspace_plan positions", list(names))
    if lower is not None and upper is not None:
        beyond = np.maximum(np.asarray(lower) - values, values - np.asarray(upper))
        if beyond.max() > LIMIT_TOLERANCE:
            k, j = np.unravel_index(int(np.argmax(beyond)), beyond.shape)
            raise BadMessage(
                f"nullspace_plan point {k}: {names[j]} at {values[k, j]:.4f} rad, outside its limits "
                f"[{lower[j]:.4f}, {upper[j]:.4f}]; plan within the joint limits"
            )
    vel = [pt.velocities for pt in msg.points if len(pt.velocities)]
    if vel:
        _finite(np.array(vel, dtype=float), "nullspace_plan velocities", list(msg.joint_names))
    times = np.array([duration_seconds(pt.time_from_start) for pt in msg.points])
    if not np.all(np.isfinite(times)) or np.any(times < 0) or np.any(np.diff(times) <= 0):
        raise BadMessage("nullspace_plan time_from_start must be valid, >= 0 and increasing")
    return stamp_ns(msg.header.stamp), times, values


def status(level: int, name: str, message: str, values: dict[str, object] | None = None) -> DiagnosticStatus:
    """A diagnostic_msgs/DiagnosticStatus (``values`` as key/value strings; a float that is not finite is
    left out, so that no NaN is published, not even as text)."""
    kv = [
        KeyValue(key=str(k), value=f"{v:.6g}" if isinstance(v, float) else str(v))
        for k, v in (values or {}).items()
        if not (isinstance(v, float) and not math.isfinite(v))
    ]
    return DiagnosticStatus(level=int(level), name=name, message=message, hardware_id="lac_casadi", values=kv)


def diagnostic_array(t_ns: int, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
    """A diagnostic_msgs/DiagnosticArray of ``statuses`` at ``t_ns``."""
    return DiagnosticArray(header=Header(stamp=time_msg(t_ns), frame_id=""), status=list(statuses))


def quats_of(rotations: np.ndarray) -> np.ndarray:
    """(K, 4) unit quaternions (w, x, y, z), w >= 0, of rotations (K, 3, 3) (Shepperd's method, batched).

    Each row takes the largest of 4w^2, 4x^2, 4y^2, 4z^2 as its pivot, as
    :func:`~lac_casadi.geometry.matrix_to_quat` (its slow twin) does one rotation at a time.
    """
    m = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    squares = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1)
    pivot = np.argmax(squares, axis=1)
    s = 2.0 * np.sqrt(np.maximum(squares[np.arange(len(m)), pivot], 1e-300))  # 4 |pivot component|
    a, b, c = m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]  # 4w (x, y, z)
    d, e, f = m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1]  # 4xy, 4xz, 4yz
    by_pivot = np.stack(
        [
            np.stack([s * s / 4, a, b, c], axis=1),  # w: 4w * (w, x, y, z)
            np.stack([a, s * s / 4, d, e], axis=1),  # x: 4x * (w, x, y, z)
            np.stack([b, d, s * s / 4, f], axis=1),  # y
            np.stack([c, e, f, s * s / 4], axis=1),  # z
        ],
        axis=1,
    )
    q = by_pivot[np.arange(len(m)), pivot] / s[:, None]
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)
