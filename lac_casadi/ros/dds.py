"""The DDS side of the ROS 2 interface: the domain, QoS, topic names, stamps and one participant.

ROS 2 maps a ROS topic ``/name`` to the DDS topic ``rt/name``, takes the domain from
``ROS_DOMAIN_ID`` (default 0), and by default publishes and subscribes *reliable*, *volatile*,
*keep last 10*. The nodes use exactly that, so a ROS 2 node on rmw_cyclonedds or rmw_fastrtps
matches them.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

from cyclonedds._clayer import ddspy_write
from cyclonedds.core import DDSException, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from ..errors import InputError
from .messages import Duration, Time

__all__ = [
    "DIAGNOSTICS_TOPIC",
    "JOINT_STATES_TOPIC",
    "PLAN_TOPIC",
    "Bus",
    "dds_topic",
    "domain_id",
    "duration_msg",
    "duration_seconds",
    "now_ns",
    "ros_qos",
    "stamp_ns",
    "target_path_topic",
    "time_msg",
    "write_cdr",
]

JOINT_STATES_TOPIC = "/joint_states"
PLAN_TOPIC = "/lac/nullspace_plan"
DIAGNOSTICS_TOPIC = "/lac/diagnostics"
# ROS 2's default history depth (rmw_qos_profile_default).
DEFAULT_DEPTH = 10
# DDS domain ids a participant can use with the default port mapping.
MAX_DOMAIN_ID = 232


def target_path_topic(arm: str) -> str:
    """The ROS topic of one arm's target path, ``/lac/<arm>/target_path``."""
    return f"/lac/{arm}/target_path"


def dds_topic(ros_topic: str) -> str:
    """The DDS topic name ROS 2 uses for ``ros_topic``: ``rt/`` and the name without its leading slash."""
    return "rt/" + ros_topic.lstrip("/")


def domain_id(value: str | int | None = None) -> int:
    """The DDS domain: ``value``, else ``$ROS_DOMAIN_ID``, else 0.

    Raises:
        InputError: Not an integer in 0 .. 232.
    """
    raw = os.environ.get("ROS_DOMAIN_ID", "0") if value is None else value
    try:
        out = int(str(raw).strip() or "0")
    except ValueError:
        raise InputError(f"ROS_DOMAIN_ID = {raw!r}; it must be an integer in 0 .. {MAX_DOMAIN_ID}") from None
    if not 0 <= out <= MAX_DOMAIN_ID:
        raise InputError(f"ROS_DOMAIN_ID = {out}; it must be in 0 .. {MAX_DOMAIN_ID}")
    return out


def ros_qos(depth: int = DEFAULT_DEPTH) -> Qos:
    """ROS 2's default QoS: reliable, volatile, keep last ``depth``, plain CDR (XCDR1)."""
    return Qos(
        Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
        Policy.Durability.Volatile,
        Policy.History.KeepLast(depth),
        Policy.DataRepresentation(use_cdrv0_representation=True),
    )


def now_ns() -> int:
    """The wall clock [ns since the epoch]: the clock every node stamps with."""
    return time.time_ns()


def time_msg(t_ns: int) -> Time:
    """A builtin_interfaces/Time of ``t_ns`` [ns since the epoch]."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def stamp_ns(stamp: Time) -> int:
    """``stamp`` in ns since the epoch."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def duration_msg(seconds: float) -> Duration:
    """A builtin_interfaces/Duration of ``seconds`` (>= 0, finite)."""
    sec, nanosec = divmod(int(round(seconds * 1e9)), 1_000_000_000)
    return Duration(sec=sec, nanosec=nanosec)


def duration_seconds(d: Duration) -> float:
    """``d`` in seconds (NaN when its nanoseconds are out of range)."""
    if not 0 <= int(d.nanosec) < 1_000_000_000:
        return math.nan
    return int(d.sec) + int(d.nanosec) * 1e-9


def write_cdr(writer: DataWriter, data: bytes) -> None:
    """Publish one sample on ``writer`` that is already encoded: ``data`` is its CDR with the
    encapsulation header (as ``msg.serialize()`` returns it, or a
    :class:`~lac_casadi.ros.convert.PlanEncoder`).

    This is what :meth:`DataWriter.write` does after it has serialized its sample: the bytes padded
    to a multiple of 4 and handed to Cyclone DDS's C write. A reader gets the sample
    ``writer.write(msg)`` would give it (tested against it).

    Raises:
        DDSException: The write failed.
    """
    ret = ddspy_write(writer._ref, data.ljust((len(data) + 3) & ~3, b"\0"))
    if ret < 0:
        raise DDSException(ret, f"Occurred while writing encoded sample in {writer!r}")


class Bus:
    """One DDS participant on the ROS 2 domain, with the node's writers and readers.

    Args:
        domain: The domain id (default: :func:`domain_id`).
    """

    def __init__(self, domain: int | None = None) -> None:
        self.domain = domain_id(domain)
        self.participant = DomainParticipant(self.domain)
        self._topics: dict[str, Topic] = {}

    def _topic(self, ros_topic: str, message_type: type) -> Topic:
        if ros_topic not in self._topics:
            self._topics[ros_topic] = Topic(self.participant, dds_topic(ros_topic), message_type, qos=ros_qos())
        return self._topics[ros_topic]

    def writer(self, ros_topic: str, message_type: type) -> DataWriter:
        """A writer of ``message_type`` on ``ros_topic`` with :func:`ros_qos`."""
        return DataWriter(self.participant, self._topic(ros_topic, message_type), qos=ros_qos())

    def reader(self, ros_topic: str, message_type: type, depth: int = DEFAULT_DEPTH) -> DataReader:
        """A reader of ``message_type`` on ``ros_topic`` with :func:`ros_qos` (history ``depth``)."""
        return DataReader(self.participant, self._topic(ros_topic, message_type), qos=ros_qos(depth))

    @staticmethod
    def take(reader: DataReader, n: int = 64) -> list[Any]:
        """The samples waiting in ``reader`` (at most ``n``), oldest first, without blocking."""
        return [s for s in reader.take(N=n) if isinstance(s, reader.topic.data_type)]

    def close(self) -> None:
        """Delete the participant and everything it made."""
        self._topics.clear()
        self.participant = None  # type: ignore[assignment]
