"""The inputs of one look-ahead update, and their validation at the boundary.

A :class:`PlanRequest` is what a solver takes. :func:`make_request` checks the raw
arrays once (shapes, finite values, unit quaternions, proper rotations) and
broadcasts held targets over the horizon; :meth:`LacProblem.request
<lac_casadi.nlp.problem.LacProblem.request>` calls it with the problem's sizes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from ..geometry import quat_to_matrix

__all__ = ["PlanRequest", "check_array", "make_request"]

# |R^T R - I| beyond this is not a rotation matrix (rounding of a matrix read from a file
# stays far below it)
ORTHONORMAL_TOL = 1e-6
# | |q| - 1 | beyond this is not a unit quaternion: the input is normalised, so a few digits suffice
UNIT_QUAT_TOL = 1e-3


@dataclass(frozen=True)
class PlanRequest:
    """The inputs of one look-ahead update (validated by :meth:`LacProblem.request`).

    Attributes:
        q_current: (nq,) measured configuration [rad]; the initial guess of a cold start.
        q_commanded: (3, nq) the last three commanded configurations, oldest
            first (the last row is the most recent command) [rad]; they enter
            the jerk at the start of the horizon.
        target_p: (N, n_arms, 3) desired flange positions at steps t+1..t+N [m].
        target_R: (N, n_arms, 3, 3) desired flange rotations at those steps.
    """

    q_current: np.ndarray
    q_commanded: np.ndarray
    target_p: np.ndarray
    target_R: np.ndarray


def check_array(name: str, value: ArrayLike, shapes: Sequence[tuple[int, ...]]) -> np.ndarray:
    """``value`` as a float array of one of ``shapes``, with finite entries only.

    Raises:
        InputError: not numeric, another shape (the message shows both), or NaN / inf
            (the message shows where).
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numeric, got {type(value).__name__}: {exc}") from None
    if arr.shape not in shapes:
        want = " or ".join(str(s) for s in shapes)
        raise InputError(f"{name} has shape {arr.shape}, expected {want}")
    bad = ~np.isfinite(arr)
    if bad.any():
        raise InputError(f"{name} contains NaN or inf at {np.argwhere(bad)[:5].tolist()}; give finite values")
    return arr


def _target_rotations(
    target_R: ArrayLike | None, target_quat: ArrayLike | None, horizon: int, n_arms: int
) -> np.ndarray:
    """(N, n_arms, 3, 3) proper rotations from exactly one of matrices and quaternions (w, x, y, z)."""
    N, na = horizon, n_arms
    if (target_R is None) == (target_quat is None):
        raise InputError("give exactly one of target_R (rotation matrices) and target_quat (w, x, y, z)")
    if target_quat is not None:
        tq = check_array("target_quat", target_quat, [(N, na, 4), (na, 4)])
        norms = np.linalg.norm(tq, axis=-1)
        if np.any(np.abs(norms - 1) > UNIT_QUAT_TOL):
            raise InputError(
                f"target_quat must hold unit quaternions (w, x, y, z); norms range {norms.min():.4g}..{norms.max():.4g}"
            )
        target_R = quat_to_matrix(tq)
    rotations = check_array("target_R", target_R, [(N, na, 3, 3), (na, 3, 3)])
    if rotations.ndim == 3:
        rotations = np.broadcast_to(rotations, (N, na, 3, 3)).copy()
    ortho = np.abs(np.einsum("...ji,...jk->...ik", rotations, rotations) - np.eye(3)).max()
    if ortho > ORTHONORMAL_TOL or np.any(np.linalg.det(rotations) < 0):
        raise InputError(f"target_R must hold rotation matrices (R^T R = I, det R = +1); deviation {ortho:.2e}")
    return rotations


def make_request(
    q_current: ArrayLike,
    q_commanded: ArrayLike,
    target_p: ArrayLike,
    target_R: ArrayLike | None = None,
    *,
    target_quat: ArrayLike | None = None,
    horizon: int,
    nq: int,
    n_arms: int,
) -> PlanRequest:
    """Validate and package the inputs of one update (see :meth:`LacProblem.request`).

    Args:
        q_current: (nq,) measured configuration [rad].
        q_commanded: (3, nq) last three commands, oldest first; a single (nq,)
            vector means the robot was at rest there.
        target_p: (N, n_arms, 3) flange positions [m], or (n_arms, 3) held over the horizon.
        target_R: (N, n_arms, 3, 3) rotation matrices, or (n_arms, 3, 3) held.
        target_quat: Instead of ``target_R``: unit quaternions (w, x, y, z),
            shape (N, n_arms, 4) or (n_arms, 4).
        horizon, nq, n_arms: The problem's sizes N, joints and arms.

    Raises:
        InputError: on a wrong shape (showing the shape given and the one
            expected), NaN or inf anywhere, or a rotation that is not orthonormal.
    """
    N, na = horizon, n_arms
    q_now = check_array("q_current", q_current, [(nq,)])
    q_cmd = np.asarray(q_commanded, dtype=float)
    if q_cmd.shape == (nq,):
        q_cmd = np.tile(q_cmd, (3, 1))
    q_cmd = check_array("q_commanded", q_cmd, [(3, nq)])
    positions = check_array("target_p", target_p, [(N, na, 3), (na, 3)])
    if positions.ndim == 2:
        positions = np.broadcast_to(positions, (N, na, 3)).copy()
    rotations = _target_rotations(target_R, target_quat, N, na)
    return PlanRequest(q_now, q_cmd, positions, rotations)
