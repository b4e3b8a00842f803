"""Every check a received message passes, in-process: malformed input raises BadMessage (ERROR),
late input LateMessage (WARN), each naming what was wrong; and the target paths' interpolation
against the trajectory they were sampled from."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cyclonedds")

from lac_casadi.ros.convert import (  # noqa: E402
    BadMessage,
    LateMessage,
    StampGuard,
    joint_state_msg,
    newest_path,
    path_msg,
    plan_msg,
    read_joint_state,
    read_path,
    read_plan,
)
from lac_casadi.ros.targets import ArmPath  # noqa: E402

NAMES = [f"left_joint_{k}" for k in range(1, 8)] + [f"right_joint_{k}" for k in range(1, 8)]
Q = np.linspace(-0.5, 0.5, 14)


def test_joint_state_is_mapped_by_name_not_position():
    order = np.random.default_rng(3).permutation(14)
    msg = joint_state_msg([NAMES[k] for k in order], 123, Q[order], 2 * Q[order])
    stamp, q, dq = read_joint_state(msg, NAMES)
    assert stamp == 123
    np.testing.assert_array_equal(q, Q)
    np.testing.assert_array_equal(dq, 2 * Q)


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (lambda m: setattr(m, "name", ["elbow"] + m.name[1:]), "missing joints ['left_joint_1']"),
        (lambda m: (m.name.pop(), m.position.pop()), "missing joints ['right_joint_7']"),
        (lambda m: (m.name.append("gripper"), m.position.append(0.0)), "unknown joints ['gripper']"),
        (lambda m: setattr(m, "name", m.name[:13] + ["left_joint_1"]), "repeats joints ['left_joint_1']"),
        (lambda m: m.position.pop(), "14 names but 13 positions"),
        (lambda m: setattr(m, "velocity", [0.0] * 3), "14 names but 3 velocities"),
        (lambda m: m.position.__setitem__(4, float("nan")), "non-finite value nan at index 4 (left_joint_5)"),
        (lambda m: m.velocity.__setitem__(9, float("inf")), "non-finite value inf at index 9 (right_joint_3)"),
        (lambda m: setattr(m, "effort", [0.0] * 3), "14 names but 3 efforts"),
    ],
)
def test_bad_joint_states_are_refused_with_the_reason(edit, reason):
    msg = joint_state_msg(NAMES, 1, Q, Q)
    edit(msg)
    with pytest.raises(BadMessage, match=None) as info:
        read_joint_state(msg, NAMES)
    assert reason in str(info.value)


def test_stamps_must_be_fresh_increasing_and_not_ahead():
    guard = StampGuard("joint_states", max_age_s=0.05)
    now = 10_000_000_000
    guard.check(now - 1_000_000, now)
    with pytest.raises(LateMessage, match="out-of-order"):
        guard.check(now - 2_000_000, now)
    with pytest.raises(LateMessage, match="out-of-order"):
        guard.check(now - 1_000_000, now)  # the same stamp again
    with pytest.raises(LateMessage, match="stale stamp, 60.0 ms old"):
        guard.check(now - 60_000_000, now)
    with pytest.raises(LateMessage, match="in the future"):
        guard.check(now + 2_000_000_000, now)
    guard.check(now, now)  # a good one is still taken after refusals


def test_a_stamp_far_ahead_is_refused_and_blocks_nothing():
    """A stamp 20 ms ahead (a clock offset) is refused, not taken as the one later stamps must follow."""
    guard = StampGuard("joint_states", max_age_s=0.05)
    now = 10_000_000_000
    guard.check(now + 5_000_000, now)  # ahead by less than MAX_AHEAD_S (10 ms): a stamp of this machine
    with pytest.raises(LateMessage, match="20.0 ms in the future"):
        guard.check(now + 25_000_000, now + 5_000_000)
    guard.check(now + 6_000_000, now + 6_000_000)  # the next genuine stamp is taken


def test_effort_is_not_checked_for_nan():
    """Efforts are not used; NaN there (drivers without torque sensing send it) does not refuse the state."""
    msg = joint_state_msg(NAMES, 1, Q, Q, np.full(14, np.nan))
    np.testing.assert_array_equal(read_joint_state(msg, NAMES)[1], Q)


def test_stale_and_out_of_order_paths_are_refused_and_the_newest_good_one_kept():
    times, p, quats = _path()
    now = int(times[0]) + 10_000_000
    guard, refused = StampGuard("left target_path", 0.5), []
    first = newest_path([path_msg(times, p, quats)], 11, guard, now, refused.append)
    assert first is not None and not refused
    older = path_msg(times - 20_000_000, p, quats)  # out of order: before the one taken
    stale = path_msg(times - 2_000_000_000, p, quats)
    assert newest_path([older, stale], 11, guard, now, refused.append) is None
    assert [type(e) for e in refused] == [LateMessage, LateMessage]
    assert "out-of-order stamp" in str(refused[0]) and "stale stamp" in str(refused[1])
    newer = path_msg(times + 10_000_000, p, quats)
    kept = newest_path([newer, older], 11, guard, now + 10_000_000, refused.append)
    assert kept is not None and kept[0][0] == times[0] + 10_000_000


def _path(k: int = 12):
    times = 1_000_000_000 + 10_000_000 * np.arange(k)
    p = np.column_stack([np.linspace(0.5, 0.6, k), np.zeros(k), np.ones(k)])
    quats = np.tile([np.cos(0.2), 0.0, np.sin(0.2), 0.0], (k, 1))
    return times, p, quats


def test_a_good_path_reads_back_with_its_rotations():
    times, p, quats = _path()
    stamps, positions, rotations = read_path(path_msg(times, p, quats), 11)
    np.testing.assert_array_equal(stamps, times)
    np.testing.assert_array_equal(positions, p)
    c, s = np.cos(0.4), np.sin(0.4)  # a rotation of 0.4 rad about y
    np.testing.assert_allclose(rotations[3], [[c, 0, s], [0, 1, 0], [-s, 0, c]], atol=1e-12)


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (lambda t, p, q: (t[:5], p[:5], q[:5]), "too short: 5 poses, the horizon needs at least 11"),
        (lambda t, p, q: (t, p, q * 1.01), "quaternion norm 1.010000, not 1"),
        (lambda t, p, q: (t, np.where(np.arange(12)[:, None] == 2, np.nan, p), q), "non-finite"),
        (lambda t, p, q: (t[::-1].copy(), p, q), "stamps do not increase"),
    ],
)
def test_bad_paths_are_refused_with_the_reason(edit, reason):
    msg = path_msg(*edit(*_path()))
    with pytest.raises(BadMessage) as info:
        read_path(msg, 11)
    assert reason in str(info.value)


def test_a_path_in_another_frame_is_refused():
    times, p, quats = _path()
    with pytest.raises(BadMessage, match="give the poses in 'world'"):
        read_path(path_msg(times, p, quats, frame="base_link"), 11)


def test_plan_round_trip_and_its_refusals():
    times = 0.01 * np.arange(11)
    values = Q[None] + np.outer(times, np.ones(14))
    order = np.arange(14)[::-1]
    msg = plan_msg([NAMES[k] for k in order], 55, times, values[:, order])
    stamp, t, v = read_plan(msg, NAMES)
    assert stamp == 55
    np.testing.assert_allclose(t, times, atol=1e-9)
    np.testing.assert_array_equal(v, values)
    np.testing.assert_allclose(msg.points[0].velocities, np.ones(14))  # the segment's slope [rad/s]

    bad = plan_msg(NAMES, 55, times, values)
    bad.points[3].positions[2] = float("nan")
    with pytest.raises(BadMessage, match="non-finite value nan"):
        read_plan(bad, NAMES)
    bad = plan_msg(NAMES, 55, times, values)
    bad.points[1].positions.pop()
    with pytest.raises(BadMessage, match="point 1 has 13 positions"):
        read_plan(bad, NAMES)
    bad = plan_msg(NAMES[:7] + ["wrist"] + NAMES[8:], 55, times, values)
    with pytest.raises(BadMessage, match=r"missing joints \['right_joint_1'\]; unknown joints \['wrist'\]"):
        read_plan(bad, NAMES)
    bad = plan_msg(NAMES, 55, times[::-1].copy(), values)
    with pytest.raises(BadMessage, match="increasing"):
        read_plan(bad, NAMES)
    lower, upper = np.full(14, -1.0), np.full(14, 1.0)
    assert read_plan(msg, NAMES, lower, upper)[0] == 55  # within the limits
    bad = plan_msg(NAMES, 55, times, values)
    bad.points[6].positions[12] = 1.5  # right_joint_6
    limits = r"point 6: right_joint_6 at 1.5000 rad, outside its limits \[-1.0000, 1.0000\]"
    with pytest.raises(BadMessage, match=limits):
        read_plan(bad, NAMES, lower, upper)


def test_path_interpolation_follows_the_trajectory_it_was_sampled_from():
    from lac_casadi.tasks.scenarios import load_scenario

    traj = load_scenario("collision").trajectory
    ts = np.arange(0.0, 3.0, 0.01)  # the update period of the scenario
    p, R, v = traj.sample_many(ts)
    path = ArmPath((ts * 1e9).astype(np.int64), p[:, 0], R[:, 0])
    worst_p = worst_v = worst_a = top_a = 0.0
    eps = 1e-5  # the reference acceleration: central differences of the trajectory's twist
    for t in np.arange(0.2, 2.8, 0.0007):
        pi, Ri, vi, ai = path.sample(int(round(t * 1e9)))
        pr, Rr, vr = traj.sample(t)
        ar = (traj.sample(t + eps)[2][0] - traj.sample(t - eps)[2][0]) / (2 * eps)
        worst_p = max(worst_p, float(np.linalg.norm(pi - pr[0])))
        worst_v = max(worst_v, float(np.linalg.norm(vi - vr[0])))
        worst_a, top_a = max(worst_a, float(np.linalg.norm(ai - ar))), max(top_a, float(np.linalg.norm(ar)))
        np.testing.assert_allclose(Ri, Rr[0], atol=1e-9)
    # The flange errors of a run are ~2e-5 m: the interpolation must stay well below them,
    # the twist within 1 % of the path's top speed (~0.11 m/s), and the acceleration (the
    # feed-forward) within 2 % of the top acceleration (~0.17 m/s^2; slopes from central
    # differences of three poses were off by 5 %, which moved the flange error by 10 %).
    assert worst_p < 1e-6
    assert worst_v < 1e-3
    assert top_a > 0.1 and worst_a < 0.02 * top_a


def test_slope_weights_differentiate_quartics_exactly():
    from lac_casadi.ros.targets import slope_weights

    rng = np.random.default_rng(7)
    for K in (2, 3, 4, 5, 6, 14):
        ts = np.cumsum(rng.uniform(0.005, 0.02, K))  # uneven spacing
        deg = min(K, 5) - 1
        coef = rng.normal(size=deg + 1)
        lo, w = slope_weights(ts)
        x, dx = np.polyval(coef, ts), np.polyval(np.polyder(coef), ts)
        slopes = np.array([w[j] @ x[lo[j] : lo[j] + w.shape[1]] for j in range(K)])
        np.testing.assert_allclose(slopes, dx, rtol=1e-6, atol=1e-6 * np.abs(dx).max(), err_msg=f"K = {K}")
        assert np.all(lo <= np.arange(K)) and np.all(np.arange(K) < lo + w.shape[1])  # each stencil holds its knot
