"""The ROS 2 messages the nodes speak, as Cyclone DDS types with the ROS 2 wire layout.

Each class mirrors one ROS 2 ``.msg`` definition field by field, in the definition's order
(builtin_interfaces, std_msgs, sensor_msgs, geometry_msgs, nav_msgs, trajectory_msgs and
diagnostic_msgs of ROS 2's common_interfaces and rcl_interfaces), under the DDS type name
``<pkg>::msg::dds_::<Type>_`` that ROS 2's rmw layers register. Every type is *final*: ROS 2
exchanges these types as plain (XCDR1) CDR, which a final struct is encoded as.

ROS 2 ``byte`` is an IDL ``octet`` (one unsigned byte), ``float64`` a ``double``, ``string`` an
unbounded string and ``T[]`` an unbounded sequence.

Each struct also writes and reads itself (``_write`` / ``_read``) with the numpy codec of
:mod:`~lac_casadi.ros.cdr`, field by field in the same order, and the top-level messages
serialize and deserialize with it (:func:`fast_serialize`, :func:`fast_deserialize`). The
bytes are those of Cyclone DDS's own serializer, which stays their slow twin
(``Type.__idl__``) and decodes what the codec does not take. Decoded sequences are lists, as
Cyclone DDS returns them.
"""

# No `from __future__ import annotations`: Cyclone DDS reads the field types at run time.
import struct
from dataclasses import dataclass, field
from typing import Any

from cyclonedds.idl import Endianness, IdlStruct
from cyclonedds.idl.annotations import final
from cyclonedds.idl.types import byte, float64, int32, sequence, uint32

from .cdr import CdrError, CdrReader, CdrWriter

__all__ = [
    "MESSAGE_TYPES",
    "DiagnosticArray",
    "DiagnosticStatus",
    "Duration",
    "fast_deserialize",
    "fast_serialize",
    "Header",
    "JointState",
    "JointTrajectory",
    "JointTrajectoryPoint",
    "KeyValue",
    "Path",
    "Point",
    "Pose",
    "PoseStamped",
    "Quaternion",
    "Time",
]


def fast_serialize(
    self: Any, buffer: Any | None = None, endianness: Endianness | None = None, use_version_2: bool | None = None
) -> bytes:
    """A message as plain little-endian CDR with its encapsulation header (its ``_write``).

    Plain CDR_LE is what Cyclone DDS's writer asks for (``use_version_2=False``) and what ROS 2
    sends; any other request goes to Cyclone DDS's serializer.
    """
    if buffer is None and endianness in (None, Endianness.Little) and not use_version_2:
        w = CdrWriter()
        self._write(w)
        return w.bytes()
    return IdlStruct.serialize(self, buffer, endianness, use_version_2)


def fast_deserialize(cls: Any, data: bytes, has_header: bool = True, use_version_2: bool | None = None) -> Any:
    """The message of ``data`` (with its encapsulation header): its ``_read``, else Cyclone DDS's reader."""
    if has_header and not use_version_2:
        try:
            return cls._read(CdrReader(data))
        except (CdrError, struct.error):
            pass  # not plain CDR_LE, or malformed: Cyclone DDS's reader decides
    return cls.__idl__.deserialize(data, has_header=has_header, use_version_2=use_version_2)


@dataclass
@final
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    """builtin_interfaces/Time: seconds and nanoseconds since the epoch."""

    sec: int32 = 0
    nanosec: uint32 = 0

    def _write(self, w: CdrWriter) -> None:
        w.time(self.sec, self.nanosec)

    @classmethod
    def _read(cls, r: CdrReader) -> "Time":
        return cls(*r.time())


@dataclass
@final
class Duration(IdlStruct, typename="builtin_interfaces::msg::dds_::Duration_"):
    """builtin_interfaces/Duration: seconds and nanoseconds."""

    sec: int32 = 0
    nanosec: uint32 = 0

    def _write(self, w: CdrWriter) -> None:
        w.time(self.sec, self.nanosec)

    @classmethod
    def _read(cls, r: CdrReader) -> "Duration":
        return cls(*r.time())


@dataclass
@final
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    """std_msgs/Header: the stamp and the frame."""

    stamp: Time = field(default_factory=Time)
    frame_id: str = ""

    def _write(self, w: CdrWriter) -> None:
        w.time(self.stamp.sec, self.stamp.nanosec)
        w.string(self.frame_id)

    @classmethod
    def _read(cls, r: CdrReader) -> "Header":
        return cls(Time(*r.time()), r.string())


@dataclass
@final
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    """sensor_msgs/JointState: names, positions [rad], velocities [rad/s], efforts [N m]."""

    serialize = fast_serialize
    deserialize = classmethod(fast_deserialize)

    header: Header = field(default_factory=Header)
    name: sequence[str] = field(default_factory=list)
    position: sequence[float64] = field(default_factory=list)
    velocity: sequence[float64] = field(default_factory=list)
    effort: sequence[float64] = field(default_factory=list)

    def _write(self, w: CdrWriter) -> None:
        self.header._write(w)
        w.strings(self.name)
        w.doubles(self.position)
        w.doubles(self.velocity)
        w.doubles(self.effort)

    @classmethod
    def _read(cls, r: CdrReader) -> "JointState":
        return cls(Header._read(r), r.strings(), r.doubles(), r.doubles(), r.doubles())


@dataclass
@final
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    """geometry_msgs/Point [m]."""

    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0

    def _write(self, w: CdrWriter) -> None:
        w.fixed_doubles((self.x, self.y, self.z))

    @classmethod
    def _read(cls, r: CdrReader) -> "Point":
        return cls(*r.fixed_doubles(3))


@dataclass
@final
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    """geometry_msgs/Quaternion: x, y, z, w on the wire (the identity by default)."""

    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0

    def _write(self, w: CdrWriter) -> None:
        w.fixed_doubles((self.x, self.y, self.z, self.w))

    @classmethod
    def _read(cls, r: CdrReader) -> "Quaternion":
        return cls(*r.fixed_doubles(4))


@dataclass
@final
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    """geometry_msgs/Pose: position and orientation."""

    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)

    def _write(self, w: CdrWriter) -> None:
        p, o = self.position, self.orientation
        w.fixed_doubles((p.x, p.y, p.z, o.x, o.y, o.z, o.w))

    @classmethod
    def _read(cls, r: CdrReader) -> "Pose":
        v = r.fixed_doubles(7)
        return cls(Point(*v[:3]), Quaternion(*v[3:]))


@dataclass
@final
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    """geometry_msgs/PoseStamped."""

    serialize = fast_serialize
    deserialize = classmethod(fast_deserialize)

    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)

    def _write(self, w: CdrWriter) -> None:
        self.header._write(w)
        self.pose._write(w)

    @classmethod
    def _read(cls, r: CdrReader) -> "PoseStamped":
        return cls(Header._read(r), Pose._read(r))


@dataclass
@final
class Path(IdlStruct, typename="nav_msgs::msg::dds_::Path_"):
    """nav_msgs/Path: stamped poses."""

    serialize = fast_serialize
    deserialize = classmethod(fast_deserialize)

    header: Header = field(default_factory=Header)
    poses: sequence[PoseStamped] = field(default_factory=list)

    def _write(self, w: CdrWriter) -> None:
        self.header._write(w)
        w.u32(len(self.poses))
        for pose in self.poses:
            pose._write(w)

    @classmethod
    def _read(cls, r: CdrReader) -> "Path":
        return cls(Header._read(r), [PoseStamped._read(r) for _ in range(r.count(72))])


@dataclass
@final
class JointTrajectoryPoint(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectoryPoint_"):
    """trajectory_msgs/JointTrajectoryPoint."""

    positions: sequence[float64] = field(default_factory=list)
    velocities: sequence[float64] = field(default_factory=list)
    accelerations: sequence[float64] = field(default_factory=list)
    effort: sequence[float64] = field(default_factory=list)
    time_from_start: Duration = field(default_factory=Duration)

    def _write(self, w: CdrWriter) -> None:
        for values in (self.positions, self.velocities, self.accelerations, self.effort):
            w.doubles(values)
        w.time(self.time_from_start.sec, self.time_from_start.nanosec)

    @classmethod
    def _read(cls, r: CdrReader) -> "JointTrajectoryPoint":
        return cls(r.doubles(), r.doubles(), r.doubles(), r.doubles(), Duration(*r.time()))


@dataclass
@final
class JointTrajectory(IdlStruct, typename="trajectory_msgs::msg::dds_::JointTrajectory_"):
    """trajectory_msgs/JointTrajectory."""

    serialize = fast_serialize
    deserialize = classmethod(fast_deserialize)

    header: Header = field(default_factory=Header)
    joint_names: sequence[str] = field(default_factory=list)
    points: sequence[JointTrajectoryPoint] = field(default_factory=list)

    def _write(self, w: CdrWriter) -> None:
        self.header._write(w)
        w.strings(self.joint_names)
        w.u32(len(self.points))
        for point in self.points:
            point._write(w)

    @classmethod
    def _read(cls, r: CdrReader) -> "JointTrajectory":
        return cls(Header._read(r), r.strings(), [JointTrajectoryPoint._read(r) for _ in range(r.count(24))])


@dataclass
@final
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    """diagnostic_msgs/KeyValue."""

    key: str = ""
    value: str = ""

    def _write(self, w: CdrWriter) -> None:
        w.string(self.key)
        w.string(self.value)

    @classmethod
    def _read(cls, r: CdrReader) -> "KeyValue":
        return cls(r.string(), r.string())


@dataclass
@final
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    """diagnostic_msgs/DiagnosticStatus; ``level`` is OK = 0, WARN = 1, ERROR = 2 or STALE = 3."""

    level: byte = 0
    name: str = ""
    message: str = ""
    hardware_id: str = ""
    values: sequence[KeyValue] = field(default_factory=list)

    def _write(self, w: CdrWriter) -> None:
        w.octet(self.level)
        for text in (self.name, self.message, self.hardware_id):
            w.string(text)
        w.u32(len(self.values))
        for kv in self.values:
            kv._write(w)

    @classmethod
    def _read(cls, r: CdrReader) -> "DiagnosticStatus":
        return cls(r.octet(), r.string(), r.string(), r.string(), [KeyValue._read(r) for _ in range(r.count(10))])


@dataclass
@final
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    """diagnostic_msgs/DiagnosticArray."""

    serialize = fast_serialize
    deserialize = classmethod(fast_deserialize)

    header: Header = field(default_factory=Header)
    status: sequence[DiagnosticStatus] = field(default_factory=list)

    def _write(self, w: CdrWriter) -> None:
        self.header._write(w)
        w.u32(len(self.status))
        for st in self.status:
            st._write(w)

    @classmethod
    def _read(cls, r: CdrReader) -> "DiagnosticArray":
        return cls(Header._read(r), [DiagnosticStatus._read(r) for _ in range(r.count(21))])


# The ROS 2 type name ("<pkg>/msg/<Type>") of each message class.
MESSAGE_TYPES: dict[type[IdlStruct], str] = {
    JointState: "sensor_msgs/msg/JointState",
    Path: "nav_msgs/msg/Path",
    PoseStamped: "geometry_msgs/msg/PoseStamped",
    JointTrajectory: "trajectory_msgs/msg/JointTrajectory",
    DiagnosticArray: "diagnostic_msgs/msg/DiagnosticArray",
}
