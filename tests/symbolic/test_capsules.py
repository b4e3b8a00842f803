"""Capsule distances against coal, finite differences, and the collision-pair rule."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import coal_distance

from lac_casadi.symbolic.kinematics import capsule_distance_function

DIST = capsule_distance_function()


def ours(a1, b1, r1, a2, b2, r2):
    return float(DIST(a1, b1, r1, a2, b2, r2))


def _random_capsule(rng, spread=0.3, max_len=0.5):
    c = rng.uniform(-spread, spread, 3)
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    half = rng.uniform(0, max_len / 2)
    return c - half * u, c + half * u, rng.uniform(0.01, 0.15)


def _special_cases():
    x, y, z = np.eye(3)
    cases = {
        "parallel overlapping": (-x, x, 0.1, 0.5 * y - 0.5 * x, 0.5 * y + 2 * x, 0.1),
        "parallel disjoint": (-x, x, 0.1, 0.3 * y + 2 * x, 0.3 * y + 3 * x, 0.05),
        "antiparallel": (-x, x, 0.1, 0.4 * y + 0.5 * x, 0.4 * y - 0.2 * x, 0.2),
        "collinear gap": (-x, x, 0.1, 1.5 * x, 3 * x, 0.1),
        "collinear overlap": (-x, x, 0.1, 0.5 * x, 3 * x, 0.1),
        "crossing": (-x, x, 0.1, -y, y, 0.05),
        "crossing at end": (np.zeros(3), x, 0.1, -y, y, 0.05),
        "touching": (-x, x, 0.1, 0.3 * z - y, 0.3 * z + y, 0.2),
        "touching ends": (-x, x, 0.05, 1.1 * x, 2 * x, 0.05),
        "penetrating": (-x, x, 0.1, 0.15 * z - y, 0.15 * z + y, 0.1),
        "skew apart": (-x, x, 0.1, z - y + 0.3 * x, z + y + 0.1 * x, 0.1),
        "zero length first": (0.2 * z, 0.2 * z, 0.1, -x, x, 0.05),
        "zero length second": (-x, x, 0.05, 0.5 * x + 0.4 * z, 0.5 * x + 0.4 * z, 0.1),
        "both zero length": (np.zeros(3), np.zeros(3), 0.1, 0.3 * y, 0.3 * y, 0.1),
        "zero length beyond end": (-x, x, 0.05, 2 * x + 0.1 * y, 2 * x + 0.1 * y, 0.1),
        "nearly parallel": (-x, x, 0.1, 0.3 * y - x + 1e-7 * z, 0.3 * y + x, 0.1),
    }
    return cases


@pytest.mark.parametrize("name", sorted(_special_cases()))
def test_special_cases_match_coal(name):
    args = _special_cases()[name]
    assert ours(*args) == pytest.approx(coal_distance(*args), abs=1e-8)


def test_special_case_values():
    """Independent of coal: values a reader can check by hand."""
    cases = _special_cases()
    assert ours(*cases["crossing"]) == pytest.approx(-0.15, abs=1e-9)
    assert ours(*cases["touching"]) == pytest.approx(0.0, abs=1e-9)
    assert ours(*cases["touching ends"]) == pytest.approx(0.0, abs=1e-9)
    assert ours(*cases["parallel overlapping"]) == pytest.approx(0.3, abs=1e-12)
    assert ours(*cases["collinear gap"]) == pytest.approx(0.3, abs=1e-12)
    assert ours(*cases["both zero length"]) == pytest.approx(0.1, abs=1e-12)


def test_random_pairs_match_coal(rng):
    worst, n_pen = 0.0, 0
    for _ in range(1000):
        c1, c2 = _random_capsule(rng), _random_capsule(rng)
        d, ref = ours(*c1, *c2), coal_distance(*c1, *c2)
        n_pen += ref < 0
        worst = max(worst, abs(d - ref))
    print(f"capsule distance vs coal: worst error {worst:.2e} over 1000 pairs ({n_pen} penetrating)")
    assert n_pen > 100 and n_pen < 900, "the sample must cover both separated and penetrating pairs"
    assert worst < 1e-8


def test_gradient_matches_finite_differences(rng):
    grad = DIST.jacobian()
    h, worst, used = 1e-6, 0.0, 0
    for _ in range(300):
        c1, c2 = _random_capsule(rng), _random_capsule(rng)
        x = np.concatenate([c1[0], c1[1], [c1[2]], c2[0], c2[1], [c2[2]]])

        def f(v):
            return ours(v[0:3], v[3:6], v[6], v[7:10], v[10:13], v[13])

        if f(x) + x[6] + x[13] < 1e-4:  # segments (nearly) meet: the distance has a kink
            continue
        J = np.concatenate([np.asarray(g).ravel() for g in grad(*c1, *c2, 0)[:6]])
        fd = np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(14)])
        worst = max(worst, np.abs(J - fd).max())
        used += 1
    print(f"capsule distance gradient vs FD: worst {worst:.2e} over {used} pairs")
    assert used > 250
    assert worst < 1e-6


def test_robot_pair_distances_match_coal(robot, sym, rng):
    worst = 0.0
    for _ in range(50):
        q = robot.random_q(rng)
        A, B = (np.asarray(m) for m in sym.capsule_endpoints(q))
        d = np.asarray(sym.capsule_distances(q)).ravel()
        assert d.shape == (len(robot.pairs),)
        for k, pair in enumerate(robot.pairs):
            ci, cj = robot.capsules[pair.first], robot.capsules[pair.second]
            ref = coal_distance(
                A[:, pair.first], B[:, pair.first], ci.radius, A[:, pair.second], B[:, pair.second], cj.radius
            )
            worst = max(worst, abs(d[k] - ref))
    assert worst < 1e-8


def test_robot_pair_distance_gradient_matches_finite_differences(robot, sym, rng):
    J_fun = sym.capsule_distances.jacobian()
    h, worst = 1e-6, 0.0
    for _ in range(10):
        q = robot.random_q(rng, margin=0.1)
        d0 = np.asarray(sym.capsule_distances(q)).ravel()
        J = np.asarray(J_fun(q, 0))
        fd = np.column_stack(
            [
                (np.asarray(sym.capsule_distances(q + h * e)) - np.asarray(sym.capsule_distances(q - h * e))).ravel()
                / (2 * h)
                for e in np.eye(robot.nq)
            ]
        )
        smooth = (
            d0 + np.array([robot.capsules[p.first].radius + robot.capsules[p.second].radius for p in robot.pairs])
            > 1e-4
        )
        worst = max(worst, np.abs(J - fd)[smooth].max())
    assert worst < 1e-6


def test_world_endpoints_follow_the_link(robot, sym, rng):
    q = robot.random_q(rng)
    A, B = (np.asarray(m) for m in sym.capsule_endpoints(q))
    for k, cap in enumerate(robot.capsules):
        p, R = (np.asarray(m) for m in sym.fk(cap.link)(q))
        assert np.allclose(A[:, k], R @ cap.a + p.ravel(), atol=1e-14)
        assert np.allclose(B[:, k], R @ cap.b + p.ravel(), atol=1e-14)


def test_bundled_pair_list(robot):
    """All left x right pairs except the three the fixed/adjacent rule removes."""
    n_left = sum(robot.capsule_arm[k] == 0 for k in range(len(robot.capsules)))
    n_right = len(robot.capsules) - n_left
    assert (n_left, n_right) == (8, 8)
    assert len(robot.pairs) == n_left * n_right - 3 == 61
    assert {(a, b): why for a, b, why in robot.excluded} == {
        ("left_link_0", "right_link_0"): "fixed to each other",
        ("left_link_0", "right_link_1"): "adjacent through right_joint_1",
        ("left_link_1", "right_link_0"): "adjacent through left_joint_1",
    }
    for p in robot.pairs:  # inter-arm only, left first
        assert p.names[0].startswith("left_") and p.names[1].startswith("right_")
    assert ("left_link_1", "right_link_1") in {p.names for p in robot.pairs}


def test_spec_exclusions_are_applied(robot):
    from lac_casadi import RobotModel

    reduced = RobotModel(robot.pin_model, robot.arms, exclude=(("right_link_7", "left_link_7"),))
    assert len(reduced.pairs) == 60
    assert ("left_link_7", "right_link_7", "excluded by the spec") in reduced.excluded


def test_zero_pose_is_collision_free(robot, sym):
    d = np.asarray(sym.capsule_distances(np.zeros(robot.nq))).ravel()
    assert d.min() > 0.1
