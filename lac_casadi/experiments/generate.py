"""``lac-casadi generate``: the horizon solver of a robot, generated as C and compiled (or found in the cache)."""

from __future__ import annotations

from pathlib import Path
from typing import IO

from ..codegen import BuildInfo, generate
from ..codegen.build import PORTABLE_FLAGS
from ..nlp import LacProblem, ProblemConfig, SolverOptions
from ..paths import cache_dir
from ..robots import load_robot

__all__ = ["generate_solver"]


def generate_solver(
    kind: str = "gn",
    *,
    robot: str | Path | None = None,
    horizon: int = 10,
    dt: float = 0.01,
    max_iter: int = 100,
    tol: float = 1e-8,
    rti_steps: int = 1,
    portable: bool = False,
    out: str | Path | None = None,
    log: IO[str] | bool | None = None,
) -> BuildInfo:
    """Build the horizon problem of a robot and generate its solver of one kind.

    Args:
        kind: Solver kind: ``gn``, ``gn-rti``, ``sqp``, ``rti`` or ``ipopt``.
        robot: A robot spec TOML or a bundled robot name (``None``: the bundled dual iiwa 14).
        horizon: Horizon steps N.
        dt: Horizon step [s].
        max_iter: SQP iteration cap.
        tol: Convergence tolerance.
        rti_steps: SQP steps per RTI update.
        portable: Compile without ``-march=native`` (:data:`~lac_casadi.codegen.build.PORTABLE_FLAGS`).
        out: Cache folder (default: :func:`~lac_casadi.paths.cache_dir`).
        log: Where the build log goes (a text stream), ``False`` for nowhere.

    Returns:
        The cache entry, built or reused.
    """
    problem = LacProblem(load_robot(robot), ProblemConfig(horizon=horizon, dt=dt))
    options = SolverOptions(max_iter=max_iter, tol=tol, rti_steps=rti_steps)
    flags = PORTABLE_FLAGS if portable else None
    return generate(problem, kind, options, out=cache_dir(out), log=log, flags=flags)
