"""The task-leak decomposition: variants, shares, the table, the scene edits and one real run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lac_casadi import LacError
from lac_casadi.experiments.leak import (
    UNCLIPPED_FACTOR,
    VARIANTS,
    LeakRow,
    format_leak_table,
    half_millisecond_step,
    leak_rows,
    leak_share,
    no_actuator_limits,
    no_joint_damping,
    no_joint_damping_or_armature,
    pick_variants,
)


def _rows():
    """A synthetic sweep: the baseline leaks 3 mm, a fix removes 2 of them, a bad change adds 1."""
    out = []
    for variant, none, horizon in (("baseline", 1.0, 4.0), ("fix", 1.0, 2.0), ("worse", 0.5, 4.5)):
        for mode, pos in (("none", none), ("horizon", horizon)):
            out.append(LeakRow("collision", variant, mode, pos * 1e-3, 2 * pos * 1e-3, 0.05, 0, min_mu=0.01 * pos))
    return out


def test_share_is_the_part_of_the_baseline_leak_removed():
    rows = _rows()
    assert leak_share(rows, "collision", "fix") == pytest.approx(2.0 / 3.0, rel=1e-12)
    assert leak_share(rows, "collision", "worse") == pytest.approx(-1.0 / 3.0, rel=1e-12)  # leak 4 mm against 3
    assert leak_share(rows, "collision", "baseline") == 0.0
    assert leak_share(rows, "collision", "fix", key="orientation_max_rad") == pytest.approx(2.0 / 3.0, rel=1e-12)
    assert math.isnan(leak_share(rows, "collision", "fix", mode="rti"))  # no rti runs
    assert math.isnan(leak_share(rows, "reach", "fix"))
    no_leak = [LeakRow("s", v, m, 1e-3, 1e-3, 0.1, 0) for v in ("baseline", "fix") for m in ("none", "horizon")]
    assert math.isnan(leak_share(no_leak, "s", "fix"))  # nothing to remove


def test_table_has_one_line_per_variant_with_its_share():
    lines = format_leak_table(_rows()).splitlines()
    assert len(lines) == 2 + 3
    assert lines[0].startswith("| scenario | variant | pos none [mm] | pos horizon [mm] | ori none [mrad]")
    assert "| mu none | mu horizon | leak removed, pos |" in lines[0]
    assert lines[2] == "| collision | baseline | 1.00 | 4.00 | 2.00 | 8.00 | 50.0 | 50.0 | 0.0100 | 0.0400 | - | - |"
    assert lines[3].endswith("| +67 % | +67 % |") and lines[4].endswith("| -33 % | -33 % |")


def test_variants_by_name_and_unknown_names():
    names = [v.name for v in VARIANTS]
    assert names[0] == "baseline" and len(set(names)) == len(names)
    assert not [n for n in names if "," in n]  # task_leak.py --variants takes them comma-separated
    assert [v.name for v in pick_variants(["feedforward", "baseline"])] == ["feedforward", "baseline"]
    with pytest.raises(LacError, match="unknown leak variant 'feedfoward'.*Did you mean 'feedforward'"):
        pick_variants(["feedfoward"])
    # every gains change is a ControllerGains field
    from lac_casadi.control.impedance import ControllerGains

    for v in VARIANTS:
        ControllerGains(**dict(v.gains))


def test_scene_edits_change_the_simulated_model(robot):
    from lac_casadi.sim.simulate import scene_model

    m0 = scene_model(robot)
    assert m0.dof_damping.max() > 0 and m0.dof_armature.max() > 0 and m0.opt.timestep == pytest.approx(1e-3)
    m = scene_model(robot, edit=no_joint_damping)
    assert not m.dof_damping.any() and np.array_equal(m.dof_armature, m0.dof_armature)
    m = scene_model(robot, edit=no_joint_damping_or_armature)
    assert not m.dof_damping.any() and not m.dof_armature.any()
    m = scene_model(robot, edit=no_actuator_limits)
    np.testing.assert_array_equal(m.actuator_ctrlrange, UNCLIPPED_FACTOR * m0.actuator_ctrlrange)
    assert np.abs(m.actuator_ctrlrange).min() >= UNCLIPPED_FACTOR * robot.effort_limit.min() - 1e-9
    assert scene_model(robot, edit=half_millisecond_step).opt.timestep == 0.0005


def test_a_real_run_of_two_variants(robot):
    """collision in mode none: the clipping variant clips nothing (the scenario never reaches the limits),
    so it gives the baseline's figures to the last bit; unknown modes are refused before anything runs."""
    variants = pick_variants(["baseline", "no torque clipping"])
    rows = leak_rows("collision", variants, ("none",), robot=robot, say=None)
    assert [(r.variant, r.mode, r.status) for r in rows] == [
        ("baseline", "none", "ok"),
        ("no torque clipping", "none", "ok"),
    ]
    assert rows[0].torque_clip_steps == rows[1].torque_clip_steps == 0
    assert rows[0].position_max_m == rows[1].position_max_m and 0 < rows[0].position_max_m < 0.01
    assert rows[0].min_distance_m < 0.01  # the controller alone lets the upper arms touch (the scenario's point)
    assert rows[0].min_mu == rows[1].min_mu and 0.01 < rows[0].min_mu < 1.0  # measured, not the NaN default
    with pytest.raises(LacError, match="unknown mode 'fast'"):
        leak_rows("collision", variants, ("fast",), robot=robot, say=None)
