"""The runs of a comparison sweep: scenarios x modes x horizons (x weight ablations), validated up front."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, closest_names
from ..paths import cache_dir
from ..sim.simulate import MODES

__all__ = [
    "ABLATIONS",
    "HORIZONLESS",
    "LAWS",
    "PLANNER_MODES",
    "CompareJob",
    "expand_jobs",
    "parse_horizons",
]

# (label, Weights field switched off); "all" keeps every objective.
ABLATIONS = (
    ("all", None),
    ("no f2 manipulability", "manipulability"),
    ("no f3 joint limits", "joint_limits"),
    ("no f4 collision", "collision"),
    ("no f5 jerk", "jerk"),
)
PLANNER_MODES = ("sequential", "horizon", "rti")  # the modes that solve the look-ahead NLP
# The control laws a sweep can run: the scenario's controller (the default, decoupled law unless
# its [controller] table says otherwise) and the method's own law (ControllerGains.method: the
# kinematic projector, no compensation or feed-forward; the scenario's stiffnesses kept).
LAWS = ("default", "method")
HORIZONLESS = ("none", "mink")


@dataclass(frozen=True)
class CompareJob:
    """One closed-loop run of a sweep (picklable: it travels to the workers)."""

    index: int
    scenario: str
    mode: str
    horizon: int | None  # None for the modes that have no horizon
    ablation: str = "all"
    weights_file: str | None = None
    realtime: bool = False
    duration: float | None = None  # None: the scenario's
    generated_dir: str | None = None  # None: lac_casadi.paths.cache_dir()
    use_generated: bool = True
    robot: str | None = None  # a robot spec path or bundled name; None: the bundled dual iiwa 14
    law: str = "default"  # one of LAWS

    @property
    def label(self) -> str:
        n = "-" if self.horizon is None else str(self.horizon)
        text = f"{self.scenario} / {self.mode} / N={n}" + ("" if self.ablation == "all" else f" / {self.ablation}")
        return text + ("" if self.law == "default" else f" / {self.law} law")


def parse_horizons(text: str) -> list[int]:
    """``"1,5,10"`` -> ``[1, 5, 10]``; each must be an integer >= 1."""
    out = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            value = int(part)
        except ValueError:
            raise InputError(
                f"horizon {part!r} is not an integer; give N as a comma-separated list, e.g. 1,5,10"
            ) from None
        if value < 1:
            raise InputError(f"horizon {value} must be >= 1 (N is the number of look-ahead steps)")
        out.append(value)
    return out


def _horizons(horizons: Iterable[int | float]) -> list[int]:
    """Each horizon as an int >= 1 (a float that is a whole number is accepted)."""
    hs = []
    for h in horizons:
        if isinstance(h, bool) or not isinstance(h, (int, np.integer)):
            if isinstance(h, float) and h.is_integer():
                h = int(h)
            else:
                raise InputError(f"horizon {h!r} is not an integer; N counts look-ahead steps")
        if h < 1:
            raise InputError(f"horizon {h} must be >= 1 (N is the number of look-ahead steps)")
        hs.append(int(h))
    return hs


def _check_names(scenarios: list[str], modes: list[str]) -> None:
    """Every scenario is bundled or an existing .toml file; every mode is one of :data:`MODES`."""
    from ..tasks.scenarios import list_scenarios

    valid = list_scenarios()
    if not scenarios or not modes:
        raise InputError("give at least one scenario and one mode")
    for s in scenarios:
        if not s.endswith(".toml") and s not in valid:
            raise InputError(f"unknown scenario {s!r}; " + closest_names(s, valid) + " Or give a scenario .toml path")
        if s.endswith(".toml") and not Path(s).is_file():
            raise InputError(f"scenario file not found: {s}")
    for m in modes:
        if m not in MODES:
            raise InputError(f"unknown mode {m!r}; valid modes are: {', '.join(MODES)}")


def _robot_reference(robot: str | None) -> str | None:
    """The robot as the workers will load it: an absolute path for a file, a bundled name as given.

    Loaded once here, so that a bad spec fails before the sweep.
    """
    if robot is None:
        return None
    from ..robots import load_robot

    load_robot(robot)
    return str(Path(robot).resolve()) if Path(robot).is_file() else robot


def expand_jobs(
    scenarios: Iterable[str],
    modes: Iterable[str],
    horizons: Iterable[int | float],
    *,
    ablate: bool = False,
    weights_file: str | None = None,
    realtime: bool = False,
    duration: float | None = None,
    generated_dir: str | Path | None = None,
    use_generated: bool = True,
    robot: str | None = None,
    laws: Iterable[str] = ("default",),
) -> list[CompareJob]:
    """Every run of the sweep, validated.

    Args:
        scenarios: Bundled scenario names or scenario .toml paths.
        modes: Run modes (:data:`~lac_casadi.sim.simulate.MODES`).
        horizons: N values of the planner modes (``none`` and ``mink`` have none).
        ablate: Also run each planner mode with each objective of :data:`ABLATIONS` off in turn.
        weights_file: TOML with a ``[weights]`` table overriding the scenarios' weights.
        realtime: Apply each plan only after its measured solve time.
        duration: Simulated time per run [s] (``None``: the scenario's).
        generated_dir: Cache folder of generated solvers (default: :func:`~lac_casadi.paths.cache_dir`).
        use_generated: Use the generated solvers (else the in-process ones).
        robot: A robot spec path or bundled name (``None``: the bundled dual iiwa 14).
        laws: The control laws to run each combination under (of :data:`LAWS`).

    Raises:
        InputError: an unknown scenario, mode or law (listing the valid ones), a bad horizon or duration.
        SpecError: a weights file or robot spec that does not load.
    """
    from ..tasks.scenarios import load_weights

    scenarios, modes = list(scenarios), list(modes)
    _check_names(scenarios, modes)
    hs = _horizons(horizons)
    if any(m in PLANNER_MODES for m in modes) and not hs:
        raise InputError("give at least one horizon for the planner modes")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise InputError(f"duration = {duration!r}; it must be > 0 [s]")
    if weights_file is not None:
        load_weights(weights_file)  # fail before the sweep, not in every worker
        weights_file = str(Path(weights_file).resolve())
    gen = str(cache_dir(generated_dir).resolve())  # the workers may start in another folder
    robot = _robot_reference(robot)
    laws = list(laws)
    for law in laws:
        if law not in LAWS:
            raise InputError(f"unknown control law {law!r}; " + closest_names(law, LAWS))
    ablations = ABLATIONS if ablate else ABLATIONS[:1]
    jobs: list[CompareJob] = []
    for s in scenarios:
        for law in laws:
            for m in modes:
                for h in [None] if m in HORIZONLESS else hs:
                    for label, _ in ablations if m in PLANNER_MODES else ABLATIONS[:1]:
                        jobs.append(
                            CompareJob(
                                len(jobs), s, m, h, label, weights_file, realtime, duration, gen, use_generated,
                                robot, law,
                            )
                        )  # fmt: skip
    return jobs
