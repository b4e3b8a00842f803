"""The planner node's update times (:class:`lac_casadi.ros.planner_node.UpdateGrid`)."""

from __future__ import annotations

import pytest

from lac_casadi.ros.planner_node import UpdateGrid

MS = 1_000_000
PERIOD = 10 * MS


def _updates(stamps: list[int]) -> list[int]:
    """The stamps of the samples a planner taking ``stamps`` in order updates from."""
    grid, made = UpdateGrid(PERIOD), []
    for s in stamps:
        if grid.due(s):
            grid.advance(s)
            made.append(s)
    return made


def test_updates_every_period_from_the_first_sample():
    t0 = 1_700_000_000 * 1_000_000_000 + 3 * MS
    samples = [t0 + 2 * MS * i for i in range(26)]  # 500 Hz for 50 ms
    assert _updates(samples) == [t0 + k * PERIOD for k in range(6)]


def test_a_late_sample_does_not_move_the_grid():
    """The sample due at 10 ms is missed (taken at 12 ms): the next update is still due at 20 ms, not 22 ms."""
    samples = [0, 2 * MS, 4 * MS, 6 * MS, 8 * MS, 12 * MS, 14 * MS, 16 * MS, 18 * MS, 20 * MS, 22 * MS]
    assert _updates(samples) == [0, 12 * MS, 20 * MS]


def test_a_gap_of_several_periods_resumes_on_the_grid():
    """Nothing between 5 and 37 ms: the update from 37 ms stands for 30 ms, the next is at 40 ms."""
    samples = [0, 5 * MS, 37 * MS, 39 * MS, 40 * MS, 41 * MS]
    assert _updates(samples) == [0, 37 * MS, 40 * MS]


@pytest.mark.parametrize("early", [0, 1, PERIOD // 20])
def test_a_sample_just_before_a_grid_time_counts_as_it(early: int):
    grid = UpdateGrid(PERIOD)
    grid.advance(0)
    assert grid.due(PERIOD - early)
    assert not grid.due(PERIOD - PERIOD // 20 - 1)
    grid.advance(PERIOD - early)
    assert grid.next_ns == 2 * PERIOD


def _stamps_with_a_pause(skip_ns: int) -> list[int]:
    """The sim's sample stamps (500 Hz) over 100 ms, its clock moved on by ``skip_ns`` after 30 ms."""
    t0 = 1_700_000_000 * 1_000_000_000
    return [t0 + 2 * MS * i + (skip_ns if i >= 15 else 0) for i in range(50)]


def test_a_paused_sim_keeps_its_stamps_on_the_update_grid():
    """The sim fell 22.6 ms behind and paused: it skips whole publication periods, so the planner
    still finds a sample at every grid time after the pause; skipping the lag itself leaves every
    later update 0.6 ms after its grid time (all of them off the grid)."""
    from lac_casadi.ros.sim_node import slip_quantum

    lag = 22_600_000
    assert slip_quantum(lag, 2 * MS) == 24 * MS and slip_quantum(24 * MS, 2 * MS) == 24 * MS
    for skip, expect_on_grid in ((slip_quantum(lag, 2 * MS), True), (lag, False)):
        made = _updates(_stamps_with_a_pause(skip))
        off = [(s - made[0]) % PERIOD for s in made]
        after = off[4:]  # the updates after the pause
        assert len(made) >= 9 and off[:3] == [0, 0, 0]
        if expect_on_grid:
            assert after == [0] * len(after)
        else:
            assert all(s > 0 for s in after)


def test_a_planner_waking_late_plans_from_the_due_sample_among_those_taken():
    """Samples at 10, 12 and 14 ms taken at once (the planner woke late): the one due at 10 ms is
    planned from, not the newest; with none on the grid, the newest; the first update, the newest."""
    grid = UpdateGrid(PERIOD)
    assert grid.pick([0, 2 * MS]) == 1 and grid.pick([]) is None
    grid.advance(0)
    assert grid.pick([8 * MS, 10 * MS, 12 * MS, 14 * MS]) == 1
    assert grid.pick([10 * MS - PERIOD // 20, 12 * MS]) == 0  # just before the grid time counts as it
    assert grid.pick([11 * MS, 13 * MS]) == 1  # none on the grid: the newest (an update off the grid)
    assert grid.pick([10 * MS, 20 * MS, 22 * MS]) == 0  # more than a period late: the due one first
    # more than CATCH_UP periods behind the newest: the recent grid times (the plans would stay behind)
    assert grid.pick([10 * MS, 20 * MS, 30 * MS, 32 * MS]) == 1
    assert grid.pick([0, 2 * MS]) == 1 and not grid.on_grid(0)  # before the update due: not on the grid


def test_a_planner_more_than_a_period_late_catches_up_on_every_update():
    """A first solve of 25 ms: the samples up to 24 ms wait (the reader's last 10); the planner then plans
    10 ms and 20 ms in turn from the ones left waiting (as the planner node keeps them), and every grid
    time gets its update."""
    grid, made, waiting = UpdateGrid(PERIOD), [], []
    batches = [[0], [2 * MS * i for i in range(3, 13)], [26 * MS], [28 * MS], [30 * MS], [32 * MS]]
    for batch in batches:
        waiting += batch
        while waiting:
            i = grid.pick(waiting)
            stamp, waiting = waiting[i], waiting[i + 1 :]
            if grid.due(stamp):
                grid.advance(stamp)
                made.append(stamp)
    assert made == [0, 10 * MS, 20 * MS, 30 * MS]
