"""Bad input sent to running nodes across processes: each gets a diagnostic (ERROR or WARN, with
the reason), nothing unsafe is applied, and the node keeps running."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest

pytest.importorskip("cyclonedds")
pytest.importorskip("mcap_ros2")

from ros_helpers import fresh_domain, node_process, wait_for  # noqa: E402

from lac_casadi.ros.convert import ERROR, WARN, joint_state_msg, path_msg, plan_msg  # noqa: E402
from lac_casadi.ros.dds import (  # noqa: E402
    DIAGNOSTICS_TOPIC,
    JOINT_STATES_TOPIC,
    PLAN_TOPIC,
    Bus,
    now_ns,
    target_path_topic,
    time_msg,
)
from lac_casadi.ros.messages import DiagnosticArray, JointState, JointTrajectory, Path  # noqa: E402


class Peer:
    """The test's side of the bus: publishes to a node and collects its diagnostics and joint states."""

    def __init__(self, domain: int) -> None:
        self.bus = Bus(domain)
        self.diag = self.bus.reader(DIAGNOSTICS_TOPIC, DiagnosticArray, depth=500)
        self.states = self.bus.reader(JOINT_STATES_TOPIC, JointState, depth=50)
        self.plans_in = self.bus.reader(PLAN_TOPIC, JointTrajectory, depth=50)
        self.plans = self.bus.writer(PLAN_TOPIC, JointTrajectory)
        self.js = self.bus.writer(JOINT_STATES_TOPIC, JointState)
        self.paths = {a: self.bus.writer(target_path_topic(a), Path) for a in ("left", "right")}
        self.seen: list[tuple[int, str, str]] = []

    def collect(self) -> list[tuple[int, str, str]]:
        for msg in Bus.take(self.diag, 500):
            self.seen += [(int(s.level), s.name, s.message) for s in msg.status]
        return self.seen

    def expect(self, node: str, level: int, text: str, timeout: float = 10.0) -> str:
        def found():
            return next((m for lv, n, m in self.collect() if n == node and lv == level and text in m), None)

        got = wait_for(found, timeout)
        assert got, f"no {level} diagnostic from {node} containing {text!r}; saw {self.seen[-8:]}"
        return got


@pytest.fixture(scope="module")
def sim(robot, tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    domain = fresh_domain()
    peer = Peer(domain)
    args = ["ros", "sim", "--scenario", "collision", "--duration", "8", "--out", str(out), "--domain", str(domain)]
    with node_process(args, domain, stderr=subprocess.PIPE, text=True) as proc:
        assert wait_for(lambda: Bus.take(peer.states), 60), "the sim published no joint states"
        yield peer, proc, out, robot


def _plan(names, values_row, stamp=None, k=11):
    times = 0.01 * np.arange(k)
    return plan_msg(names, now_ns() if stamp is None else stamp, times, np.tile(values_row, (k, 1)))


@pytest.mark.parametrize(
    ("edit", "level", "reason"),
    [
        (lambda m: setattr(m, "joint_names", ["wrist"] + m.joint_names[1:]), ERROR, "unknown joints ['wrist']"),
        (lambda m: m.points[2].positions.__setitem__(0, float("nan")), ERROR, "non-finite value nan"),
        (lambda m: m.points[4].positions.pop(), ERROR, "point 4 has 13 positions"),
        (lambda m: setattr(m.header, "stamp", type(m.header.stamp)(sec=1, nanosec=0)), WARN, "stale stamp"),
        (lambda m: setattr(m.header, "stamp", time_msg(now_ns() + 200_000_000)), WARN, "ms in the future"),
        (lambda m: m.points[3].positions.__setitem__(1, 5.0), ERROR, "left_joint_2 at 5.0000 rad, outside its limits"),
    ],
)
def test_the_sim_refuses_bad_plans(sim, edit, level, reason):
    peer, proc, _, robot = sim
    msg = _plan(list(robot.joint_names), np.zeros(robot.nq))  # within the limits: only the edit is wrong
    edit(msg)
    peer.plans.write(msg)
    peer.expect("lac/sim", level, reason)
    assert proc.poll() is None


def test_the_sim_refuses_bad_paths(sim):
    peer, proc, _, _ = sim
    times = now_ns() + 10_000_000 * np.arange(12)
    p, quats = np.tile([0.5, 0.2, 1.0], (12, 1)), np.tile([1.0, 0.0, 0.0, 0.0], (12, 1))
    peer.paths["left"].write(path_msg(times[:4], p[:4], quats[:4]))
    peer.expect("lac/sim", ERROR, "left target_path rejected: target path too short: 4 poses")
    peer.paths["right"].write(path_msg(times, p, 2 * quats))
    peer.expect("lac/sim", ERROR, "right target_path rejected: target path pose 0: quaternion norm 2.000000")
    assert proc.poll() is None


def test_the_sim_holds_when_the_planner_goes_silent_and_never_applies_nan(sim):
    peer, proc, out, robot = sim
    states = wait_for(lambda: Bus.take(peer.states), 10)
    q_now = np.array(states[-1].position)
    bad = _plan(list(robot.joint_names), np.full(robot.nq, 5.0))  # its own refused plan: this test runs alone too
    bad.points[1].positions[2] = float("nan")
    peer.plans.write(bad)
    peer.expect("lac/sim", ERROR, "non-finite value nan")
    peer.plans.write(_plan(list(robot.joint_names), q_now))  # a good plan, then nothing more
    peer.expect("lac/sim", WARN, "holding q_d")
    assert wait_for(lambda: Bus.take(peer.states), 5), "the sim stopped publishing"
    proc.wait(timeout=60)
    assert proc.returncode == 0
    ros = json.loads((out / "ros.json").read_text())
    assert ros["plans_applied"] >= 1 and ros["plans_rejected"] >= 1 and ros["plan_holds"] >= 1
    log = np.load(out / "log.npz")
    assert np.all(np.isfinite(log["q_d"]))
    # None of the refused plans (5 rad everywhere) reached q_d.
    assert np.all(np.abs(log["q_d"]) < 4.0)


def test_the_sim_checks_every_queued_path_and_interpolates_only_the_newest(robot, monkeypatch):
    """A burst of paths queued while the sim was busy (the launch's start): each is checked, one
    spline per arm is built, from the newest good one."""
    from lac_casadi.ros import sim_node
    from lac_casadi.ros.node import Node

    built: list[int] = []

    class CountingPath(sim_node.ArmPath):
        def __init__(self, times, positions, rotations):
            built.append(int(times[0]))
            super().__init__(times, positions, rotations)

    monkeypatch.setattr(sim_node, "ArmPath", CountingPath)
    domain = fresh_domain()
    peer, node = Peer(domain), Node("sim", domain, quiet=True)
    try:
        sim = sim_node._Sim(sim_node.SimOptions(scenario="collision", duration=1.0, domain=domain, quiet=True), node)
        assert wait_for(lambda: all(w.get_matched_subscriptions() for w in peer.paths.values()), 10)
        base = now_ns()
        p, quats = np.tile([0.5, 0.2, 1.0], (12, 1)), np.tile([1.0, 0.0, 0.0, 0.0], (12, 1))
        for j in range(5):
            for arm in ("left", "right"):
                bad = arm == "left" and j == 4  # the newest left path is bad: the one before it is kept
                # each starting in the past, as the trajectory node's do (a stamp ahead is refused)
                start = base + 10_000_000 * (j - 5)
                peer.paths[arm].write(path_msg(start + 10_000_000 * np.arange(12), p, 2 * quats if bad else quats))
        readers = sim.path_readers.values()
        assert wait_for(lambda: all(len(r.read(N=64)) == 5 for r in readers), 10), "the paths did not all arrive"
        sim.poll(0.0)
        assert sorted(built) == [base - 20_000_000, base - 10_000_000]
        assert (
            sim.paths.paths["left"].t0_ns == base - 20_000_000 and sim.paths.paths["right"].t0_ns == base - 10_000_000
        )
        assert sim.paths_rejected == 1
    finally:
        node.close()
        peer.bus.close()


@pytest.fixture(scope="module")
def planner(robot):
    domain = fresh_domain()
    peer = Peer(domain)
    with node_process(["ros", "planner", "--scenario", "collision", "--domain", str(domain)], domain) as proc:
        # The planner is up once it answers a sample: its first report (the solver it built) comes
        # before its subscriptions exist, and a bad sample sent then would be lost.
        def probe():
            peer.js.write(joint_state_msg(list(robot.joint_names), now_ns(), np.zeros(robot.nq)))
            return any(n == "lac/planner" and "no target path" in m for _, n, m in peer.collect())

        # on a fresh checkout the planner first builds its solver (a compile of up to a minute or more)
        assert wait_for(probe, 300, step=0.2), "the planner never reported"
        yield peer, proc, robot


@pytest.mark.parametrize(
    ("edit", "level", "reason"),
    [
        (lambda m: setattr(m, "name", ["elbow"] + m.name[1:]), ERROR, "missing joints ['left_joint_1']"),
        (lambda m: (m.name.pop(), m.position.pop()), ERROR, "missing joints ['right_joint_7']"),
        (lambda m: (m.name.append("gripper"), m.position.append(0.0)), ERROR, "unknown joints ['gripper']"),
        (lambda m: m.position.__setitem__(3, float("inf")), ERROR, "non-finite value inf at index 3"),
        (lambda m: m.position.pop(), ERROR, "14 names but 13 positions"),
        (lambda m: setattr(m.header, "stamp", type(m.header.stamp)(sec=2, nanosec=0)), WARN, "stale stamp"),
        (lambda m: setattr(m.header, "stamp", time_msg(now_ns() + 300_000_000)), WARN, "ms in the future"),
        (lambda m: setattr(m, "effort", [1.0] * 3), ERROR, "14 names but 3 efforts"),
    ],
)
def test_the_planner_refuses_bad_joint_states(planner, edit, level, reason):
    peer, proc, robot = planner
    msg = joint_state_msg(list(robot.joint_names), now_ns(), np.zeros(robot.nq))
    edit(msg)
    peer.js.write(msg)
    peer.expect("lac/planner", level, reason)
    assert proc.poll() is None


def test_the_planner_refuses_out_of_order_stamps_and_short_paths(planner):
    peer, proc, robot = planner
    names, t = list(robot.joint_names), now_ns()
    peer.js.write(joint_state_msg(names, t, np.zeros(robot.nq)))
    peer.js.write(joint_state_msg(names, t - 5_000_000, np.zeros(robot.nq)))
    peer.expect("lac/planner", WARN, "out-of-order stamp")
    times = now_ns() + 10_000_000 * np.arange(6)
    peer.paths["left"].write(path_msg(times, np.tile([0.5, 0.2, 1.0], (6, 1)), np.tile([1.0, 0, 0, 0], (6, 1))))
    peer.expect("lac/planner", ERROR, "too short: 6 poses, the horizon needs at least 11")
    assert proc.poll() is None


def test_the_planner_still_plans_after_bad_input(planner, robot):
    from lac_casadi.tasks.scenarios import load_scenario

    peer, proc, _ = planner
    sc = load_scenario("collision", robot=robot)
    names = list(robot.joint_names)

    def send_and_look():
        start = now_ns()
        stamps = start + 10_000_000 * np.arange(-1, 14)
        p, R, _ = sc.trajectory.sample_many(np.zeros(len(stamps)))
        from lac_casadi.ros.convert import quats_of

        for a, arm in enumerate(("left", "right")):
            peer.paths[arm].write(path_msg(stamps, p[:, a], quats_of(R[:, a])))
        peer.js.write(joint_state_msg(names, now_ns(), sc.q_init))
        return Bus.take(peer.plans_in)

    plans = wait_for(send_and_look, 30, step=0.05)
    assert plans, f"no plan after good input; diagnostics {peer.seen[-5:]}"
    values = np.array([pt.positions for pt in plans[-1].points])
    assert values.shape == (11, robot.nq) and np.all(np.isfinite(values))
    assert proc.poll() is None


def test_the_planner_plans_from_a_sample_that_arrives_before_its_paths_are_read(planner, robot):
    """The planner reads paths after each solve: a sample that wakes it with fresh paths waiting
    unread (the first sample of a launch) is planned from, not skipped for want of a path."""
    from lac_casadi.ros.convert import quats_of
    from lac_casadi.ros.dds import stamp_ns
    from lac_casadi.tasks.scenarios import load_scenario

    peer, proc, _ = planner
    sc = load_scenario("collision", robot=robot)
    time.sleep(3 / sc.lac_rate)  # past the update period of any sample before: this one is due
    Bus.take(peer.plans_in)
    start = now_ns()
    stamps = start + 10_000_000 * np.arange(-1, 14)
    p, R, _ = sc.trajectory.sample_many(np.zeros(len(stamps)))
    for a, arm in enumerate(("left", "right")):
        peer.paths[arm].write(path_msg(stamps, p[:, a], quats_of(R[:, a])))
    stamp = now_ns()
    peer.js.write(joint_state_msg(list(robot.joint_names), stamp, sc.q_init))  # once: no retry
    got: list = []
    assert wait_for(
        lambda: got.extend(Bus.take(peer.plans_in)) or any(stamp_ns(m.header.stamp) == stamp for m in got), 10
    ), f"no plan from the sample; diagnostics {peer.collect()[-5:]}"
    assert proc.poll() is None
