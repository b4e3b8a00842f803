"""Symbolic stage: CasADi SX functions of a robot model, with named inputs and outputs.

* :mod:`~lac_casadi.symbolic.kinematics`: :class:`SymbolicModel`, forward kinematics,
  flange Jacobians and capsule distances.
* :mod:`~lac_casadi.symbolic.dynamics`: RNEA, nonlinear effects and the mass matrix.
* :mod:`~lac_casadi.symbolic.linalg`: small SX helpers (transforms, Cholesky, segment
  closest points, the capsule distance).
* :mod:`~lac_casadi.symbolic.control_law`: the impedance law of the compiled loop.
* :mod:`~lac_casadi.symbolic.threads`: :data:`CASADI_LOCK`, held around CasADi work on
  threads (CasADi's objects are not thread-safe).

No weights and no horizon live here.
"""

from .control_law import GAIN_SCALARS, controller_function, flange_bias_function, log3_expr
from .dynamics import mass_matrix_function, nonlinear_effects_function, rnea_expr
from .kinematics import SymbolicModel
from .linalg import NORM_EPS, capsule_distance_function, cholesky_sx, segment_closest_parameters
from .threads import CASADI_LOCK

__all__ = [
    "CASADI_LOCK",
    "GAIN_SCALARS",
    "NORM_EPS",
    "SymbolicModel",
    "capsule_distance_function",
    "cholesky_sx",
    "controller_function",
    "flange_bias_function",
    "log3_expr",
    "mass_matrix_function",
    "nonlinear_effects_function",
    "rnea_expr",
    "segment_closest_parameters",
]
