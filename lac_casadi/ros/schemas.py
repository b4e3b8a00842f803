"""The ROS 2 ``.msg`` definitions of the messages, and the schema text an MCAP file carries.

The definitions are those of ROS 2's common_interfaces and rcl_interfaces (comments left out).
An MCAP ROS 2 schema (encoding ``ros2msg``) is the message's definition followed by each type
it uses, once, each after a line of 80 ``=`` and a line ``MSG: <pkg>/<Type>``, as ``ros2 bag``
writes it.
"""

from __future__ import annotations

import re

from ..errors import InputError

__all__ = ["MSG_DEFINITIONS", "SCHEMA_ENCODING", "SEPARATOR", "schema_text"]

SCHEMA_ENCODING = "ros2msg"
SEPARATOR = "=" * 80

# "<pkg>/<Type>" -> the .msg text.
MSG_DEFINITIONS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
    ),
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\nPose pose\n",
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
    "trajectory_msgs/JointTrajectoryPoint": (
        "float64[] positions\nfloat64[] velocities\nfloat64[] accelerations\nfloat64[] effort\n"
        "builtin_interfaces/Duration time_from_start\n"
    ),
    "trajectory_msgs/JointTrajectory": (
        "std_msgs/Header header\nstring[] joint_names\nJointTrajectoryPoint[] points\n"
    ),
    "diagnostic_msgs/KeyValue": "string key\nstring value\n",
    "diagnostic_msgs/DiagnosticStatus": (
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n\n"
        "byte level\nstring name\nstring message\nstring hardware_id\nKeyValue[] values\n"
    ),
    "diagnostic_msgs/DiagnosticArray": "std_msgs/Header header\nDiagnosticStatus[] status\n",
}

_PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
}  # fmt: skip


def _short(ros_type: str) -> str:
    """``pkg/msg/Type`` or ``pkg/Type`` -> ``pkg/Type``."""
    parts = ros_type.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) > 1 else ros_type


def _used_types(name: str) -> list[str]:
    """The message types the fields of ``name`` use, in field order (``pkg/Type``)."""
    pkg = name.split("/")[0]
    out = []
    for line in MSG_DEFINITIONS[name].splitlines():
        line = line.split("#")[0].strip()
        if not line or "=" in line.split()[0] or re.match(r"^\w+\s+\w+\s*=", line):
            continue
        field_type = re.sub(r"\[.*\]$", "", line.split()[0])
        if field_type in _PRIMITIVES:
            continue
        out.append(field_type if "/" in field_type else f"{pkg}/{field_type}")
    return out


def schema_text(ros_type: str) -> str:
    """The MCAP ``ros2msg`` schema of ``ros_type`` (``sensor_msgs/msg/JointState`` or ``sensor_msgs/JointState``).

    Raises:
        InputError: A type without a definition here.
    """
    main = _short(ros_type)
    if main not in MSG_DEFINITIONS:
        raise InputError(f"no .msg definition of {ros_type!r}; known: {', '.join(sorted(MSG_DEFINITIONS))}")
    order: list[str] = []

    def visit(name: str) -> None:
        for dep in _used_types(name):
            if dep not in order:
                order.append(dep)
                visit(dep)

    visit(main)
    parts = [MSG_DEFINITIONS[main]]
    parts += [f"{SEPARATOR}\nMSG: {dep}\n{MSG_DEFINITIONS[dep]}" for dep in order]
    return "".join(parts)
