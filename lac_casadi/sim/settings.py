"""How a run is scheduled: its mode, rates, horizon, solver cache, control loop and injected faults."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..codegen.registry import GENERATED_KIND
from ..errors import InputError
from ..paths import cache_dir

__all__ = ["FAULT_KINDS", "GENERATED_KIND", "LOOPS", "MODES", "FaultInjection", "RunSettings"]

# Run modes: what the loop does (the solver *kind* is how one update is solved; which kind each
# mode plans with is codegen.registry's MODE_KINDS, and GENERATED_KIND its generated column).
MODES = ("none", "sequential", "horizon", "rti", "mink")
# How the 1 kHz control steps run.
LOOPS = ("auto", "compiled", "python")
FAULT_KINDS = ("fail", "nan", "overrun", "mixed")


@dataclass(frozen=True)
class FaultInjection:
    """A test hook: make a fraction of the planner's solves fail, return NaN, or overrun.

    Attributes:
        rate: Fraction of solves hit, in [0, 1].
        kind: ``"fail"`` (flagged not successful), ``"nan"`` (a plan full of NaN
            flagged successful: the loop must catch it), ``"overrun"`` (the
            solve reports a wall time of 10x the budget, or 1 s without one),
            or ``"mixed"`` (each hit picks one of the three).
        seed: Seed of the faults' random draws.
    """

    rate: float = 0.1
    kind: str = "fail"
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.rate, (int, float)) and 0.0 <= self.rate <= 1.0):
            raise InputError(f"FaultInjection.rate = {self.rate!r}; it must be in [0, 1]")
        if self.kind not in FAULT_KINDS:
            raise InputError(f"FaultInjection.kind = {self.kind!r}; use 'fail', 'nan', 'overrun' or 'mixed'")


@dataclass(frozen=True)
class RunSettings:
    """How a run is scheduled.

    Attributes:
        duration: Simulated time [s].
        mode: One of :data:`MODES`.
        lac_rate: Look-ahead updates per second [Hz]; the horizon step is 1 / lac_rate.
        horizon: N.
        realtime: Apply each plan only after its measured solve time.
        budget_ms: A solve slower than this is discarded like a failure [ms]; ``None``: no budget.
        deadline_ms: The generated gn kinds' deadline (``SolverOptions.deadline``) [ms]: a solve
            that would run longer returns its last accepted iterate, which is applied. Modes
            ``horizon`` and ``rti`` only; an in-process fallback solver runs without it (with a
            notice). ``None``: none. A run with a deadline depends on the machine's speed.
        use_generated: Use a generated solver for ``horizon``/``rti`` when one is built.
        build_generated: Build the generated solver when it is not in the cache yet
            (about 25 s; what ``lac-casadi run`` does), instead of falling back.
        generated_dir: Where generated solvers are cached; ``None``: :func:`~lac_casadi.paths.cache_dir`
            (``$LAC_CASADI_CACHE`` or ``generated/``).
        sequential_method: The per-step solver of ``sequential`` (``"slsqp"`` is the method's own).
        distance_every: Control steps between two MuJoCo distance and manipulability samples.
        log_every: Control steps between two rows of the time-series log (the
            metrics still see every step); raise it for long runs.
        faults: Injected solver faults, for testing the fallback (``None``: none).
        loop: How the 1 kHz control steps run: ``"compiled"`` (the generated
            controller and loop of :mod:`lac_casadi.codegen.loop_lib`, one C call per
            stretch between planner events; built on first use like the solver
            when ``build_generated``), ``"python"`` (the reference loop), or
            ``"auto"``: compiled when ``use_generated`` and it is built (or
            ``build_generated``), else Python. Runs with an external force, the
            bar, or a viewer or video hook always use the Python loop. ``RunResult.loop`` says which ran.
        blend_switches: Make q_d's velocity continuous at each plan switch: the new plan's
            start is bent into a cubic Hermite segment from the applied q_d and dq_d
            (:func:`~lac_casadi.sim.plan.blend_switch`); off: the plans are applied as they are.
    """

    duration: float = 5.0
    mode: str = "horizon"
    lac_rate: float = 100.0
    horizon: int = 10
    realtime: bool = False
    budget_ms: float | None = None
    deadline_ms: float | None = None
    use_generated: bool = True
    build_generated: bool = False
    generated_dir: str | None = None
    sequential_method: str = "sqp"
    distance_every: int = 10
    log_every: int = 1
    faults: FaultInjection | None = None
    loop: str = "auto"
    blend_switches: bool = False

    def __post_init__(self) -> None:
        if self.generated_dir is None:  # resolved once, so every later reader sees one folder
            object.__setattr__(self, "generated_dir", str(cache_dir()))
        if self.loop not in LOOPS:
            raise InputError(f"RunSettings.loop = {self.loop!r}; use one of: {', '.join(LOOPS)}")
        if self.mode not in MODES:
            raise InputError(f"unknown mode {self.mode!r}; valid modes are: {', '.join(MODES)}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise InputError(f"RunSettings.duration = {self.duration!r}; it must be > 0 [s]")
        if not (math.isfinite(self.lac_rate) and self.lac_rate > 0):
            raise InputError(f"RunSettings.lac_rate = {self.lac_rate!r}; it must be > 0 [Hz]")
        for name in ("distance_every", "log_every", "horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"RunSettings.{name} = {v!r}; it must be an integer >= 1")
        if self.budget_ms is not None and not (math.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise InputError(f"RunSettings.budget_ms = {self.budget_ms!r}; it must be > 0 [ms] or None")
        if self.deadline_ms is not None:
            if not (math.isfinite(self.deadline_ms) and self.deadline_ms > 0):
                raise InputError(f"RunSettings.deadline_ms = {self.deadline_ms!r}; it must be > 0 [ms] or None")
            if self.mode not in ("horizon", "rti"):
                raise InputError(
                    f"RunSettings.deadline_ms is a setting of the generated gn solvers of modes horizon and rti; "
                    f"mode {self.mode!r} has none (leave it None)"
                )

    def planner_every(self, timestep: float) -> int:
        """Control steps between two look-ahead updates at the simulation step ``timestep`` [s] (at least 1)."""
        return max(1, int(round(1.0 / (self.lac_rate * timestep))))
