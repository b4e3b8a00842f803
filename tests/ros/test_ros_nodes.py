"""The nodes across processes on loopback: ``ros launch`` of the collision scenario with an
MCAP recording, watched by a separate process that defines the ROS 2 types on its own; and
``run --mcap`` read back with mcap_ros2's decoder."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytest.importorskip("cyclonedds")
pytest.importorskip("mcap_ros2")

from ros_helpers import fresh_domain, node_process  # noqa: E402

from lac_casadi.sim.metrics import MetricsAccumulator  # noqa: E402

# A receiver written from the ROS 2 .msg definitions alone, without lac_casadi.
LISTENER = textwrap.dedent(
    """
    import json, sys, time
    from dataclasses import dataclass, field
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.topic import Topic
    from cyclonedds.sub import DataReader
    from cyclonedds.core import Qos, Policy
    from cyclonedds.util import duration
    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl.annotations import final
    from cyclonedds.idl.types import int32, uint32, float64, sequence

    @dataclass
    @final
    class Stamp(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
        sec: int32 = 0
        nanosec: uint32 = 0

    @dataclass
    @final
    class Span(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
        sec: int32 = 0
        nanosec: uint32 = 0

    @dataclass
    @final
    class Hdr(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
        stamp: Stamp = field(default_factory=Stamp)
        frame_id: str = ""

    @dataclass
    @final
    class Js(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
        header: Hdr = field(default_factory=Hdr)
        name: sequence[str] = field(default_factory=list)
        position: sequence[float64] = field(default_factory=list)
        velocity: sequence[float64] = field(default_factory=list)
        effort: sequence[float64] = field(default_factory=list)

    @dataclass
    @final
    class Pt(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectoryPoint_"):
        positions: sequence[float64] = field(default_factory=list)
        velocities: sequence[float64] = field(default_factory=list)
        accelerations: sequence[float64] = field(default_factory=list)
        effort: sequence[float64] = field(default_factory=list)
        time_from_start: Span = field(default_factory=Span)

    @dataclass
    @final
    class Jt(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectory_"):
        header: Hdr = field(default_factory=Hdr)
        joint_names: sequence[str] = field(default_factory=list)
        points: sequence[Pt] = field(default_factory=list)

    dp = DomainParticipant(int(sys.argv[1]))
    qos = Qos(Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.History.KeepLast(10))
    js = DataReader(dp, Topic(dp, "rt/joint_states", Js, qos=qos), qos=qos)
    jt = DataReader(dp, Topic(dp, "rt/lac/nullspace_plan", Jt, qos=qos), qos=qos)
    got = {"joint_states": [], "plans": []}
    deadline = time.monotonic() + float(sys.argv[3])
    print("listening", flush=True)
    while time.monotonic() < deadline and (len(got["joint_states"]) < 20 or len(got["plans"]) < 5):
        for m in js.take(N=50):
            got["joint_states"].append({"name": list(m.name), "position": list(m.position), "sec": m.header.stamp.sec})
        for m in jt.take(N=50):
            got["plans"].append({"joint_names": list(m.joint_names), "points": [list(p.positions) for p in m.points],
                                 "t": [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in m.points]})
        time.sleep(0.005)
    json.dump(got, open(sys.argv[2], "w"))
    """
)

DURATION = 2.0


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    """One ``ros launch`` of the collision scenario with ``--mcap``, and what the listener saw."""
    out = tmp_path_factory.mktemp("launch")
    domain = fresh_domain()
    script = out / "listener.py"
    script.write_text(LISTENER)
    seen = out / "seen.json"
    listener = subprocess.Popen(
        [sys.executable, str(script), str(domain), str(seen), "600"], stdout=subprocess.PIPE, text=True
    )
    try:
        assert listener.stdout.readline().strip() == "listening"
        args = ["ros", "launch", "--scenario", "collision", "--duration", str(DURATION), "--out", str(out)]
        args += ["--mcap", str(out / "run.mcap"), "--domain", str(domain)]
        with node_process(args, domain, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) as proc:
            text, _ = proc.communicate(timeout=700)
        listener.wait(timeout=30)
    finally:
        if listener.poll() is None:
            listener.kill()
            listener.wait()
    return out, proc.returncode, text, json.loads(seen.read_text()) if seen.exists() else None


def test_launch_exits_0_and_writes_the_run_files(launched):
    out, code, text, _ = launched
    assert code == 0, text
    for name in ("metrics.json", "log.npz", "ros.json", "sim.log", "planner.log", "trajectory.log"):
        assert (out / name).exists(), name


def test_launch_metrics_have_the_keys_of_run(launched, robot):
    out, _, _, _ = launched
    body = json.loads((out / "metrics.json").read_text())
    assert set(body) == {"scenario", "mode", "loop", "metrics"}
    assert body["scenario"] == "collision" and body["mode"] == "horizon"
    assert set(body["metrics"]) == set(MetricsAccumulator(len(robot.arms)).metrics(0.001, 1.0))
    m = body["metrics"]
    assert m["limit_violations"] == 0
    assert np.isfinite(m["min_distance_m"]) and m["min_distance_m"] > 0
    # The flanges track: targets that stopped arriving leave them up to 12 cm behind (the flanges move 12 cm);
    # a CPU-starved sim that pauses (ros.json clock_slips) sees the targets jump by a few mm.
    assert m["position_max_m"] < 0.03
    log = np.load(out / "log.npz")
    assert np.all(np.isfinite(log["q_d"])) and np.all(np.isfinite(log["q"]))
    assert len(log["t"]) == pytest.approx(DURATION / 0.001, abs=2)


def test_launch_streams_plans_and_joint_states(launched):
    out, _, _, _ = launched
    ros = json.loads((out / "ros.json").read_text())
    # a plan that reaches the sim too late is refused (stale): on a loaded runner a few may
    assert ros["plans_applied"] > 0 and ros["paths_rejected"] == 0, ros
    load = {k: ros.get(k) for k in ("plans_rejected", "plans_applied", "clock_slips", "late_steps")}
    assert ros["plans_rejected"] <= 0.05 * ros["plans_applied"], load
    # The sim publishes every second 1 kHz step (500 Hz); the interface promises at least 250 Hz. A paused
    # sim skips whole periods (slip_quantum), so only a pause of half the run would reach that floor.
    assert ros["joint_states_rate_hz"] >= 250, load
    assert np.isfinite(ros["latency_in_sim_ms_median"]) and np.isfinite(ros["latency_from_write_ms_median"])
    # the planner solves ahead by default: its plans reach the sim counted as such (an update it is
    # late for, on a loaded runner, is solved from its sample instead); each count is of solves, whose
    # plans were applied, refused, or not published (a failed solve)
    failed = json.loads((out / "metrics.json").read_text())["metrics"]["failed_solves"]
    solves = ros["plans_applied"] + ros["plans_rejected"] + failed
    assert 0 < ros["plans_solved_ahead"] <= solves and 0 <= ros["solves_ahead_unused"] <= solves, load


def test_launch_breaks_the_latency_down_by_stage(launched, robot):
    from lac_casadi.ros.sim_node import LATENCY_STAGES

    out, _, _, _ = launched
    ros = json.loads((out / "ros.json").read_text())
    stages = ros["latency_breakdown_ms"]
    assert list(stages) == list(LATENCY_STAGES)
    # Every applied plan whose diagnostics arrived has each stage; the diagnostics of the last few may not.
    counts = {row["count"] for row in stages.values()}
    slack = max(5, int(0.1 * ros["plans_applied"]))
    assert len(counts) == 1 and ros["plans_applied"] - slack <= counts.pop() <= ros["plans_applied"], counts
    # Stages after the sample's write take time; only the first may be negative (a state computed
    # ahead of its stamp is written before it).
    assert all(row["median"] >= 0 for name, row in stages.items() if name != "sim_sample")
    assert stages["solve"]["median"] > 0


def test_a_separate_process_with_its_own_types_receives_states_and_plans(launched, robot):
    _, _, _, seen = launched
    assert seen is not None
    assert len(seen["joint_states"]) >= 1 and len(seen["plans"]) >= 1
    js = seen["joint_states"][-1]
    assert js["name"] == list(robot.joint_names)
    assert len(js["position"]) == robot.nq and np.all(np.isfinite(js["position"]))
    assert np.all(np.array(js["position"]) >= robot.lower) and np.all(np.array(js["position"]) <= robot.upper)
    plan = seen["plans"][-1]
    assert plan["joint_names"] == list(robot.joint_names)
    assert len(plan["points"]) == 11  # the start knot and N = 10 planned knots
    assert all(len(p) == robot.nq for p in plan["points"])
    np.testing.assert_allclose(plan["t"], 0.01 * np.arange(11), atol=1e-9)


def _read_mcap(path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        channels = {c.topic: c.message_encoding for c in summary.channels.values()}
        msgs: dict[str, list] = {}
        for _, channel, _, decoded in reader.iter_decoded_messages():
            msgs.setdefault(channel.topic, []).append(decoded)
    return schemas, channels, msgs


def test_launch_mcap_reads_back_with_the_ros2_decoder(launched, robot):
    out, _, _, _ = launched
    schemas, channels, msgs = _read_mcap(out / "run.mcap")
    assert set(schemas.values()) == {"ros2msg"} and set(channels.values()) == {"cdr"}
    assert schemas.keys() >= {"sensor_msgs/msg/JointState", "trajectory_msgs/msg/JointTrajectory", "nav_msgs/msg/Path"}
    js = msgs["/joint_states"]
    assert len(js) > 100 and list(js[-1].name) == list(robot.joint_names)
    assert len(msgs["/lac/nullspace_plan"]) > 0 and len(msgs["/lac/nullspace_plan"][-1].points) == 11
    path = msgs["/lac/left/target_path"][-1]
    assert len(path.poses) >= 11
    o = path.poses[0].pose.orientation
    assert np.hypot(np.hypot(o.w, o.x), np.hypot(o.y, o.z)) == pytest.approx(1.0, abs=1e-9)
    assert any(s.name == "lac/planner" for d in msgs["/lac/diagnostics"] for s in d.status)


def test_run_mcap_reads_back_with_the_ros2_decoder(tmp_path, robot, monkeypatch):
    """``run --mcap``: the log rows as joint states, a target path per update, and each plan the
    run accepted, as solved (not the applied q_d): checked against a second run without the file."""
    from lac_casadi.experiments.run import run_scenario
    from lac_casadi.sim.schedule import PlanSchedule

    file = tmp_path / "run.mcap"
    run = run_scenario("collision", mode="horizon", duration=0.05, out=tmp_path / "a", mcap=file, say=lambda _: None)
    _, channels, msgs = _read_mcap(file)
    assert set(channels.values()) == {"cdr"}
    js = msgs["/joint_states"]
    assert len(js) == len(run.result.log["t"])
    np.testing.assert_array_equal(np.array(js[7].position), run.result.log["q"][7])
    assert list(js[0].name) == list(robot.joint_names)
    assert len(msgs["/lac/right/target_path"]) == 5 == len(run.result.plans)
    assert any(s.message == "metrics" for d in msgs["/lac/diagnostics"] for s in d.status)

    # the plans the schedule accepted, caught at the source in a run without --mcap
    accepted = []
    judge = PlanSchedule._judge

    def spy(self, i, res):
        judge(self, i, res)
        if res.success:
            accepted.append((i * self.dt, np.concatenate([self._history[-1][None], res.q_traj])))

    monkeypatch.setattr(PlanSchedule, "_judge", spy)
    again = run_scenario("collision", mode="horizon", duration=0.05, out=tmp_path / "b", say=lambda _: None)
    assert again.result.plans == [] and len(accepted) == 5
    plans = msgs["/lac/nullspace_plan"]
    assert len(plans) == 5
    for msg, (u, values) in zip(plans, accepted, strict=True):
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        assert len(msg.points) == 11 and list(msg.joint_names) == list(robot.joint_names)
        got = np.array([p.positions for p in msg.points])
        np.testing.assert_allclose(got, values, atol=1e-12)
        ts = [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in msg.points]
        np.testing.assert_allclose(ts, 0.01 * np.arange(11), atol=1e-9)
        assert stamp == pytest.approx(plans[0].header.stamp.sec + 1e-9 * plans[0].header.stamp.nanosec + u, abs=1e-6)


def test_run_mcap_without_a_planner_has_no_plans(tmp_path):
    from lac_casadi.experiments.run import run_scenario

    file = tmp_path / "run.mcap"
    run_scenario("collision", mode="none", duration=0.05, out=tmp_path, mcap=file, say=lambda _: None)
    _, _, msgs = _read_mcap(file)
    assert "/lac/nullspace_plan" not in msgs and len(msgs["/lac/left/target_path"]) == 5


def _launch(out, *extra: str) -> tuple[int, str]:
    domain = fresh_domain()
    args = ["ros", "launch", "--out", str(out), "--domain", str(domain), *extra]
    with node_process(args, domain, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) as proc:
        text, _ = proc.communicate(timeout=700)
    return proc.returncode, text


def test_launch_of_the_bar_scenario_carries_the_bar(tmp_path):
    """As ``run`` does: the sim node simulates the bar (the Python loop) and metrics.json has its force."""
    code, text = _launch(tmp_path, "--scenario", "bar", "--duration", "0.6")
    assert code == 0, text
    body = json.loads((tmp_path / "metrics.json").read_text())
    assert body["loop"] == "python" and body["bar_internal_force_max_n"] > 0, body
    assert "bar_force" in np.load(tmp_path / "log.npz").files


def test_launch_with_a_trajectory_csv_tracks_the_csv(tmp_path, robot):
    """The trajectory node sends the CSV's poses: collision's trajectory raised 3 cm over its first 0.5 s.
    The flanges end at the CSV's poses, 3 cm above the scenario's. The sim's last step tracks the
    CSV at its clock, which a pause (CPU starved, ros.json ``clock_slipped_ms``) moved ahead."""
    from lac_casadi.control.impedance import ImpedanceController
    from lac_casadi.ros.convert import quats_of
    from lac_casadi.tasks.scenarios import load_scenario
    from lac_casadi.tasks.trajectory import CSV_COLUMNS

    sc = load_scenario("collision", robot=robot)
    t = np.arange(0.0, 1.2, 0.02)
    p, R, _ = sc.trajectory.sample_many(t)
    p = p.copy()
    p[:, :, 2] += 0.03 * np.clip(t / 0.5, 0.0, 1.0)[:, None]
    left, right = quats_of(R[:, 0]), quats_of(R[:, 1])
    rows = [[t[k], *p[k, 0], *left[k], *p[k, 1], *right[k]] for k in range(len(t))]
    csv = tmp_path / "raised.csv"
    csv.write_text(",".join(CSV_COLUMNS) + "\n" + "\n".join(",".join(f"{v:.9g}" for v in r) for r in rows) + "\n")
    code, text = _launch(tmp_path, "--scenario", "collision", "--trajectory", str(csv), "--duration", "1.0")
    assert code == 0, text
    q_end = np.load(tmp_path / "log.npz")["q"][-1]
    p_end, _ = ImpedanceController(robot, sc.gains).flange_poses(q_end)
    t_end = 1.0 + json.loads((tmp_path / "ros.json").read_text())["clock_slipped_ms"] / 1e3
    p_scenario, _, _ = sc.trajectory.sample_many(np.array([min(t_end, t[-1])]))  # the CSV holds its last pose
    np.testing.assert_allclose(p_end, p_scenario[0] + [0.0, 0.0, 0.03], atol=3e-3)


def test_the_sims_default_duration_covers_a_long_trajectory_csv(tmp_path, robot):
    """As ``run``: the scenario's duration, at least the trajectory's and 0.5 s."""
    from lac_casadi.ros import sim_node
    from lac_casadi.ros.convert import quats_of
    from lac_casadi.ros.node import Node
    from lac_casadi.tasks.scenarios import load_scenario
    from lac_casadi.tasks.trajectory import CSV_COLUMNS

    sc = load_scenario("collision", robot=robot)
    p, R, _ = sc.trajectory.sample_many(np.array([0.0]))
    q = quats_of(R[0])
    row = [*p[0, 0], *q[0], *p[0, 1], *q[1]]
    csv = tmp_path / "long.csv"
    csv.write_text(",".join(CSV_COLUMNS) + "\n" + "\n".join(",".join(map(str, [t, *row])) for t in (0.0, 6.0)) + "\n")
    node = Node("sim", fresh_domain(), quiet=True)
    try:
        long = sim_node._Sim(sim_node.SimOptions(scenario="collision", trajectory=str(csv), quiet=True), node)
        plain = sim_node._Sim(sim_node.SimOptions(scenario="collision", quiet=True), node)
        assert long.steps == round(6.5 / long.dt) and plain.steps == round(sc.duration / plain.dt)
    finally:
        node.close()


def test_mcap_channels_carry_the_offered_qos_of_the_topics(tmp_path):
    """The ros2 profile's offered_qos_profiles: one offer per channel, the QoS the nodes' writers use,
    in rosbag2's YAML with the rmw enum numbers (keep last 1, reliable 1, volatile 2, automatic 1)."""
    yaml = pytest.importorskip("yaml")
    from cyclonedds.qos import Policy
    from mcap.reader import make_reader

    from lac_casadi.experiments.run import run_scenario
    from lac_casadi.ros.dds import ros_qos

    file = tmp_path / "run.mcap"
    run_scenario("collision", mode="none", duration=0.02, out=tmp_path, mcap=file, say=lambda _: None)
    with open(file, "rb") as f:
        channels = list(make_reader(f).get_summary().channels.values())
    writers = ros_qos()
    assert isinstance(writers[Policy.Reliability], Policy.Reliability.Reliable)
    assert writers[Policy.Durability] == Policy.Durability.Volatile
    assert len(channels) >= 3
    for ch in channels:
        (offer,) = yaml.safe_load(ch.metadata["offered_qos_profiles"])
        assert offer["history"] == 1 and offer["depth"] == writers[Policy.History].depth
        assert (offer["reliability"], offer["durability"], offer["liveliness"]) == (1, 2, 1)
        for key in ("deadline", "lifespan", "liveliness_lease_duration"):
            assert offer[key] == {"sec": 0, "nsec": 0}
        assert offer["avoid_ros_namespace_conventions"] is False
