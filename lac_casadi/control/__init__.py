"""Control stage: the numeric dual-arm impedance controller with its nullspace joint impedance.

The SX twin of the same law, generated as C for the compiled loop, is
:func:`lac_casadi.symbolic.control_law.controller_function` (re-exported here).
"""

from .impedance import (
    GAIN_SCALARS,
    ControllerGains,
    ControlOutput,
    ImpedanceController,
    controller_function,
    log3_expr,
)

__all__ = [
    "GAIN_SCALARS",
    "ControlOutput",
    "ControllerGains",
    "ImpedanceController",
    "controller_function",
    "log3_expr",
]
