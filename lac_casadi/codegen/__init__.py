"""Generate the look-ahead solver as C, compile it, cache it, and load it behind the Solver interface.

from lac_casadi.codegen import load_solver
solver = load_solver(problem, "sqp")          # builds generated/lac_sqp_n10-<hash>/ or reuses it
result = solver.solve(request, weights, warm=previous)
"""

from .build import DEFAULT_FLAGS, BuildInfo, find_compiler, generate, lookup, validate_entry
from .emit import KINDS
from .solver_lib import load_solver, make_solver

__all__ = [
    "DEFAULT_FLAGS",
    "KINDS",
    "BuildInfo",
    "find_compiler",
    "generate",
    "load_solver",
    "lookup",
    "make_solver",
    "validate_entry",
]
