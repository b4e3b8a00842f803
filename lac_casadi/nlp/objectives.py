"""The names of the former objectives module, re-exported for old imports.

The terms are defined once in :mod:`lac_casadi.nlp.terms`; the MX and the fused
SX stage functions are assembled from them in :mod:`lac_casadi.nlp.stages`.
"""

from __future__ import annotations

from ..symbolic.linalg import cholesky_sx, reciprocal
from .stages import FusedStage, StageFunctions, build_fused_stage, build_stage
from .terms import (
    TARGET_PER_ARM,
    TERM_NAMES,
    collision_outer,
    joint_limit_residual,
    manipulability_surrogate,
    smooth_clearance,
    soft_min,
)

__all__ = [
    "TARGET_PER_ARM",
    "TERM_NAMES",
    "FusedStage",
    "StageFunctions",
    "build_fused_stage",
    "build_stage",
    "cholesky_sx",
    "collision_outer",
    "joint_limit_residual",
    "manipulability_surrogate",
    "reciprocal",
    "smooth_clearance",
    "soft_min",
]
