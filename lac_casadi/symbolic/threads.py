"""One process-wide lock for CasADi, whose objects are not thread-safe.

CasADi releases the GIL inside its calls, and building or copying any of its objects
(``SX``, ``MX``, ``DM``, a ``Function``, a sparsity pattern) touches reference counts and
caches that it does not guard. Two threads that build problems, or evaluate CasADi functions
with NumPy arguments (which become ``DM``), at the same time can corrupt that memory and
crash the process. The generated ``gn`` libraries and the compiled loop do not use CasADi at
run time and keep all their state per instance, so separate instances of those may run on
separate threads without it.

The library's builders (the symbolic model and functions, :class:`~lac_casadi.nlp.LacProblem`,
the in-process backends, code generation) and its CasADi evaluations and in-process solves hold
:data:`CASADI_LOCK` (:func:`casadi_locked`). ``compare``'s jobs on the threads of one Dask worker
hold it whole, so those threads run one job at a time (worker processes run in parallel). Code
that calls CasADi itself on threads holds it too.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import ParamSpec, TypeVar

__all__ = ["CASADI_LOCK", "casadi_locked"]

_P = ParamSpec("_P")
_R = TypeVar("_R")

CASADI_LOCK = threading.RLock()
"""Held by whatever uses CasADi on a thread that may not be the only one (re-entrant)."""


def casadi_locked(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """``fn``, run holding :data:`CASADI_LOCK` (for the builders that make CasADi objects)."""

    @functools.wraps(fn)
    def locked(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        with CASADI_LOCK:
            return fn(*args, **kwargs)

    return locked
