"""lac_casadi: look-ahead nullspace control of dual-arm robots with CasADi.

The data flows one way: robot files (``models/``) -> :class:`RobotModel`
(Pinocchio + arm specs) -> :class:`SymbolicModel` (CasADi SX functions) ->
horizon NLP -> generated solver -> MuJoCo runtime loop.
"""

from . import _legacy
from .errors import LacError
from .robots import CollisionPair, RobotModel, load_robot
from .robots.spec import ArmSpec, Capsule, load_description
from .symbolic.kinematics import SymbolicModel

__version__ = "0.1.0"

_legacy.install()

__all__ = [
    "ArmSpec",
    "Capsule",
    "CollisionPair",
    "LacError",
    "RobotModel",
    "SymbolicModel",
    "load_description",
    "load_robot",
]
