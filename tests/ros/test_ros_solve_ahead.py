"""The planner node's updates solved ahead of their samples (planner_node's ``solve_ahead``): bit
for bit the plans of a planner that solves each update once its sample is in, and a solve from
the sample wherever the sample's inputs are not the ones solved ahead."""

from __future__ import annotations

import numpy as np
import pytest
from ros_helpers import fresh_domain

pytest.importorskip("cyclonedds")

from lac_casadi.ros import planner_node  # noqa: E402
from lac_casadi.ros.dds import now_ns  # noqa: E402
from lac_casadi.ros.node import Node  # noqa: E402
from lac_casadi.ros.planner_node import PlannerOptions, _Planner  # noqa: E402
from lac_casadi.ros.targets import ArmPath  # noqa: E402
from lac_casadi.tasks.scenarios import load_scenario  # noqa: E402

UPDATES = 12
SHIFT_AT = 7


@pytest.fixture
def planners():
    """Two planner nodes' cores on their own domains: one solving ahead, one on each sample; their reports."""
    made, reports = [], []
    for ahead in (True, False):
        domain = fresh_domain()
        node = Node("planner", domain, quiet=True)
        made.append((node, _Planner(PlannerOptions("collision", domain=domain, quiet=True, solve_ahead=ahead), node)))
        # the reports from here on (not the set-up's, such as a note on building the solver)
        node.report = lambda level, message, values=None, ahead=ahead: reports.append((ahead, level, message))
    yield made[0][1], made[1][1], reports
    for node, _ in made:
        node.close()


def arm_paths(sc, arms, start_ns: int, k: int, shift_m: float = 0.0) -> dict[str, ArmPath]:
    """The paths the trajectory node sends at update k: the poses from one period before to N + 4 after."""
    period_ns = int(round(1e9 / sc.lac_rate))
    stamps = start_ns + (k + np.arange(-1, sc.horizon + 5)) * period_ns
    p, R, _ = sc.trajectory.sample_many((stamps - start_ns) * 1e-9)
    return {arm: ArmPath(stamps, p[:, a] + shift_m, R[:, a]) for a, arm in enumerate(arms)}


def step(
    planners, sc, start: int, k: int, q: np.ndarray, shift_m: float = 0.0, stamp: int | None = None, phase: int = 0
) -> None:
    """Update k of both planners: the path of update k arrives, then the sample (``phase`` ns after the path's
    pose k, or at ``stamp``); then each prepares the next."""
    paths = arm_paths(sc, planners[0].paths.arms, start, k, shift_m)
    for pl in planners:
        for arm in pl.paths.arms:
            pl.paths.update(arm, paths[arm])  # a new path each update, as the trajectory node sends
        pl.update(start + k * pl.period_ns + phase if stamp is None else stamp, q, {})
        pl.prepare()


def test_plans_solved_ahead_are_those_solved_on_the_sample(planners, robot):
    ahead, on_sample, reports = planners
    sc = load_scenario("collision", robot=robot)
    rng = np.random.default_rng(3)
    # stamps ahead of the clock: a solve ahead is made only while its update's stamp is ahead
    start = now_ns() + 30_000_000_000
    # before update SHIFT_AT's sample, a path comes that moves the targets (and they stay moved): the plan
    # solved ahead for that update is not its plan; the next one's is again
    for k in range(UPDATES):
        # a measured q off q_d: the NLP does not read it once warm-started
        q = sc.q_init + (0.0 if k == 0 else 1e-3 * rng.standard_normal(robot.nq))
        solved_before, pending = ahead.solved_ahead, ahead.ahead
        if k == SHIFT_AT:
            # woken with the moved targets before the sample: no second solve ahead (it would not be the
            # solver's next solve after the update before)
            for arm, path in arm_paths(sc, ahead.paths.arms, start, k, 1e-3).items():
                ahead.paths.update(arm, path)
            ahead.prepare()
            assert ahead.ahead is pending
        step((ahead, on_sample), sc, start, k, q, 1e-3 if k >= SHIFT_AT else 0.0)
        assert ahead.warm is not None and on_sample.warm is not None
        if k < SHIFT_AT:
            # the same solves in the same order on both solvers: the same bits
            assert np.array_equal(ahead.warm.q_traj, on_sample.warm.q_traj), f"update {k}"
            assert np.array_equal(ahead.history, on_sample.history)
        else:
            # after an unused solve ahead the solver's carried state differs: the same plans to its tolerance
            np.testing.assert_allclose(ahead.warm.q_traj, on_sample.warm.q_traj, rtol=0, atol=1e-9, err_msg=f"{k}")
            np.testing.assert_allclose(ahead.history, on_sample.history, rtol=0, atol=1e-9)
        # solved ahead from the second update on (the first is a cold start from the sample), except
        # where the targets changed after the solve ahead
        assert ahead.solved_ahead - solved_before == (k not in (0, SHIFT_AT)), f"update {k}"
        # the next update is solved already, with the paths in hand
        assert ahead.ahead is not None and ahead.ahead.stamp == start + (k + 1) * ahead.period_ns
    assert on_sample.solved_ahead == on_sample.ahead_unused == 0
    assert ahead.solved_ahead == UPDATES - 2 and ahead.ahead_unused == 1
    assert ahead.failed == on_sample.failed == 0 and not reports


@pytest.mark.parametrize("phase_ms", [2, 7])
def test_updates_between_the_paths_poses_are_solved_ahead_too(planners, robot, phase_ms):
    """An update grid that falls between the paths' poses (a robot's clock is not the path's): the
    targets of the next path at the update's horizon are those solved ahead, bit for bit."""
    ahead, on_sample, _ = planners
    sc = load_scenario("collision", robot=robot)
    start = now_ns() + 30_000_000_000
    for k in range(6):
        step((ahead, on_sample), sc, start, k, sc.q_init, phase=phase_ms * 1_000_000)
        assert np.array_equal(ahead.warm.q_traj, on_sample.warm.q_traj), f"update {k}"
    assert ahead.solved_ahead == 5 and ahead.ahead_unused == 0


def test_a_path_that_does_not_reach_two_periods_past_the_horizon_is_not_solved_ahead_with(planners, robot):
    """The solve ahead waits for a path reaching AHEAD_PATH_MARGIN periods past its horizon (the slopes
    near a path's end come from one-sided stencils, which the next path replaces)."""
    ahead, _, _ = planners
    sc = load_scenario("collision", robot=robot)
    start, period = now_ns() + 30_000_000_000, ahead.period_ns
    stamps = start + np.arange(-1, sc.horizon + 3) * period  # N + 2 periods: enough to plan from
    p, R, _ = sc.trajectory.sample_many((stamps - start) * 1e-9)
    for a, arm in enumerate(ahead.paths.arms):
        ahead.paths.update(arm, ArmPath(stamps, p[:, a], R[:, a]))
    ahead.update(start, sc.q_init, {})
    ahead.prepare()
    assert ahead.warm is not None and ahead.ahead is None
    step((ahead,), sc, start, 0, sc.q_init, stamp=start + period)  # the path of N + 4 comes: solved ahead
    assert ahead.ahead is not None


def test_a_sample_off_the_grid_is_solved_from_the_sample(planners, robot):
    ahead, on_sample, _ = planners
    sc = load_scenario("collision", robot=robot)
    start = now_ns() + 30_000_000_000
    for k in range(3):
        step((ahead, on_sample), sc, start, k, sc.q_init)
    assert ahead.ahead is not None and ahead.solved_ahead == 2
    # the sample due at update 3 lost; the next, one control step later, is another update
    step((ahead, on_sample), sc, start, 3, sc.q_init, stamp=start + 3 * ahead.period_ns + 1_000_000)
    assert ahead.solved_ahead == 2 and ahead.ahead_unused == 1
    np.testing.assert_allclose(ahead.warm.q_traj, on_sample.warm.q_traj, rtol=0, atol=1e-9)


def test_solves_ahead_that_go_unused_pause_solving_ahead(planners, robot, monkeypatch):
    """Targets that move after every solve ahead: after AHEAD_GIVE_UP unused solves ahead in a row the
    planner solves on each sample for AHEAD_PAUSE updates (with a WARN), then solves ahead again."""
    monkeypatch.setattr(planner_node, "AHEAD_PAUSE", 3)
    ahead, on_sample, reports = planners
    sc = load_scenario("collision", robot=robot)
    start = now_ns() + 30_000_000_000
    give_up = planner_node.AHEAD_GIVE_UP
    for k in range(give_up + 5):
        step((ahead, on_sample), sc, start, k, sc.q_init, 1e-4 * k)  # each path moves the targets
        if k <= give_up:
            assert ahead.ahead_unused == k  # each solve ahead from the second update on
        if k in (give_up, give_up + 1, give_up + 2):
            assert ahead.ahead is None  # paused: the next update is solved on its sample
    assert ahead.ahead is not None  # the pause over: solving ahead again
    assert ahead.solved_ahead == 0 and ahead.ahead_unused == give_up + 1
    warns = [m for who, _, m in reports if who]
    assert len(warns) == 1 and f"the last {give_up} solves ahead went unused" in warns[0], reports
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
            step((pl,), sc, start, k, sc.q_init)
            assert pl.ahead is None and pl.solved_ahead == 0
        assert pl.warm is not None and pl.warm.success
    finally:
        node.close()


def test_the_first_update_waits_for_paths_that_come_just_after_its_sample(planners, robot, monkeypatch):
    """The first sample comes before the first paths (the sim writes it just before time 0, the trajectory
    node its paths at time 0): the first update waits for them, so the update grid starts at that sample."""
    ahead, _, reports = planners
    sc = load_scenario("collision", robot=robot)
    start = now_ns() + 30_000_000_000
    paths, polls = arm_paths(sc, ahead.paths.arms, start, 0), []

    def poll(now: int) -> None:  # the paths arrive on the fifth read, about a millisecond later
        polls.append(now)
        if len(polls) == 5:
            for arm, path in paths.items():
                ahead.paths.update(arm, path)

    ahead.poll_paths = poll
    monkeypatch.setattr(planner_node, "FIRST_PATHS_WAIT", 100.0)  # a loaded machine may take long over 5 reads
    ahead.update(start, sc.q_init, {})
    assert len(polls) == 5 and ahead.solves == 1 and ahead.base_ns == start and not reports
    assert ahead.warm is not None and ahead.grid.next_ns == start + ahead.period_ns


def test_without_paths_the_first_update_waits_at_most_one_period(planners, robot):
    ahead, _, reports = planners
    ahead.poll_paths = lambda now: None
    t0 = now_ns()
    ahead.update(t0, load_scenario("collision", robot=robot).q_init, {})
    waited = now_ns() - t0
    assert ahead.solves == 0 and ahead.warm is None
    assert planner_node.FIRST_PATHS_WAIT * ahead.period_ns <= waited < 50 * ahead.period_ns
    assert [m for _, _, m in reports] == ["no target path reaches the horizon yet; not planning"]


def test_samples_taken_after_the_one_planned_from_wait_for_the_next_update(planners, robot, monkeypatch):
    """The planner node's sample queue: after a long solve the samples up to now are taken at once; it
    plans from the due one, keeps the later ones, plans the next grid time from them, and drops a stale one."""
    from lac_casadi.ros.convert import joint_state_msg

    ahead, _, _ = planners
    names, period = list(robot.joint_names), ahead.period_ns
    t0 = 1_800_000_000_000_000_000
    clock = [t0 + 3 * period]  # the samples below are then of the last 30 ms: fresh (at most 50 ms old)
    monkeypatch.setattr(planner_node, "now_ns", lambda: clock[0])
    inbox = [[joint_state_msg(names, t0 + 2_000_000 * i, np.zeros(robot.nq)) for i in range(14)]]
    monkeypatch.setattr(planner_node.Bus, "take", staticmethod(lambda reader: inbox.pop() if inbox else []))
    ahead.grid.advance(t0)  # an update was made at t0: the next is due at t0 + 10 ms
    got = ahead.next_sample({})
    assert got is not None and got[0] == t0 + period
    assert [s for s, _ in ahead.waiting] == [t0 + 2_000_000 * i for i in range(6, 14)]
    ahead.grid.advance(got[0])
    assert ahead.next_sample({})[0] == t0 + 2 * period  # from the samples left waiting
    assert [s for s, _ in ahead.waiting] == [t0 + 2_000_000 * i for i in range(11, 14)]
    clock[0] = t0 + 2_000_000 * 12 + ahead.js_guard.max_age_ns + 1  # the 22 and 24 ms samples turn stale
    ahead.grid.advance(t0 + 2 * period)
    assert ahead.next_sample({})[0] == t0 + 2_000_000 * 13 and ahead.waiting == []  # none on the grid: the newest


def test_an_update_past_grid_times_without_one_is_reported(planners, robot):
    ahead, _, reports = planners
    sc = load_scenario("collision", robot=robot)
    start = now_ns() + 30_000_000_000
    step((ahead,), sc, start, 0, sc.q_init)
    step((ahead,), sc, start, 3, sc.q_init)  # the samples of 10 and 20 ms never came
    assert [m for _, _, m in reports] == ["2 updates skipped: no fresh sample for them (the planner behind)"]
    assert ahead.grid.next_ns == start + 4 * ahead.period_ns
