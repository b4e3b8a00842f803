"""The message types against the ROS 2 wire format: the DDS type names, plain CDR bytes built
by hand from the CDR rules, and mcap_ros2's decoder reading our bytes from the .msg text alone."""

from __future__ import annotations

import struct

import pytest

pytest.importorskip("cyclonedds")
pytest.importorskip("mcap_ros2")

from mcap_ros2._dynamic import generate_dynamic  # noqa: E402

from lac_casadi.ros import messages as M  # noqa: E402
from lac_casadi.ros.schemas import SEPARATOR, schema_text  # noqa: E402


def decode(ros_type: str, data: bytes):
    return generate_dynamic(ros_type, schema_text(ros_type))[ros_type](data)


def test_type_names_follow_the_ros2_dds_convention():
    for cls, ros_type in M.MESSAGE_TYPES.items():
        pkg, _, name = ros_type.split("/")
        assert cls.__idl_typename__ == f"{pkg}::msg::dds_::{name}_"


def _cdr_string(s: str, offset: int) -> tuple[bytes, int]:
    """A CDR string at ``offset`` (after the encapsulation header): aligned length, bytes, NUL."""
    pad = b"\0" * (-offset % 4)
    body = struct.pack("<I", len(s) + 1) + s.encode() + b"\0"
    return pad + body, offset + len(pad) + len(body)


def test_joint_state_bytes_are_plain_little_endian_cdr():
    msg = M.JointState(
        header=M.Header(stamp=M.Time(sec=7, nanosec=9), frame_id="w"),
        name=["a", "bc"],
        position=[1.5, -2.0],
        velocity=[],
        effort=[0.25, 0.5],
    )
    # CDR (XCDR1) from the rules: 4-byte encapsulation header 00 01 (CDR_LE) 00 00, then each
    # field aligned to its own size relative to the end of the header, doubles to 8.
    out, off = b"", 0
    out += struct.pack("<iI", 7, 9)
    off = 8
    chunk, off = _cdr_string("w", off)
    out += chunk
    out += b"\0" * (-off % 4) + struct.pack("<I", 2)
    off += (-off % 4) + 4
    for s in ("a", "bc"):
        chunk, off = _cdr_string(s, off)
        out += chunk
    for values in ([1.5, -2.0], [], [0.25, 0.5]):
        out += b"\0" * (-off % 4) + struct.pack("<I", len(values))
        off += (-off % 4) + 4
        if values:
            out += b"\0" * (-off % 8) + struct.pack(f"<{len(values)}d", *values)
            off += (-off % 8) + 8 * len(values)
    assert msg.serialize() == b"\x00\x01\x00\x00" + out


def test_joint_state_decodes_with_mcap_ros2_from_the_msg_text():
    msg = M.JointState(
        header=M.Header(stamp=M.Time(sec=12, nanosec=345), frame_id="base"),
        name=["j1", "j2", "j3"],
        position=[0.1, -0.2, 0.3],
        velocity=[1.0, 2.0, 3.0],
        effort=[],
    )
    got = decode("sensor_msgs/msg/JointState", msg.serialize())
    assert (got.header.stamp.sec, got.header.stamp.nanosec, got.header.frame_id) == (12, 345, "base")
    assert list(got.name) == ["j1", "j2", "j3"]
    assert list(got.position) == [0.1, -0.2, 0.3]
    assert list(got.velocity) == [1.0, 2.0, 3.0]
    assert list(got.effort) == []


def test_path_trajectory_and_diagnostics_decode_field_by_field():
    pose = M.PoseStamped(
        header=M.Header(stamp=M.Time(sec=1, nanosec=2), frame_id="world"),
        pose=M.Pose(position=M.Point(x=0.5, y=-0.25, z=1.0), orientation=M.Quaternion(x=0.0, y=0.6, z=0.0, w=0.8)),
    )
    got = decode("nav_msgs/msg/Path", M.Path(header=M.Header(frame_id="world"), poses=[pose, pose]).serialize())
    assert got.header.frame_id == "world" and len(got.poses) == 2
    p = got.poses[1]
    assert (p.header.stamp.sec, p.header.stamp.nanosec) == (1, 2)
    assert (p.pose.position.x, p.pose.position.y, p.pose.position.z) == (0.5, -0.25, 1.0)
    o = p.pose.orientation
    assert (o.x, o.y, o.z, o.w) == (0.0, 0.6, 0.0, 0.8)

    point = M.JointTrajectoryPoint(
        positions=[1.0, 2.0], velocities=[0.5, 0.0], time_from_start=M.Duration(sec=0, nanosec=10_000_000)
    )
    traj = M.JointTrajectory(header=M.Header(stamp=M.Time(sec=3)), joint_names=["a", "b"], points=[point])
    got = decode("trajectory_msgs/msg/JointTrajectory", traj.serialize())
    assert got.header.stamp.sec == 3 and list(got.joint_names) == ["a", "b"]
    pt = got.points[0]
    assert list(pt.positions) == [1.0, 2.0] and list(pt.velocities) == [0.5, 0.0]
    assert list(pt.accelerations) == [] and list(pt.effort) == []
    assert (pt.time_from_start.sec, pt.time_from_start.nanosec) == (0, 10_000_000)

    st = M.DiagnosticStatus(
        level=2, name="lac/sim", message="bad", hardware_id="hw", values=[M.KeyValue(key="k", value="v")]
    )
    got = decode("diagnostic_msgs/msg/DiagnosticArray", M.DiagnosticArray(status=[st, st]).serialize())
    s = got.status[1]
    assert (s.level, s.name, s.message, s.hardware_id) == (2, "lac/sim", "bad", "hw")
    assert (s.values[0].key, s.values[0].value) == ("k", "v")


def test_schema_text_concatenates_each_used_type_once():
    text = schema_text("nav_msgs/msg/Path")
    blocks = text.split(SEPARATOR + "\n")
    assert blocks[0].startswith("std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses")
    names = [b.splitlines()[0] for b in blocks[1:]]
    assert sorted(names) == sorted(
        {"MSG: std_msgs/Header", "MSG: builtin_interfaces/Time", "MSG: geometry_msgs/PoseStamped",
         "MSG: geometry_msgs/Pose", "MSG: geometry_msgs/Point", "MSG: geometry_msgs/Quaternion"}
    )  # fmt: skip
    assert len(names) == len(set(names))
