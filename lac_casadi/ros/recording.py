"""Runs recorded as MCAP: ROS 2 messages, CDR-encoded, with their ``ros2msg`` schemas.

Each topic is one channel (message encoding ``cdr``) whose schema (encoding ``ros2msg``) is
the message's concatenated ``.msg`` definitions (:func:`~lac_casadi.ros.schemas.schema_text`),
the layout ``ros2 bag``, Foxglove and PlotJuggler read. The payload of each message is its
full CDR buffer with the 4-byte encapsulation header, as on the wire.

:class:`McapRecorder` writes messages as they come (``lac-casadi ros launch --mcap``);
:func:`write_run_mcap` writes a finished ``lac-casadi run`` from its log.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
from cyclonedds.util import duration
from mcap.writer import Writer

from .convert import ERROR, OK, diagnostic_array, joint_state_msg, path_msg, plan_msg, quats_of, status
from .dds import (
    DEFAULT_DEPTH,
    DIAGNOSTICS_TOPIC,
    JOINT_STATES_TOPIC,
    PLAN_TOPIC,
    Bus,
    now_ns,
    stamp_ns,
    target_path_topic,
)
from .messages import MESSAGE_TYPES, DiagnosticArray, JointState, JointTrajectory
from .messages import Path as PathMsg
from .schemas import SCHEMA_ENCODING, schema_text

if TYPE_CHECKING:
    from ..sim.simulate import RunResult
    from ..sim.targets import Trajectory

__all__ = ["BusRecorder", "McapRecorder", "offered_qos_profiles", "write_run_mcap"]

MESSAGE_ENCODING = "cdr"


def offered_qos_profiles(depth: int = DEFAULT_DEPTH) -> str:
    """The ``offered_qos_profiles`` channel metadata that the MCAP ``ros2`` profile asks for: the
    nodes' one QoS offer (:func:`~lac_casadi.ros.dds.ros_qos`), as the YAML list rosbag2 reads,
    with each policy as its rmw enum number (the form rosbag2 reads in a file without a rosbag2
    metadata record, as these are): keep last ``depth`` (history 1), reliable (1), volatile
    (durability 2), automatic liveliness (1), deadline, lifespan and lease unspecified (0 s), so
    that ``ros2 bag play`` offers the QoS the topics had."""
    unspecified = "\n    sec: 0\n    nsec: 0"
    return (
        f"- history: 1\n  depth: {int(depth)}\n  reliability: 1\n  durability: 2\n"
        f"  deadline:{unspecified}\n  lifespan:{unspecified}\n  liveliness: 1\n"
        f"  liveliness_lease_duration:{unspecified}\n  avoid_ros_namespace_conventions: false\n"
    )


class McapRecorder:
    """An MCAP file of ROS 2 messages (profile ``ros2``).

    Args:
        path: The file to write.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="ros2", library="lac_casadi")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self.count = 0

    def _channel(self, topic: str, ros_type: str) -> int:
        if ros_type not in self._schemas:
            self._schemas[ros_type] = self._writer.register_schema(
                name=ros_type, encoding=SCHEMA_ENCODING, data=schema_text(ros_type).encode()
            )
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=self._schemas[ros_type],
                metadata={"offered_qos_profiles": offered_qos_profiles()},
            )  # fmt: skip
        return self._channels[topic]

    def write(self, topic: str, message: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Record ``message`` (one of :data:`~lac_casadi.ros.messages.MESSAGE_TYPES`) on ``topic``."""
        channel = self._channel(topic, MESSAGE_TYPES[type(message)])
        self._sequence += 1
        self._writer.add_message(
            channel_id=channel, log_time=int(log_time_ns), data=message.serialize(),
            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns), sequence=self._sequence,
        )  # fmt: skip
        self.count += 1

    def close(self) -> None:
        """Finish the file (its summary and index)."""
        self._writer.finish()
        self._file.close()


class BusRecorder:
    """Records the topics of a running system to an MCAP file, on a thread of its own.

    Args:
        recorder: Where the messages go.
        arms: The arm names (their target path topics).
        domain: The DDS domain.
    """

    def __init__(self, recorder: McapRecorder, arms: Sequence[str], domain: int | None = None) -> None:
        self.recorder, self.bus = recorder, Bus(domain)
        topics = [(JOINT_STATES_TOPIC, JointState), (PLAN_TOPIC, JointTrajectory), (DIAGNOSTICS_TOPIC, DiagnosticArray)]
        topics += [(target_path_topic(a), PathMsg) for a in arms]
        self.readers = [(t, self.bus.reader(t, m, depth=1000)) for t, m in topics]
        self.waitset = WaitSet(self.bus.participant)
        for _, reader in self.readers:
            self.waitset.attach(ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        """Start recording."""
        self._thread.start()

    def _drain(self) -> None:
        for topic, reader in self.readers:
            for msg in Bus.take(reader, 1000):
                self.recorder.write(topic, msg, now_ns(), stamp_ns(msg.header.stamp))

    def _run(self) -> None:
        while not self._stop.is_set():
            self.waitset.wait(duration(milliseconds=20))
            self._drain()
        self._drain()

    def stop(self) -> None:
        """Stop recording and close the file."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.recorder.close()
        self.bus.close()


def write_run_mcap(
    path: str | Path,
    result: RunResult,
    joint_names: Sequence[str],
    arms: Sequence[str],
    trajectory: Trajectory,
    period_s: float,
    horizon: int,
    start_ns: int | None = None,
) -> int:
    """Write a finished run as MCAP, on the topics the ROS 2 nodes use; returns the messages written.

    ``/joint_states`` carries each log row (q, and the torques as efforts); the target paths are
    the trajectory's poses over the horizon at every update; ``/lac/nullspace_plan`` has every plan
    the run accepted, as solved, stamped with its update's time (``result.plans``: a run simulated
    with ``keep_plans=True``; none without a planner); ``/lac/diagnostics`` has one status per
    discarded solve and the run's metrics at the end.

    Args:
        path: The MCAP file.
        result: The run (:func:`~lac_casadi.sim.simulate.simulate`'s result).
        joint_names: The model's joint names, in joint order.
        arms: The arm names.
        trajectory: The run's flange targets.
        period_s: The update period [s].
        horizon: N.
        start_ns: The run's time 0 [ns since the epoch]; default: now.
    """
    log, rec = result.log, McapRecorder(path)
    t0 = now_ns() if start_ns is None else int(start_ns)
    t, q, tau = (np.asarray(log[k]) for k in ("t", "q", "tau"))
    for k in range(len(t)):
        stamp = t0 + int(round(t[k] * 1e9))
        rec.write(JOINT_STATES_TOPIC, joint_state_msg(joint_names, stamp, q[k], None, tau[k]), stamp)
    end = float(t[-1]) if len(t) else 0.0
    for u in np.arange(0.0, end + 1e-9, period_s):
        stamp = t0 + int(round(u * 1e9))
        knots = u + period_s * np.arange(horizon + 1)
        p, R, _ = trajectory.sample_many(knots)
        for a, arm in enumerate(arms):
            stamps = [t0 + int(round(s * 1e9)) for s in knots]
            rec.write(target_path_topic(arm), path_msg(stamps, p[:, a], quats_of(R[:, a])), stamp)
    for u, plan in result.plans:
        stamp = t0 + int(round(u * 1e9))
        rec.write(PLAN_TOPIC, plan_msg(joint_names, stamp, plan.times - u, plan.values), stamp)
    for t_fail, reason in result.failures:
        stamp = t0 + int(round(t_fail * 1e9))
        rec.write(DIAGNOSTICS_TOPIC, diagnostic_array(stamp, [status(ERROR, "lac/run", reason)]), stamp)
    stamp = t0 + int(round(end * 1e9))
    rec.write(DIAGNOSTICS_TOPIC, diagnostic_array(stamp, [status(OK, "lac/run", "metrics", result.metrics)]), stamp)
    rec.close()
    return rec.count
