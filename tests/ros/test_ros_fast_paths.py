"""The nodes' fast paths against their slow twins: the numpy CDR codec against Cyclone DDS's own
serializer, the planner's plan encoder against plan_msg (and Cyclone DDS's serializer), the
write of encoded bytes against DataWriter.write, the batched target sampling against one time
at a time (and Pinocchio's SO(3) maps), the batched quaternions against
geometry.matrix_to_quat, and the live loops' target rows written in batches against one row at
a time."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cyclonedds")

import pinocchio as pin  # noqa: E402
from cyclonedds.idl import Endianness  # noqa: E402

from lac_casadi.errors import InputError  # noqa: E402
from lac_casadi.geometry import matrix_to_quat  # noqa: E402
from lac_casadi.ros import messages as M  # noqa: E402
from lac_casadi.ros.cdr import CdrError, CdrReader  # noqa: E402
from lac_casadi.ros.convert import PlanEncoder, plan_msg, quats_of  # noqa: E402
from lac_casadi.ros.dds import Bus, write_cdr  # noqa: E402
from lac_casadi.ros.targets import ArmPath, TargetPaths, exp_so3, log_so3  # noqa: E402

RNG_SEED = 20


def _random_messages(rng: np.random.Generator):
    """One random message of each top-level type: strings of 0-6 characters (non-ASCII too) and
    sequences of 0-4 elements, so that every alignment case occurs."""

    def text():
        return "".join(rng.choice(list("abz_ü7"), int(rng.integers(0, 7))))

    def doubles(n=None):
        return rng.normal(size=int(rng.integers(0, 5)) if n is None else n).tolist()

    def header():
        return M.Header(M.Time(int(rng.integers(-5, 2**31 - 1)), int(rng.integers(0, 10**9))), text())

    def pose():
        return M.PoseStamped(header(), M.Pose(M.Point(*doubles(3)), M.Quaternion(*doubles(4))))

    def point():
        span = M.Duration(int(rng.integers(0, 9)), int(rng.integers(0, 10**9)))
        return M.JointTrajectoryPoint(doubles(), doubles(), doubles(), doubles(), span)

    def status():
        values = [M.KeyValue(text(), text()) for _ in range(int(rng.integers(0, 3)))]
        return M.DiagnosticStatus(int(rng.integers(0, 4)), text(), text(), text(), values)

    def some(make, most=4):
        return [make() for _ in range(int(rng.integers(0, most)))]

    return [
        M.JointState(header(), some(text), doubles(), doubles(), doubles()),
        M.Path(header(), some(pose)),
        pose(),
        M.JointTrajectory(header(), some(text), some(point)),
        M.DiagnosticArray(header(), some(status, 3)),
    ]


def test_the_codec_writes_and_reads_the_bytes_of_cyclone_dds():
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(200):
        for msg in _random_messages(rng):
            fast, reference = msg.serialize(), msg.__idl__.serialize(msg, use_version_2=False)
            assert fast == reference, type(msg).__name__
            assert type(msg).deserialize(fast) == msg.__idl__.deserialize(reference) == msg


def test_buffers_the_codec_does_not_take_go_to_cyclone_dds():
    msg = M.JointState(M.Header(M.Time(3, 4), "w"), ["a", "bc"], [1.5, -2.0], [], [0.25])
    big_endian = msg.__idl__.serialize(msg, endianness=Endianness.Big)
    assert big_endian[:2] == b"\x00\x00"  # CDR_BE: the fast reader refuses it ...
    with pytest.raises(CdrError, match="not CDR_LE"):
        CdrReader(big_endian)
    assert M.JointState.deserialize(big_endian) == msg  # ... and Cyclone DDS decodes it
    data = msg.serialize()
    for cut in (len(data) - 3, 30, 13):
        with pytest.raises(CdrError):
            M.JointState._read(CdrReader(data[:cut]))


def test_the_plan_encoder_writes_the_bytes_of_plan_msg():
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(300):
        # 1-9 names of 0-6 characters (non-ASCII too): every alignment of the first point
        names = ["".join(rng.choice(list("abz_ü7"), int(rng.integers(0, 7)))) for _ in range(int(rng.integers(1, 10)))]
        k = int(rng.integers(2, 13))
        times = np.concatenate([[0.0], np.cumsum(rng.uniform(1e-4, 0.7, k - 1))])
        if rng.random() < 0.3:
            times += int(rng.integers(1, 4))  # whole seconds in time_from_start
        values = rng.normal(scale=2.0, size=(k, len(names)))
        stamp = int(rng.integers(0, 2**31 - 1)) * 1_000_000_000 + int(rng.integers(0, 10**9))
        encoder = PlanEncoder(names, k)
        got = encoder.encode(stamp, times, values)
        msg = plan_msg(names, stamp, times, values)
        assert got == msg.serialize() == msg.__idl__.serialize(msg, use_version_2=False)
        assert encoder.encode(stamp, times, values) == got  # the template is not changed by a call
    decoded = M.JointTrajectory.deserialize(got)
    assert decoded.joint_names == names and len(decoded.points) == k
    np.testing.assert_array_equal(np.array([p.positions for p in decoded.points]), values)


def test_the_plan_encoder_refuses_other_shapes():
    encoder = PlanEncoder(["a", "b"], 3)
    with pytest.raises(InputError, match=r"3 knots of 2 joints got values of shape \(3, 3\)"):
        encoder.encode(0, np.arange(3.0), np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"times of shape \(4,\)"):
        encoder.encode(0, np.arange(4.0), np.zeros((3, 2)))
    with pytest.raises(InputError, match="at least 2 knots"):
        PlanEncoder(["a"], 1)


def test_encoded_bytes_written_arrive_as_the_written_message():
    from ros_helpers import fresh_domain, wait_for

    bus = Bus(fresh_domain())
    try:
        writer = bus.writer("/lac/test_encoded", M.JointTrajectory)
        reader = bus.reader("/lac/test_encoded", M.JointTrajectory, depth=10)
        names, times = ["j1", "j2", "ü3"], np.array([0.0, 0.01, 0.02])
        values = np.arange(9.0).reshape(3, 3) / 7
        msg = plan_msg(names, 1_766_400_000_123_456_789, times, values)
        # a raw write before a matched reader exists would be lost: wait for the match
        assert wait_for(lambda: writer.get_matched_subscriptions(), 10.0)
        write_cdr(writer, PlanEncoder(names, 3).encode(1_766_400_000_123_456_789, times, values))
        writer.write(msg)
        got: list = []
        assert wait_for(lambda: got.extend(Bus.take(reader)) or len(got) >= 2, 10.0)
        assert got == [msg, msg]
    finally:
        bus.close()


def test_batched_so3_maps_match_pinocchio():
    rng = np.random.default_rng(RNG_SEED)
    angles = [0.0, 1e-9, 1e-5, 0.3, 1.5, 3.0, np.pi - 1e-3, np.pi]
    vectors = np.array([a * v / np.linalg.norm(v) for a in angles for v in rng.normal(size=(5, 3))])
    rotations = np.array([pin.exp3(r) for r in vectors])
    np.testing.assert_allclose(exp_so3(vectors), rotations, atol=1e-12)
    logs = log_so3(rotations)
    np.testing.assert_allclose(exp_so3(logs), rotations, atol=1e-9)  # the same rotation back
    reference = np.array([pin.log3(R) for R in rotations])
    below_pi = np.linalg.norm(vectors, axis=1) < np.pi - 1e-6  # at pi, r and -r are the same rotation
    np.testing.assert_allclose(logs[below_pi], reference[below_pi], atol=1e-9)


def test_batched_target_sampling_matches_one_time_at_a_time():
    from lac_casadi.tasks.scenarios import load_scenario

    traj = load_scenario("collision").trajectory
    ts = 0.6 + 0.01 * np.arange(14)  # a stretch where the flanges move and accelerate
    p, R, _ = traj.sample_many(ts)
    stamps = (ts * 1e9).astype(np.int64)
    paths = TargetPaths(["left", "right"])
    for a, arm in enumerate(paths.arms):
        paths.update(arm, ArmPath(stamps, p[:, a], R[:, a]))
    rng = np.random.default_rng(RNG_SEED)
    # Before, inside and after the path, and exactly on its poses.
    times = np.concatenate([stamps[0] + rng.uniform(-0.02, 0.16, 300) * 1e9, stamps]).astype(np.int64)
    many = paths.sample_many(times)
    one = [paths.sample(int(t)) for t in times]
    for j, name in enumerate(("positions", "rotations", "twists", "accelerations")):
        np.testing.assert_allclose(many[j], np.array([o[j] for o in one]), atol=1e-9, err_msg=name)
    assert np.abs(many[3]).max() > 0.1  # the accelerations were exercised [m/s^2, rad/s^2]
    held = times > stamps[-1]
    assert held.any() and not np.abs(many[2][held]).any()  # after the end the target rests


def test_paths_that_share_poses_give_the_same_targets_bit_for_bit_there():
    """The trajectory node's paths one period apart share all but one pose; the planner compares the
    targets it solved ahead with those of the newer path bit for bit, the last pose of the older
    path included (where the batched sampling ends its last segment at s = 1)."""
    from lac_casadi.tasks.scenarios import load_scenario

    traj = load_scenario("collision").trajectory
    period = 10_000_000
    t0 = 600_000_000
    older, newer = ((t0 + period * (k + np.arange(14))).astype(np.int64) for k in (0, 1))
    paths = []
    for stamps in (older, newer):
        p, R, _ = traj.sample_many(stamps * 1e-9)
        paths.append(ArmPath(stamps, p[:, 0], R[:, 0]))
    shared = newer[:-1]  # the older path's poses from its second on, its last included
    for got, want in zip(paths[0].sample_many(shared)[:2], paths[1].sample_many(shared)[:2], strict=True):
        assert np.array_equal(got, want)
    assert np.array_equal(paths[0].sample_many(older[-1:])[1][0], paths[0].rotations[-1])
    # between the poses, where both paths' segment and five-pose slope stencils are the same (two poses
    # in from either path's ends), every output is the same bit for bit: the times enter as whole-ns
    # differences (1.3 ms and 7.9 ms into the segments)
    between = np.concatenate([newer[2:-4] + 1_300_000, newer[2:-4] + 7_900_000])
    for got, want in zip(paths[0].sample_many(between), paths[1].sample_many(between), strict=True):
        assert np.array_equal(got, want)
    one = [paths[1].sample(int(t)) for t in between]
    for j, got in enumerate(paths[0].sample_many(between)):  # the slow twin agrees (its own arithmetic)
        np.testing.assert_allclose(got, np.array([o[j] for o in one]), atol=1e-9)


def test_batched_quaternions_match_matrix_to_quat():
    rng = np.random.default_rng(RNG_SEED)
    vectors = np.array(
        [a * v / np.linalg.norm(v) for a in (0.0, 0.5, 2.0, 3.1, np.pi - 1e-7) for v in rng.normal(size=(8, 3))]
    )
    rotations = np.array([pin.exp3(r) for r in vectors])
    got = quats_of(rotations)
    reference = np.array([matrix_to_quat(R) for R in rotations])
    same = np.minimum(np.abs(got - reference).max(axis=1), np.abs(got + reference).max(axis=1))  # q ~ -q at w = 0
    assert same.max() < 1e-12
    assert np.all(got[:, 0] >= 0)


def test_compiled_loop_rows_written_in_batches_are_packed_poses():
    from lac_casadi.geometry import pack_pose
    from lac_casadi.ros.loop import LiveCompiledLoop

    rng = np.random.default_rng(RNG_SEED)
    steps, n_arms = 12, 2
    p = rng.normal(size=(steps + 1, n_arms, 3))
    R = np.array([[pin.exp3(r) for r in row] for row in rng.normal(size=(steps + 1, n_arms, 3))])
    v, a = rng.normal(size=(2, steps + 1, n_arms, 6))
    # Only the bound arrays: the rows' layout, without building the C loop.
    loop = LiveCompiledLoop.__new__(LiveCompiledLoop)
    loop.poses, loop.twists, loop.accelerations = (
        np.zeros((steps + 1, 12 * n_arms)),
        *np.zeros((2, steps + 1, 6 * n_arms)),
    )
    bound = loop.poses
    loop.set_targets(0, p[:5], R[:5], v[:5], a[:5])
    loop.set_targets(5, p[5:], R[5:], v[5:], a[5:])
    assert loop.poses is bound  # written in place: the C context holds this memory
    for i in range(steps + 1):
        packed = np.concatenate([pack_pose(p[i, k], R[i, k]) for k in range(n_arms)])
        np.testing.assert_allclose(loop.poses[i], packed, atol=0, rtol=0)
        np.testing.assert_array_equal(loop.twists[i], v[i].reshape(-1))
        np.testing.assert_array_equal(loop.accelerations[i], a[i].reshape(-1))
