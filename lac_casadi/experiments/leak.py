"""The task leak: how much each source adds to the flange error while the planner moves the nullspace.

A dynamically consistent nullspace projection should keep the nullspace motion out of
the flange tracking, so the flange error with the planner (``horizon``, ``rti``) should be
that of the controller alone (``none``). The gap between the two is the *leak* (issue
#17). Each :class:`LeakVariant` changes one source (the controller's gains, the simulated
MuJoCo model through ``simulate(..., scene_edit=...)``, or the planner's settings), and
:func:`leak_rows` runs a scenario under every variant and mode. A source's *share* is the
part of the baseline's leak that switching it removes:

    leak(v)  = e_max(horizon, v) - e_max(none, v)
    share(v) = (leak(baseline) - leak(v)) / leak(baseline)

with e_max the flange position error max over both arms [m] (the same for orientation
[rad]). ``benchmarks/task_leak.py`` writes the table to ``docs/results/leak.md``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ..errors import InputError, closest_names

if TYPE_CHECKING:
    import mujoco

    from ..robots.model import RobotModel

__all__ = [
    "LEAK_MODES",
    "BASELINE_OFF",
    "VARIANTS",
    "LeakRow",
    "LeakVariant",
    "format_leak_table",
    "half_millisecond_step",
    "leak_rows",
    "leak_share",
    "no_actuator_limits",
    "no_joint_damping",
    "no_joint_damping_or_armature",
    "pick_variants",
    "rows_as_dicts",
]

LEAK_MODES = ("none", "horizon", "rti")
# The torque limits of the "no clipping" variant: far above anything the controller asks for.
UNCLIPPED_FACTOR = 1e3  # [-]


def no_joint_damping(m: mujoco.MjModel) -> None:
    """Scene edit: the simulated joints without viscous damping (armature kept)."""
    m.dof_damping[:] = 0.0


def no_joint_damping_or_armature(m: mujoco.MjModel) -> None:
    """Scene edit: the simulated joints without viscous damping and without armature (rotor inertia)."""
    m.dof_damping[:] = 0.0
    m.dof_armature[:] = 0.0


def no_actuator_limits(m: mujoco.MjModel) -> None:
    """Scene edit: every actuator's control and force range, and every joint's actuator force range,
    widened by :data:`UNCLIPPED_FACTOR`, so MuJoCo clips nothing."""
    m.actuator_ctrlrange[:] *= UNCLIPPED_FACTOR
    m.actuator_forcerange[:] *= UNCLIPPED_FACTOR
    m.jnt_actfrcrange[:] *= UNCLIPPED_FACTOR


def half_millisecond_step(m: mujoco.MjModel) -> None:
    """Scene edit: a 0.5 ms simulation (and control) step instead of the MJCF's 1 ms."""
    m.opt.timestep = 0.0005


SceneEditFn = Callable[["mujoco.MjModel"], None]


@dataclass(frozen=True)
class LeakVariant:
    """One change to the baseline run.

    Attributes:
        name: Short label (a table row).
        what: What it changes, in words.
        gains: ``ControllerGains`` fields set on top of the scenario's gains.
        scene_edit: A change to the simulated MuJoCo model (``simulate(..., scene_edit=...)``).
        velocity_fraction: The planner's joint speed limit as a fraction of v_max
            (``ProblemConfig.velocity_fraction``; also the applied q_d's rate limit); ``None``: the default.
        blend_switches: Bend each plan's start to the old q_d and its velocity
            (``RunSettings.blend_switches``): no velocity jump at a plan switch.
        unclipped: The controller's own torque limits widened by :data:`UNCLIPPED_FACTOR` too
            (with :func:`no_actuator_limits`: no torque clipping anywhere).
    """

    name: str
    what: str
    gains: tuple[tuple[str, Any], ...] = ()
    scene_edit: SceneEditFn | None = None
    velocity_fraction: float | None = None
    unclipped: bool = False
    blend_switches: bool = False


# The baseline is the scenario's controller without any of the four decoupling weights (the
# law before them: its projector and gains as bundled); every variant changes that baseline.
BASELINE_OFF = (
    ("feedforward", 0.0),
    ("bias_compensation", 0.0),
    ("damping_compensation", 0.0),
    ("acceleration_feedforward", 0.0),
)
_DECOUPLED = (("bias_compensation", 1.0), ("damping_compensation", 1.0), ("acceleration_feedforward", 1.0))

VARIANTS: tuple[LeakVariant, ...] = (
    LeakVariant("baseline", "the scenario's controller with the four weights at 0"),
    LeakVariant("kinematic projector", "P = I - J^T (J^T)^+ (the method's)", (("projector", "kinematic"),)),
    LeakVariant("dynamic projector", "P = I - J^T Lambda J M^-1", (("projector", "dynamic"),)),
    LeakVariant("bias compensation", "F -= Lambda Jdot dq per arm", (("bias_compensation", 1.0),)),
    LeakVariant("damping compensation", "tau += b dq, b the model's joint damping", (("damping_compensation", 1.0),)),
    LeakVariant("feedforward", "tau_null = K_null (q_d - q) + D_null (dq_d - dq)", (("feedforward", 1.0),)),
    LeakVariant("acceleration feed-forward", "F += Lambda a_d per arm", (("acceleration_feedforward", 1.0),)),
    LeakVariant("bias + damping", "both compensations", (("bias_compensation", 1.0), ("damping_compensation", 1.0))),
    LeakVariant("decoupled (default)", "bias + damping compensation + acceleration feed-forward", _DECOUPLED),
    LeakVariant("decoupled + feedforward", "the default and dq_d feed-forward", (*_DECOUPLED, ("feedforward", 1.0))),
    LeakVariant(
        "decoupled at lambda 0.02",
        "the default with pinv_damping 0.02 (bundled: 0.002)",
        (*_DECOUPLED, ("pinv_damping", 0.02)),
    ),
    LeakVariant(
        "decoupled at lambda 0.005",
        "the default with pinv_damping 0.005 (bundled: 0.002)",
        (*_DECOUPLED, ("pinv_damping", 0.005)),
    ),
    LeakVariant("sim: no damping", "MuJoCo dof_damping = 0 (armature kept)", scene_edit=no_joint_damping),
    LeakVariant(
        "sim: no damping/armature", "MuJoCo dof_damping = dof_armature = 0", scene_edit=no_joint_damping_or_armature
    ),
    LeakVariant(
        "no torque clipping", "actuator and controller limits x 1000", scene_edit=no_actuator_limits, unclipped=True
    ),
    LeakVariant("timestep 0.5 ms", "simulation and control at 2 kHz", scene_edit=half_millisecond_step),
    LeakVariant("slower plan", "planned joint speed <= 0.5 v_max", velocity_fraction=0.5),
    LeakVariant("blended switches", "no q_d velocity jump at a plan switch", blend_switches=True),
)


def pick_variants(names: Sequence[str] | None) -> tuple[LeakVariant, ...]:
    """The variants of :data:`VARIANTS` with these names, in the order given (``None``: all).

    Raises:
        InputError: an unknown name (listing the valid ones).
    """
    if names is None:
        return VARIANTS
    by_name = {v.name: v for v in VARIANTS}
    out = []
    for name in names:
        if name not in by_name:
            raise InputError(f"unknown leak variant '{name}'; " + closest_names(name, list(by_name)))
        out.append(by_name[name])
    return tuple(out)


@dataclass(frozen=True)
class LeakRow:
    """One run of :func:`leak_rows`.

    Attributes:
        scenario, variant, mode: What ran.
        position_max_m: Flange position error max over both arms [m].
        orientation_max_rad: Flange orientation error max [rad].
        min_distance_m: Minimum inter-arm capsule distance [m].
        torque_clip_steps: Control steps with a clipped torque.
        status: ``"ok"``, or why the run stopped early.
        min_mu: The smallest manipulability of either arm over the run [-] (NaN: not measured).
    """

    scenario: str
    variant: str
    mode: str
    position_max_m: float
    orientation_max_rad: float
    min_distance_m: float
    torque_clip_steps: int
    status: str = "ok"
    min_mu: float = float("nan")


def _unclipped(robot: RobotModel) -> RobotModel:
    """A shallow copy of ``robot`` whose controller torque limits are :data:`UNCLIPPED_FACTOR` times wider."""
    wide = copy.copy(robot)
    wide.effort_limit = robot.effort_limit * UNCLIPPED_FACTOR
    return wide


def _run_one(robot: RobotModel, scenario: Any, variant: LeakVariant, mode: str, generated_dir: str | None) -> LeakRow:
    """One closed-loop run of ``scenario`` under ``variant`` in ``mode`` (compiled loop, generated solvers)."""
    from ..nlp import ProblemConfig
    from ..sim.simulate import RunSettings, simulate

    gains = dataclasses.replace(scenario.gains, **{**dict(BASELINE_OFF), **dict(variant.gains)})
    config = None if variant.velocity_fraction is None else ProblemConfig(velocity_fraction=variant.velocity_fraction)
    settings = RunSettings(
        duration=max(scenario.duration, scenario.trajectory.duration + 0.5),
        mode=mode,
        lac_rate=scenario.lac_rate,
        horizon=scenario.horizon,
        use_generated=True,
        build_generated=True,
        generated_dir=generated_dir,
        blend_switches=variant.blend_switches,
    )
    res = simulate(
        _unclipped(robot) if variant.unclipped else robot,
        scenario.trajectory,
        scenario.q_init,
        settings,
        weights=scenario.weights,
        gains=gains,
        problem_config=config,
        attach_bar=scenario.bar,
        scene_edit=variant.scene_edit,
    )
    m = res.metrics
    return LeakRow(
        scenario=scenario.name,
        variant=variant.name,
        mode=mode,
        position_max_m=float(m["position_max_m"]),
        orientation_max_rad=float(m["orientation_max_rad"]),
        min_distance_m=float(m["min_distance_m"]),
        torque_clip_steps=int(m["torque_clip_steps"]),
        status="ok" if res.stopped_early is None else f"stopped: {res.stopped_early}",
        min_mu=float(m["min_mu"]),
    )


def leak_rows(
    scenario: str,
    variants: Sequence[LeakVariant] = VARIANTS,
    modes: Sequence[str] = LEAK_MODES,
    *,
    robot: RobotModel | None = None,
    generated_dir: str | None = None,
    say: Callable[[str], None] | None = print,
) -> list[LeakRow]:
    """Run one scenario under every variant and mode.

    Every run uses the compiled loop and the generated solvers (built on first use into
    ``generated_dir``), the scenario's gains, weights, rate and horizon, with the variant's
    change on top.

    Args:
        scenario: A bundled scenario name or a scenario TOML path.
        variants: The changes to measure (default :data:`VARIANTS`; include ``baseline`` for shares).
        modes: Run modes; ``none`` is the reference of the leak.
        robot: The robot (default: the bundled dual iiwa 14).
        generated_dir: The generated-solver cache (default: :func:`~lac_casadi.paths.cache_dir`).
        say: ``f(line)`` after each run (``None``: silent).

    Returns:
        One :class:`LeakRow` per variant and mode, variant by variant.

    Raises:
        InputError: an unknown mode; SpecError / InputError from loading the scenario.
    """
    from ..robots import load_robot
    from ..sim.simulate import MODES
    from ..tasks.scenarios import load_scenario

    for mode in modes:
        if mode not in MODES:
            raise InputError(f"unknown mode {mode!r}; valid modes are: {', '.join(MODES)}")
    robot = robot or load_robot()
    sc = load_scenario(scenario, robot=robot)
    rows = []
    for variant in variants:
        for mode in modes:
            row = _run_one(robot, sc, variant, mode, generated_dir)
            rows.append(row)
            if say is not None:
                say(
                    f"{sc.name} / {variant.name} / {mode}: position {row.position_max_m * 1e3:.2f} mm, "
                    f"orientation {row.orientation_max_rad * 1e3:.2f} mrad, distance {row.min_distance_m * 1e3:.1f} mm"
                )
    return rows


def _lookup(rows: Sequence[LeakRow]) -> dict[tuple[str, str, str], LeakRow]:
    return {(r.scenario, r.variant, r.mode): r for r in rows}


def leak_share(
    rows: Sequence[LeakRow], scenario: str, variant: str, mode: str = "horizon", key: str = "position_max_m"
) -> float:
    """The part of the baseline's leak (``mode`` over ``none``) that ``variant`` removes; NaN when unknown.

    share = (leak(baseline) - leak(variant)) / leak(baseline), leak(v) = e(mode, v) - e(none, v),
    e the metric ``key``. 1 removes all of it, 0 none, < 0 makes it worse; NaN when a run is
    missing or the baseline has no leak.
    """
    table = _lookup(rows)

    def leak(v: str) -> float:
        a, b = table.get((scenario, v, mode)), table.get((scenario, v, "none"))
        return float("nan") if a is None or b is None else getattr(a, key) - getattr(b, key)

    base = leak("baseline")
    if not math.isfinite(base) or base <= 0:
        return float("nan")
    return (base - leak(variant)) / base


def _fmt(value: float, scale: float, spec: str) -> str:
    return "-" if not math.isfinite(value) else format(value * scale, spec)


def format_leak_table(rows: Sequence[LeakRow]) -> str:
    """The rows as a markdown table: per scenario and variant, the error max of each mode and the share.

    Columns: position max [mm] and orientation max [mrad] per mode, the minimum distance [mm]
    and the smallest manipulability per mode, and the share of the ``horizon`` leak (position,
    orientation) the variant removes.
    """
    modes = list(dict.fromkeys(r.mode for r in rows))
    table = _lookup(rows)
    head = ["scenario", "variant"]
    head += [f"pos {m} [mm]" for m in modes] + [f"ori {m} [mrad]" for m in modes]
    head += [f"dist {m} [mm]" for m in modes] + [f"mu {m}" for m in modes]
    head += ["leak removed, pos", "leak removed, ori"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([" --- "] * 2 + [" ---: "] * (len(head) - 2)) + "|"]
    nan = float("nan")
    for sc, var in dict.fromkeys((r.scenario, r.variant) for r in rows):
        got = [table.get((sc, var, m)) for m in modes]
        cells = [sc, var]
        for key, scale, spec in (
            ("position_max_m", 1e3, ".2f"),
            ("orientation_max_rad", 1e3, ".2f"),
            ("min_distance_m", 1e3, ".1f"),
            ("min_mu", 1.0, ".4f"),
        ):
            cells += [_fmt(getattr(r, key) if r is not None else nan, scale, spec) for r in got]
        for key in ("position_max_m", "orientation_max_rad"):
            share = leak_share(rows, sc, var, "horizon", key) if var != "baseline" else nan
            cells.append("-" if not math.isfinite(share) else f"{100 * share:+.0f} %")
        bad = [r.status for r in got if r is not None and r.status != "ok"]
        if bad:
            cells[1] += f" ({bad[0]})"
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rows_as_dicts(rows: Sequence[LeakRow]) -> list[dict[str, Any]]:
    """The rows as plain dicts (for JSON)."""
    return [dataclasses.asdict(r) for r in rows]
