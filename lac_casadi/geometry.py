"""The one SO(3) and pose toolkit of lac_casadi (numpy).

Conventions (DESIGN.md): rotation matrices in code; unit quaternions ordered
(w, x, y, z) in files, on the CLI and on messages; URDF roll-pitch-yaw as
R = Rz(yaw) Ry(pitch) Rx(roll); poses in metres in the world frame. A pose
packed for a solver parameter vector is 12 numbers: position, then the rotation
matrix column by column (CasADi's column-major order).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_quat",
    "matrix_to_rpy",
    "pack_pose",
    "quat_to_matrix",
    "rotation_angle",
    "rpy_to_matrix",
    "skew",
    "unpack_pose",
]


def rpy_to_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw [rad] to a rotation matrix, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_rpy(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix to URDF roll-pitch-yaw [rad] (the inverse of :func:`rpy_to_matrix`)."""
    m = np.asarray(rot, dtype=float)
    pitch = math.atan2(-m[2, 0], math.hypot(m[0, 0], m[1, 0]))
    if abs(math.cos(pitch)) < 1e-12:  # gimbal lock: roll and yaw share one axis
        return np.array([0.0, pitch, math.atan2(-m[0, 1], m[1, 1])])
    return np.array([math.atan2(m[2, 1], m[2, 2]), pitch, math.atan2(m[1, 0], m[0, 0])])


def quat_to_matrix(quat: np.ndarray | Sequence[float]) -> np.ndarray:
    """Unit quaternion(s) (w, x, y, z), shape (..., 4), to rotation matrices (..., 3, 3).

    The quaternion is normalised first, so a slightly denormalised input gives a rotation.
    """
    q = np.asarray(quat, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) to a unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    m = np.asarray(rot, dtype=float)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def skew(v: Sequence[float]) -> np.ndarray:
    """The matrix [v]x with [v]x u = v x u."""
    x, y, z = (float(a) for a in v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def axis_angle_to_matrix(axis: Sequence[float], angle: float) -> np.ndarray:
    """Rodrigues' formula: the rotation by ``angle`` [rad] about the unit ``axis``."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = skew(a)
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def rotation_angle(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """The angle [rad] of R_a^T R_b, batched over leading axes (numerically safe near 0 and pi)."""
    rel = np.einsum("...ji,...jk->...ik", np.asarray(rot_a, dtype=float), np.asarray(rot_b, dtype=float))
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.arccos(cos)


def pack_pose(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Position(s) (..., 3) and rotation(s) (..., 3, 3) to 12-vectors (..., 12): p, then R column-major."""
    p = np.asarray(position, dtype=float)
    r = np.swapaxes(np.asarray(rotation, dtype=float), -1, -2)
    return np.concatenate([p, r.reshape(*r.shape[:-2], 9)], axis=-1)


def unpack_pose(packed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`pack_pose`: (positions (..., 3), rotations (..., 3, 3))."""
    x = np.asarray(packed, dtype=float)
    return x[..., :3], np.swapaxes(x[..., 3:12].reshape(*x.shape[:-1], 3, 3), -1, -2)
