"""
The per-step messages of the simulation and tracker nodes as serialized CDR bytes.

The simulation and tracker nodes publish their per-step topics as serialized messages
(rclpy's publish of bytes) and read odometry and cmd_vel through raw subscriptions:
building and converting the message objects cost more than everything else the nodes do
per step (docs/benchmarks.md, lockstep). rclpy's own serialization is exact but converts
a Python message object field by field; here a template per topic is built once and only
the changing fields are packed into a copy. The bytes are plain CDR, little endian (XCDR1),
what rmw_fastrtps and rmw_cyclonedds write; a decoder returns None for anything else, and
the caller then uses rclpy's deserializer (:func:`read_raw`). ``test_simulation_node.py``
and ``test_tracker_node.py`` check every encoder and decoder against rclpy's
serialization. The encoders and decoders take and return plain numbers and bytes.
"""

from __future__ import annotations

import functools
import struct
from typing import Any, Callable, Optional, TypeVar

from rclpy.serialization import deserialize_message

from skidsync_ros.core.common.orientation import quaternion_of_yaw

#: The encapsulation header of little-endian plain CDR.
CDR_LE = b'\x00\x01\x00\x00'
_UINT32 = struct.Struct('<I')
_STAMP = struct.Struct('<iI')         # builtin_interfaces/Time: sec, nanosec
_POSE = struct.Struct('<7d')          # geometry_msgs/Pose: position xyz, orientation xyzw
_TWIST = struct.Struct('<6d')         # geometry_msgs/Twist: linear xyz, angular xyz
_COVARIANCE = struct.Struct('<36d')   # a row-major 6x6 covariance
_DOUBLE = struct.Struct('<d')
_VECTOR = struct.Struct('<3d')
_WHEELS = struct.Struct('<2d')
#: Odometry's stamp, pose position (x, y) and orientation (x, y, z, w).
OdometryFields = tuple[int, int, float, float, float, float, float, float]
Fields = TypeVar('Fields')


def _aligned(offset: int, size: int) -> int:
    """Return ``offset`` (from the start of the data) rounded up to CDR alignment ``size``."""
    return offset + (-(offset - len(CDR_LE)) % size)


class CdrTemplate:
    """
    A serialized message built field by field: plain CDR, little endian.

    Alignment is relative to the payload (after the 4-byte encapsulation header), as CDR
    requires; padding is zero. :meth:`field` returns the offset of what it appended, so that
    the variable fields can be packed into a copy of the template later.
    """

    def __init__(self) -> None:
        """Start with the encapsulation header only."""
        self.data = bytearray(CDR_LE)

    def pad(self, align: int) -> int:
        """Append zeros up to the next multiple of ``align``; return the offset reached."""
        self.data += bytes(_aligned(len(self.data), align) - len(self.data))
        return len(self.data)

    def field(self, form: struct.Struct, *values: Any, align: int) -> int:
        """Append ``values`` packed by ``form`` at the next multiple of ``align``."""
        offset = self.pad(align)
        self.data += form.pack(*values)
        return offset

    def string(self, text: str) -> None:
        """Append a CDR string: uint32 length with the terminating NUL, UTF-8, NUL."""
        encoded = text.encode('utf-8') + b'\0'
        self.field(_UINT32, len(encoded), align=4)
        self.data += encoded


class OdometryWire:
    """
    One robot's nav_msgs/Odometry as serialized CDR: frames and pose covariance are fixed.

    :meth:`encode` packs the stamp, the pose (yaw as a quaternion about z) and the twist
    ``[v, 0, 0, 0, 0, w]`` into a copy of the template; the twist covariance is zero.
    """

    def __init__(self, frame_id: str, child_frame_id: str, covariance: list[float]) -> None:
        """Build the template of the frames and the pose covariance (36 numbers)."""
        template = CdrTemplate()
        template.field(_STAMP, 0, 0, align=4)
        template.string(frame_id)
        template.string(child_frame_id)
        self._pose_at = template.field(_POSE, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, align=8)
        template.field(_COVARIANCE, *covariance, align=8)
        self._twist_at = template.field(_TWIST, *([0.0] * 6), align=8)
        template.field(_COVARIANCE, *([0.0] * 36), align=8)
        self._template = template.data

    def encode(self, sec: int, nanosec: int, pose: Any, v: float, w: float) -> bytes:
        """Return the serialized message at stamp (sec, nanosec), pose [x, y, theta]."""
        data = self._template
        _STAMP.pack_into(data, 4, sec, nanosec)
        _POSE.pack_into(data, self._pose_at, float(pose[0]), float(pose[1]), 0.0,
                        *quaternion_of_yaw(pose[2]))
        _TWIST.pack_into(data, self._twist_at, float(v), 0.0, 0.0, 0.0, 0.0, float(w))
        return bytes(data)


class PoseWire:
    """geometry_msgs/PoseStamped in one frame as serialized CDR (stamp and pose vary)."""

    def __init__(self, frame_id: str) -> None:
        """Build the template of ``frame_id``."""
        template = CdrTemplate()
        template.field(_STAMP, 0, 0, align=4)
        template.string(frame_id)
        self._pose_at = template.field(_POSE, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, align=8)
        self._template = template.data

    def encode(self, sec: int, nanosec: int, pose: Any) -> bytes:
        """Return the serialized message at stamp (sec, nanosec), pose [x, y, theta]."""
        data = self._template
        _STAMP.pack_into(data, 4, sec, nanosec)
        _POSE.pack_into(data, self._pose_at, float(pose[0]), float(pose[1]), 0.0,
                        *quaternion_of_yaw(pose[2]))
        return bytes(data)


def clock_to_cdr(sec: int, nanosec: int) -> bytes:
    """Return a serialized rosgraph_msgs/Clock."""
    return CDR_LE + _STAMP.pack(sec, nanosec)


def twist_from_cdr(data: bytes) -> Optional[tuple[float, float]]:
    """
    Return ``(linear.x, angular.z)`` of a serialized geometry_msgs/Twist.

    None when ``data`` is not little-endian plain CDR of at least a Twist's size (the
    caller then uses rclpy's deserializer, which knows the other encodings).
    """
    if len(data) < len(CDR_LE) + _TWIST.size or data[:2] != CDR_LE[:2]:
        return None
    linear_x, _, _, _, _, angular_z = _TWIST.unpack_from(data, len(CDR_LE))
    return linear_x, angular_z


def odometry_fields(msg: Any) -> OdometryFields:
    """Return the fields the tracker uses of a nav_msgs/Odometry message object."""
    pose = msg.pose.pose
    return (msg.header.stamp.sec, msg.header.stamp.nanosec, pose.position.x,
            pose.position.y, pose.orientation.x, pose.orientation.y, pose.orientation.z,
            pose.orientation.w)


def odometry_from_cdr(data: bytes) -> Optional[OdometryFields]:
    """
    Return the fields the tracker uses of a serialized nav_msgs/Odometry.

    None when ``data`` is not little-endian plain CDR or too short for its frame ids and
    pose (the caller then uses rclpy's deserializer, which knows the other encodings and
    refuses a malformed message).
    """
    if data[:2] != CDR_LE[:2] or len(data) < 16:
        return None
    sec, nanosec = _STAMP.unpack_from(data, 4)
    offset = 12
    for _ in range(2):                  # header.frame_id, child_frame_id
        offset = _aligned(offset, 4)
        if offset + 4 > len(data):
            return None
        offset += 4 + _UINT32.unpack_from(data, offset)[0]
    offset = _aligned(offset, 8)
    if offset + _POSE.size > len(data):
        return None
    x, y, _, qx, qy, qz, qw = _POSE.unpack_from(data, offset)
    return sec, nanosec, x, y, qx, qy, qz, qw


def twist_to_cdr(v: float, w: float) -> bytes:
    """Return a serialized geometry_msgs/Twist ``[v, 0, 0, 0, 0, w]``."""
    return CDR_LE + _TWIST.pack(float(v), 0.0, 0.0, 0.0, 0.0, float(w))


def float64_to_cdr(value: float) -> bytes:
    """Return a serialized std_msgs/Float64."""
    return CDR_LE + _DOUBLE.pack(float(value))


def _wheels_prefix() -> bytes:
    """
    Return std_msgs/Float64MultiArray of wheel_speeds up to its data.

    One dimension ``rho_r,rho_l`` (size 2, stride 2), data_offset 0, two numbers.
    """
    template = CdrTemplate()
    template.field(_UINT32, 1, align=4)
    template.string('rho_r,rho_l')
    template.field(struct.Struct('<4I'), 2, 2, 0, 2, align=4)
    template.pad(8)
    return bytes(template.data)


_WHEELS_PREFIX = _wheels_prefix()


def wheel_speeds_to_cdr(rho_right: float, rho_left: float) -> bytes:
    """Return the serialized wheel_speeds message ``[rho_r, rho_l]`` (eq. 3)."""
    return _WHEELS_PREFIX + _WHEELS.pack(float(rho_right), float(rho_left))


class Vector3StampedWire:
    """geometry_msgs/Vector3Stamped in one frame as serialized CDR (stamp, vector vary)."""

    def __init__(self, frame_id: str) -> None:
        """Build the template of ``frame_id``."""
        template = CdrTemplate()
        template.field(_STAMP, 0, 0, align=4)
        template.string(frame_id)
        self._vector_at = template.field(_VECTOR, 0.0, 0.0, 0.0, align=8)
        self._template = template.data

    def encode(self, sec: int, nanosec: int, x: float, y: float, z: float) -> bytes:
        """Return the serialized message at stamp (sec, nanosec)."""
        data = self._template
        _STAMP.pack_into(data, 4, sec, nanosec)
        _VECTOR.pack_into(data, self._vector_at, float(x), float(y), float(z))
        return bytes(data)


@functools.lru_cache(maxsize=512)
def _padded_cdr_string(text: str) -> bytes:
    """Return a CDR string padded to a multiple of 4 bytes (cached: most texts repeat)."""
    encoded = text.encode('utf-8') + b'\0'
    return _UINT32.pack(len(encoded)) + encoded + bytes(-len(encoded) % 4)


def diagnostic_status_to_cdr(level: bytes | int, name: str, message: str, hardware_id: str,
                             values: list[tuple[str, str]]) -> bytes:
    """Return a serialized diagnostic_msgs/DiagnosticStatus; ``values``: (key, value)."""
    # Every field after the level byte is 4-aligned: the padding after a string is the
    # alignment of the next field, except after the last one (cut off).
    octet = level[0] if isinstance(level, bytes) else int(level)
    pieces = [CDR_LE, bytes((octet, 0, 0, 0)),
              *map(_padded_cdr_string, (name, message, hardware_id)),
              _UINT32.pack(len(values))]
    for key, value in values:
        pieces.append(_padded_cdr_string(key))
        pieces.append(_padded_cdr_string(value))
    data = b''.join(pieces)
    if values:
        data = data[:len(data) - (-(len(values[-1][1].encode('utf-8')) + 1) % 4)]
    return data


def read_raw(data: bytes, decode: Callable[[bytes], Optional[Fields]], message_type: Any,
             fields: Callable[[Any], Fields],
             unreadable: Callable[[Exception], None]) -> Optional[Fields]:
    """
    Return the fields of a raw subscription's message: ``decode``, or rclpy's deserializer.

    ``decode`` reads little-endian plain CDR (None otherwise); anything else goes through
    ``deserialize_message`` and ``fields``. A message neither can read is what a typed
    subscription would have dropped: ``unreadable`` gets the error and None is returned.
    """
    value = decode(data)
    if value is not None:
        return value
    try:
        msg = deserialize_message(data, message_type)
    except Exception as error:
        unreadable(error)
        return None
    return fields(msg)
