"""Small CasADi helpers shared by the symbolic model, the dynamics and the objective terms.

Rigid transforms as (R, p) pairs of SX expressions, a branch-free selection
that folds conditions known at build time, an explicit Cholesky factor, and
the closest points of two segments with the capsule distance built on them.
Nothing here knows a robot or a problem.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..robots.model import JointKind
from .threads import casadi_locked

__all__ = [
    "NORM_EPS",
    "PARALLEL_EPS",
    "POINT_EPS",
    "SNAP_EPS",
    "axis_rotation",
    "capsule_distance_expr",
    "capsule_distance_function",
    "cholesky_sx",
    "clamp01",
    "compose",
    "inverse_lower_frobenius_sq",
    "joint_motion",
    "reciprocal",
    "segment_closest_parameters",
    "select",
    "snap",
]

# Squared segment length below which a capsule is treated as a sphere [m^2].
POINT_EPS = 1e-12
# Segments count as parallel when sin^2 of their angle is below this [-].
PARALLEL_EPS = 1e-12
# Added under the square root of the squared segment distance so that the
# gradient stays finite when the segments touch or cross [m^2]. It moves the
# distance by at most 1e-10 m, and only when the segments meet.
NORM_EPS = 1e-20
# Placement entries smaller than this are round-off of sin(pi), cos(pi/2):
# snapping them to zero keeps the SX graphs (and the generated C) small [-].
SNAP_EPS = 1e-14

Scalar = ca.SX | ca.MX | float


def snap(m: np.ndarray) -> np.ndarray:
    """A float copy of ``m`` with the entries below :data:`SNAP_EPS` in magnitude set to zero."""
    m = np.array(m, dtype=float)
    m[np.abs(m) < SNAP_EPS] = 0.0
    return m


def compose(R1: ca.SX, p1: ca.SX, R2: ca.SX | ca.DM, p2: ca.SX | ca.DM) -> tuple[ca.SX, ca.SX]:
    """The transform (R1, p1) * (R2, p2) = (R1 R2, R1 p2 + p1)."""
    return ca.mtimes(R1, R2), ca.mtimes(R1, p2) + p1


def axis_rotation(axis: tuple[float, float, float], angle: ca.SX) -> ca.SX:
    """Rotation by ``angle`` [rad] about a unit ``axis`` as a 3x3 SX matrix (Rodrigues' formula).

    The coordinate axes get their sparse elementary rotations, which keeps the graph small.
    """
    c, s = ca.cos(angle), ca.sin(angle)
    if axis == (1.0, 0.0, 0.0):
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if axis == (0.0, 1.0, 0.0):
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    if axis == (0.0, 0.0, 1.0):
        return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
    x, y, z = axis
    K = ca.DM([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return ca.DM.eye(3) + s * K + (1 - c) * ca.DM(np.outer(axis, axis) - np.eye(3))


def joint_motion(R: ca.SX, p: ca.SX, kind: JointKind, position: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The frame (R, p) moved by a joint at ``position`` along its own axis.

    Revolute: R Rot(axis, position) [rad]; prismatic: p + R axis position [m].
    """
    if kind.kind == "revolute":
        return ca.mtimes(R, axis_rotation(kind.axis, position)), p
    return R, p + ca.mtimes(R, ca.DM(kind.axis)) * position


def clamp01(x: ca.SX) -> ca.SX:
    """``x`` clamped to [0, 1]."""
    return ca.fmin(ca.fmax(x, 0), 1)


def select(cond: ca.SX | bool, a: Scalar, b: Scalar) -> Scalar:
    """``if_else`` that folds a condition known in Python (a bool) at build time."""
    if isinstance(cond, bool):
        return a if cond else b
    return ca.if_else(cond, a, b)


# Divisions are written as products with one reciprocal wherever a divisor repeats (or is a
# constant): a division costs several times a multiplication, and forward derivatives of x / y
# add a division per direction. This changes results by rounding only.


def reciprocal(y: Scalar) -> Scalar:
    """1 / y, written 2 / (2 y) (bitwise the same value).

    CasADi rewrites x * (1 / y) back into x / y, but keeps a product with this.
    """
    return 2 / (2 * y)


def cholesky_sx(A: ca.SX) -> tuple[list[list[ca.SX]], list[ca.SX]]:
    """Lower Cholesky factor of a small symmetric positive definite SX matrix, and 1 / its diagonal.

    Returns:
        ``(L, inv)``: ``L`` as nested lists (row, column) of SX scalars, zero above the
        diagonal; ``inv[j] = 1 / L[j][j]``.
    """
    n = A.shape[0]
    L = [[0] * n for _ in range(n)]
    inv = [0] * n
    for j in range(n):
        s = A[j, j] - sum(L[j][k] ** 2 for k in range(j))
        L[j][j] = ca.sqrt(s)
        inv[j] = reciprocal(L[j][j])
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) * inv[j]
    return L, inv


def inverse_lower_frobenius_sq(L: list[list[ca.SX]], inv: list[ca.SX]) -> ca.SX:
    """||L^-1||_F^2 of a lower-triangular factor (``inv``: 1 / its diagonal), by forward substitution."""
    n = len(L)
    total = 0
    for c in range(n):  # column c of L^-1 solves L x = e_c
        x = [0] * n
        for i in range(c, n):
            rhs = (1 if i == c else 0) - sum(L[i][k] * x[k] for k in range(c, i))
            x[i] = rhs * inv[i]
            total = total + x[i] ** 2
    return total


def segment_closest_parameters(
    p1: ca.SX,
    q1: ca.SX,
    p2: ca.SX,
    q2: ca.SX,
    lengths_sq: tuple[float, float] | None = None,
) -> tuple[ca.SX, ca.SX]:
    """Parameters ``(s, t)`` of the closest points ``p1 + s(q1-p1)``, ``p2 + t(q2-p2)``.

    The branch-free SX form of the standard clamped closest-point algorithm
    for two segments. It handles zero-length segments (points) and parallel
    segments; every division is guarded, so no branch produces inf or NaN.

    Args:
        p1, q1: Endpoints of segment 1 (3x1) [m].
        p2, q2: Endpoints of segment 2 (3x1) [m].
        lengths_sq: The two squared segment lengths [m^2], when they are known
            numbers (the segments of rigid capsules): the algorithm then uses them
            instead of computing them, and drops the branches they decide (about a
            quarter of the operations). They must equal ``|q1 - p1|^2`` and
            ``|q2 - p2|^2``.
    """
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    if lengths_sq is None:
        a, e = ca.dot(d1, d1), ca.dot(d2, d2)
        a_ok, e_ok = a > POINT_EPS, e > POINT_EPS
        a_s, e_s = ca.if_else(a_ok, a, 1), ca.if_else(e_ok, e, 1)
    else:
        a, e = (float(v) for v in lengths_sq)
        a_ok, e_ok = a > POINT_EPS, e > POINT_EPS  # Python bools: the branches fold away
        a_s, e_s = (a if a_ok else 1.0), (e if e_ok else 1.0)
    b, c, f = ca.dot(d1, d2), ca.dot(d1, r), ca.dot(d2, r)
    denom = a * e - b * b
    parallel = denom <= PARALLEL_EPS * a_s * e_s
    # General case: the closest point of the infinite lines on segment 1
    # (any point when parallel), then the closest point on segment 2, then
    # segment 1 again if segment 2's parameter had to be clamped.
    inv_a, inv_e = 1 / a_s, 1 / e_s  # constants when the lengths are known
    s = ca.if_else(parallel, 0, clamp01((b * f - c * e) / ca.if_else(parallel, 1, denom)))
    t = (b * s + f) * inv_e
    s = ca.if_else(t < 0, clamp01(-c * inv_a), ca.if_else(t > 1, clamp01((b - c) * inv_a), s))
    t = clamp01(t)
    s = select(a_ok, select(e_ok, s, clamp01(-c * inv_a)), 0)
    t = select(e_ok, select(a_ok, t, clamp01(f * inv_e)), 0)
    return s, t


def capsule_distance_expr(
    a1: ca.SX,
    b1: ca.SX,
    r1: Scalar,
    a2: ca.SX,
    b2: ca.SX,
    r2: Scalar,
    lengths_sq: tuple[float, float] | None = None,
) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """Signed distance of the capsules (a1, b1, r1) and (a2, b2, r2) [m], and what its gradient needs.

    Returns:
        ``(d, n, s, t)``: the distance, the unit direction n of the gap between the
        closest points, and their segment parameters. Since (s, t) minimise the gap,
        their own variation does not enter the gradient:
        d(d)/d(a1, b1, a2, b2) = ((1 - s) n, s n, -(1 - t) n, -t n).
        ``lengths_sq`` as in :func:`segment_closest_parameters`.
    """
    s, t = segment_closest_parameters(a1, b1, a2, b2, lengths_sq)
    gap = (a1 + s * (b1 - a1)) - (a2 + t * (b2 - a2))
    norm = ca.sqrt(ca.dot(gap, gap) + NORM_EPS)
    return norm - r1 - r2, gap * reciprocal(norm), s, t


@casadi_locked
def capsule_distance_function() -> ca.Function:
    """``capsule_distance(a1, b1, r1, a2, b2, r2) -> d``: signed distance of two capsules [m].

    ``d`` is the segment-to-segment distance minus both radii: positive when
    apart, zero when touching, negative when penetrating (then ``-d`` is the
    penetration depth along the segments' closest-point line).
    """
    a1, b1, a2, b2 = (ca.SX.sym(n, 3) for n in ("a1", "b1", "a2", "b2"))
    r1, r2 = ca.SX.sym("r1"), ca.SX.sym("r2")
    d = capsule_distance_expr(a1, b1, r1, a2, b2, r2)[0]
    return ca.Function(
        "capsule_distance",
        [a1, b1, r1, a2, b2, r2],
        [d],
        ["a1", "b1", "r1", "a2", "b2", "r2"],
        ["d"],
    )
