"""The planner node's updates solved ahead of their samples (planner_node's ``solve_ahead``): bit
for bit the plans of a planner that solves each update once its sample is in, and a solve from
the sample wherever the sample's inputs are not the ones solved ahead."""

from __future__ import annotations

import numpy as np
import pytest
from ros_helpers import fresh_domain

pytest.importorskip("cyclonedds")

from lac_casadi.ros.dds import now_ns  # noqa: E402
from lac_casadi.ros.node import Node  # noqa: E402
from lac_casadi.ros.planner_node import PlannerOptions, _Planner  # noqa: E402
from lac_casadi.ros.targets import ArmPath  # noqa: E402
from lac_casadi.tasks.scenarios import load_scenario  # noqa: E402

UPDATES = 12
SHIFT_AT = 7


@pytest.fixture(scope="module")
def planners(robot):
    """Two planner nodes' cores on their own domains: one solving ahead, one on each sample."""
    made = []
    for ahead in (True, False):
        domain = fresh_domain()
        node = Node("planner", domain, quiet=True)
        made.append((node, _Planner(PlannerOptions("collision", domain=domain, quiet=True, solve_ahead=ahead), node)))
    yield made[0][1], made[1][1]
    for node, _ in made:
        node.close()


def arm_paths(sc, arms, start_ns: int, k: int, shift_m: float = 0.0) -> dict[str, ArmPath]:
    """The paths the trajectory node sends at update k: the poses from one period before to N + 2 after."""
    period_ns = int(round(1e9 / sc.lac_rate))
    stamps = start_ns + (k + np.arange(-1, sc.horizon + 3)) * period_ns
    p, R, _ = sc.trajectory.sample_many((stamps - start_ns) * 1e-9)
    return {arm: ArmPath(stamps, p[:, a] + shift_m, R[:, a]) for a, arm in enumerate(arms)}


def test_plans_solved_ahead_are_those_solved_on_the_sample(planners, robot):
    ahead, on_sample = planners
    sc = load_scenario("collision", robot=robot)
    rng = np.random.default_rng(3)
    # stamps ahead of the clock: a solve ahead is made only while its update's stamp is ahead
    start, arms = now_ns() + 30_000_000_000, ahead.paths.arms
    # before update SHIFT_AT's sample, a path comes that moves the targets (and they stay moved): the plan
    # solved ahead for that update is not its plan; the next one's is again
    for k in range(UPDATES):
        stamp = start + k * ahead.period_ns
        # a measured q off q_d: the NLP does not read it once warm-started
        q = sc.q_init + (0.0 if k == 0 else 1e-3 * rng.standard_normal(robot.nq))
        paths = arm_paths(sc, arms, start, k, 1e-3 if k >= SHIFT_AT else 0.0)
        solved_before = ahead.solved_ahead
        for pl in (ahead, on_sample):
            for arm in arms:
                pl.paths.update(arm, paths[arm])  # a new path each update, as the trajectory node sends
            if pl is ahead and k == SHIFT_AT:
                # woken with the moved targets before the sample: no second solve ahead (it would not
                # be the solver's next solve after the update before)
                pending = ahead.ahead
                ahead.prepare()
                assert ahead.ahead is pending
            pl.update(stamp, q, {})
            pl.prepare()
        assert ahead.warm is not None and on_sample.warm is not None
        if k < SHIFT_AT:
            # the same solves in the same order on both solvers: the same bits
            assert np.array_equal(ahead.warm.q_traj, on_sample.warm.q_traj), f"update {k}"
            assert np.array_equal(ahead.history, on_sample.history)
        else:
            # after an unused solve ahead the solver's carried state differs: the same plans to rounding
            np.testing.assert_allclose(ahead.warm.q_traj, on_sample.warm.q_traj, rtol=0, atol=1e-9, err_msg=f"{k}")
            np.testing.assert_allclose(ahead.history, on_sample.history, rtol=0, atol=1e-9)
        # solved ahead from the second update on (the first is a cold start from the sample), except
        # where the targets changed after the solve ahead
        assert ahead.solved_ahead - solved_before == (k not in (0, SHIFT_AT)), f"update {k}"
        # the next update is solved already, with the paths in hand
        assert ahead.ahead is not None and ahead.ahead.stamp == stamp + ahead.period_ns
    assert on_sample.solved_ahead == 0 and on_sample.ahead is None
    assert ahead.solved_ahead == UPDATES - 2
    assert ahead.failed == on_sample.failed == 0


def test_a_sample_off_the_grid_is_solved_from_the_sample(planners, robot):
    ahead, on_sample = planners
    sc = load_scenario("collision", robot=robot)
    pending = ahead.ahead
    assert pending is not None
    late = pending.stamp + 1_000_000  # one control step after the grid time: another update
    paths = arm_paths(sc, ahead.paths.arms, pending.stamp - UPDATES * ahead.period_ns, UPDATES)
    before = ahead.solved_ahead
    for pl in (ahead, on_sample):
        for arm in pl.paths.arms:
            pl.paths.update(arm, paths[arm])
        pl.update(late, sc.q_init, {})
    assert ahead.solved_ahead == before
    np.testing.assert_allclose(ahead.warm.q_traj, on_sample.warm.q_traj, rtol=0, atol=1e-9)


def test_an_update_the_planner_is_late_for_is_not_solved_ahead(robot):
    """Stamps behind the clock (a planner behind, after a long solve): the next update waits for its
    sample, as without solving ahead, rather than making the planner later still."""
    sc = load_scenario("collision", robot=robot)
    domain = fresh_domain()
    node = Node("planner", domain, quiet=True)
    try:
        pl = _Planner(PlannerOptions("collision", domain=domain, quiet=True), node)
        start = now_ns() - 1_000_000_000
        for k in range(3):
            for arm, path in arm_paths(sc, pl.paths.arms, start, k).items():
                pl.paths.update(arm, path)
            pl.update(start + k * pl.period_ns, sc.q_init, {})
            pl.prepare()
            assert pl.ahead is None and pl.solved_ahead == 0
        assert pl.warm is not None and pl.warm.success
    finally:
        node.close()
