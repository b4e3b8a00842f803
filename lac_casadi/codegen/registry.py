"""One factory for every solver kind, in-process or generated, and the run mode -> kind table.

The vocabulary (DESIGN.md): a solver *kind* is how one update is solved (gn, gn-rti,
sqp, rti, ipopt, slsqp, slsqp-fd, and the library peers fatrop and sqp-hpipm, which solve the
horizon NLP in its state-lifted form, :mod:`lac_casadi.nlp.lifted`); a run *mode* is
what the loop does (none, sequential, horizon, rti, mink). :data:`SOLVER_KINDS` says
which kinds run in-process and which can be generated as C; :data:`MODE_KINDS` says
which kind each mode plans with. :func:`make_solver` makes a
:class:`~lac_casadi.nlp.solvers.Solver` of any kind::

    solver = make_solver(problem, "gn")                  # generated (built or reused from the cache)
    solver = make_solver(problem, "sqp")                 # in-process CasADi sqpmethod
    solver = make_solver(problem, "sqp", generated=True) # the same NLP as generated C
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from ..errors import InputError, closest_names
from ..nlp import LacProblem, Solver, SolverOptions
from ..nlp.config import deadline_refused
from ..nlp.solvers import FORMULATIONS
from ..nlp.solvers import make_solver as in_process_solver
from .build import generate, lookup
from .emit import GN_KINDS
from .solver_lib import GN_STATUS, GnStats, LacStats, check_stats_layout, open_backend

# GN_STATUS, GnStats, LacStats and check_stats_layout are re-exported for the old module path
# lac_casadi.codegen.loader (now this module, see lac_casadi._legacy), which had them beside load_solver.
__all__ = [
    "GENERATED_KIND",
    "GN_STATUS",
    "MODE_KINDS",
    "SOLVER_KINDS",
    "GnStats",
    "KindInfo",
    "LacStats",
    "ModeKinds",
    "check_stats_layout",
    "kind_for_mode",
    "load_solver",
    "lookup_generated",
    "make_solver",
]


@dataclass(frozen=True)
class KindInfo:
    """What a solver kind is and where it runs.

    Attributes:
        name: The kind's name.
        in_process: Solved in Python by CasADi nlpsol or SciPy (:mod:`lac_casadi.nlp.solvers`).
        generated: Can be generated as C and compiled (:mod:`lac_casadi.codegen`).
        formulations: The formulations it solves (generated solvers: the horizon one only).
        summary: One line for help texts.
    """

    name: str
    in_process: bool
    generated: bool
    formulations: tuple[str, ...]
    summary: str


_HORIZON = ("horizon",)
SOLVER_KINDS: dict[str, KindInfo] = {
    k.name: k
    for k in (
        KindInfo("gn", False, True, _HORIZON, "banded Gauss-Newton SQP with its own dual active-set QP, converged"),
        KindInfo("gn-rti", False, True, _HORIZON, "the gn kind's real-time iteration (rti_steps steps)"),
        KindInfo("sqp", True, True, FORMULATIONS, "CasADi sqpmethod + DAQP, Gauss-Newton Hessian, converged"),
        KindInfo("rti", True, True, FORMULATIONS, "CasADi sqpmethod + DAQP, rti_steps full steps"),
        KindInfo("ipopt", True, True, FORMULATIONS, "Ipopt (generated: its evaluations in C)"),
        KindInfo("slsqp", True, False, FORMULATIONS, "SciPy SLSQP with CasADi gradients"),
        KindInfo("slsqp-fd", True, False, FORMULATIONS, "SciPy SLSQP with finite-difference gradients"),
        KindInfo("fatrop", True, False, _HORIZON, "library peer: fatrop, state-lifted form, exact Hessian"),
        KindInfo("sqp-hpipm", True, False, _HORIZON, "library peer: sqpmethod + HPIPM, state-lifted, Gauss-Newton"),
    )
}


@dataclass(frozen=True)
class ModeKinds:
    """The solver of a run mode.

    Attributes:
        generated: The generated kind the mode plans with when it is built (``None``: none).
        in_process: The in-process kind it falls back to, or plans with (``None``: none).
        formulation: The formulation it solves.
    """

    generated: str | None
    in_process: str | None
    formulation: str


# Run mode -> solver kind. horizon and rti plan with the generated banded Gauss-Newton SQP,
# converged or one step; without it they fall back to CasADi's sqpmethod in-process (same NLP,
# same iterations). sequential runs Algorithm 1 in-process with the run's sequential_method
# (RunSettings: sqp by default; slsqp is the paper's). none plans nothing; mink is the
# library peer (lac_casadi.sim.peers).
MODE_KINDS: dict[str, ModeKinds] = {
    "none": ModeKinds(None, None, "horizon"),
    "sequential": ModeKinds(None, "sqp", "sequential"),
    "horizon": ModeKinds("gn", "sqp", "horizon"),
    "rti": ModeKinds("gn-rti", "rti", "horizon"),
    "mink": ModeKinds(None, None, "horizon"),
}
# The generated kind of each planner mode that has one (the table sim and compare read).
GENERATED_KIND: dict[str, str] = {m: k.generated for m, k in MODE_KINDS.items() if k.generated is not None}


def kind_for_mode(mode: str, *, generated: bool) -> str:
    """The solver kind run mode ``mode`` plans with: its generated kind or its in-process one.

    Raises:
        InputError: an unknown mode, or a mode without a solver of that sort.
    """
    if mode not in MODE_KINDS:
        raise InputError(f"unknown run mode {mode!r}; {closest_names(mode, tuple(MODE_KINDS))}")
    kind = MODE_KINDS[mode].generated if generated else MODE_KINDS[mode].in_process
    if kind is None:
        what = "generated" if generated else "in-process"
        raise InputError(f"run mode {mode!r} plans with no {what} solver kind")
    return kind


def _kind(kind: str) -> KindInfo:
    if kind not in SOLVER_KINDS:
        raise InputError(f"unknown solver kind {kind!r}; {closest_names(kind, tuple(SOLVER_KINDS))}")
    return SOLVER_KINDS[kind]


def _folder(
    generated_dir: str | os.PathLike[str] | None, out: str | os.PathLike[str] | None
) -> str | os.PathLike[str] | None:
    """The cache folder from either name of the argument (``out`` is the older one)."""
    if generated_dir is not None and out is not None and Path(generated_dir) != Path(out):
        raise InputError(f"give the cache folder once: generated_dir={generated_dir!r} and out={out!r} differ")
    return generated_dir if generated_dir is not None else out


def make_solver(
    problem: LacProblem,
    kind: str = "sqp",
    formulation: str = "horizon",
    options: SolverOptions | None = None,
    *,
    generated: bool | None = None,
    generated_dir: str | os.PathLike[str] | None = None,
    out: str | os.PathLike[str] | None = None,
    flags: tuple[str, ...] | None = None,
    compiler: str | None = None,
    progress: bool = True,
    log: IO[str] | bool | None = None,
) -> Solver:
    """A :class:`~lac_casadi.nlp.solvers.Solver` of any kind: the one factory.

    Args:
        problem: The problem.
        kind: A solver kind of :data:`SOLVER_KINDS`.
        formulation: ``"horizon"`` or ``"sequential"`` (in-process kinds only).
        options: Solver options (baked into generated code).
        generated: ``True``: generated C (built now, or reused from the cache); ``False``:
            in-process; ``None``: generated exactly for the kinds that only exist generated
            (gn, gn-rti).
        generated_dir: The cache folder; ``None`` is :func:`lac_casadi.paths.cache_dir`.
        out: The older name of ``generated_dir``.
        flags, compiler, progress, log: Of the build (:func:`lac_casadi.codegen.build.generate`).

    Raises:
        InputError: an unknown kind or formulation, or a kind that has no solver of the
            sort asked for (e.g. ``generated=True`` with slsqp, the sequential formulation
            with a generated kind).
        BuildError: the generated solver cannot be built or loaded.
    """
    info = _kind(kind)
    folder = _folder(generated_dir, out)
    use_generated = (not info.in_process) if generated is None else generated
    if formulation not in info.formulations:
        raise InputError(
            f"solver kind {kind!r} solves the {' and '.join(info.formulations)} formulation"
            f"{'s' if len(info.formulations) > 1 else ''}, not {formulation!r}"
        )
    if not use_generated:
        if not info.in_process:
            raise InputError(f"solver kind {kind!r} exists only as generated C; leave generated unset or True")
        return in_process_solver(problem, kind, formulation, options)
    if not info.generated:
        kinds = ", ".join(k.name for k in SOLVER_KINDS.values() if k.generated)
        raise InputError(f"solver kind {kind!r} has no generated solver; the generated kinds are: {kinds}")
    if formulation != "horizon":
        raise InputError("generated solvers cover the horizon formulation only; use formulation='horizon'")
    options = options or SolverOptions()
    if options.deadline is not None and kind not in GN_KINDS:
        raise deadline_refused(f"kind {kind!r}")
    build = generate(problem, kind, options, out=folder, flags=flags, compiler=compiler, progress=progress, log=log)
    backend = open_backend(build, problem, options)
    solver = Solver(problem, kind, "horizon", options, backend=backend, label=f"{kind}-generated")
    solver.build = build
    return solver


def load_solver(
    problem: LacProblem,
    kind: str = "sqp",
    options: SolverOptions | None = None,
    *,
    out: str | os.PathLike[str] | None = None,
    flags: tuple[str, ...] | None = None,
    compiler: str | None = None,
    progress: bool = True,
    log: IO[str] | bool | None = None,
) -> Solver:
    """A generated solver (built now, or reused from the cache): ``make_solver(..., generated=True)``.

    Args:
        problem: The problem.
        kind: A generated kind: ``"gn"``, ``"gn-rti"``, ``"sqp"``, ``"rti"`` or ``"ipopt"``.
        options: Solver options (baked into the generated code).
        out: The cache folder; ``None`` is :func:`lac_casadi.paths.cache_dir`.
        flags, compiler, progress, log: Of the build (:func:`lac_casadi.codegen.build.generate`).
    """
    return make_solver(
        problem,
        kind,
        "horizon",
        options,
        generated=True,
        out=out,
        flags=flags,
        compiler=compiler,
        progress=progress,
        log=log,
    )


def lookup_generated(
    problem: LacProblem,
    kind: str,
    options: SolverOptions | None = None,
    generated_dir: str | os.PathLike[str] | None = None,
) -> bool:
    """Whether a valid generated solver of ``kind`` for ``problem`` is in the cache (nothing is built).

    ``False`` also when no C compiler is found (the cache key names the compiler).

    Raises:
        InputError: an unknown kind, or one that has no generated solver.
    """
    if not _kind(kind).generated:
        raise InputError(f"solver kind {kind!r} has no generated solver")
    return lookup(problem, kind, options or SolverOptions(), out=generated_dir) is not None
