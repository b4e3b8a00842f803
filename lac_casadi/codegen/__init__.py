"""Generate the look-ahead solver as C, compile it, cache it, and load it behind the Solver interface.

from lac_casadi.codegen import make_solver
solver = make_solver(problem, "gn")           # builds generated/lac_gn_n10-<hash>/ or reuses it
result = solver.solve(request, weights, warm=previous)

:func:`make_solver` (:mod:`lac_casadi.codegen.registry`) makes every solver kind, in-process or
generated; :func:`load_solver` is its generated path.
"""

from .build import DEFAULT_FLAGS, BuildInfo, find_compiler, generate, lookup
from .cache import validate_entry
from .emit import KINDS
from .registry import (
    GENERATED_KIND,
    MODE_KINDS,
    SOLVER_KINDS,
    kind_for_mode,
    load_solver,
    lookup_generated,
    make_solver,
)

__all__ = [
    "DEFAULT_FLAGS",
    "GENERATED_KIND",
    "KINDS",
    "MODE_KINDS",
    "SOLVER_KINDS",
    "BuildInfo",
    "find_compiler",
    "generate",
    "kind_for_mode",
    "load_solver",
    "lookup",
    "lookup_generated",
    "make_solver",
    "validate_entry",
]
