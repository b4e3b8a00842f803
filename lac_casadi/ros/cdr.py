"""Plain little-endian CDR (XCDR1), written and read with numpy: the fast codec of the messages.

Cyclone DDS's Python serializer walks a message field by field in Python (a JointState takes
about 60 µs each way, a 14-pose Path about 400 µs). The messages of :mod:`~lac_casadi.ros.messages`
encode and decode themselves with the writer and reader here instead: each sequence of doubles
is one ``tobytes`` / ``frombuffer``. The bytes are the same as Cyclone DDS's (the tests compare
the two on random messages); a buffer the reader cannot take (another encoding, big-endian,
truncated) goes to Cyclone DDS's own deserializer.

The layout (OMG DDS-XTypes 1.3, 7.4.1.1, for *final* structs): a 4-byte encapsulation header
``00 01 00 00`` (CDR_LE), then the fields in order, each aligned to its size (doubles to 8)
relative to the end of the header; a string is its length with the NUL (uint32), its UTF-8
bytes and a NUL; a sequence is its length (uint32) and its elements.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

__all__ = ["CDR_LE_HEADER", "CdrError", "CdrReader", "CdrWriter"]

# The encapsulation header of plain little-endian CDR (XCDR1), with its two option bytes.
CDR_LE_HEADER = b"\x00\x01\x00\x00"
HEADER_SIZE = 4
_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_PAD = b"\x00" * 8


class CdrError(ValueError):
    """A buffer the fast reader does not take: not CDR_LE, truncated or malformed."""


def _doubles_struct(n: int) -> struct.Struct:
    """The struct of n little-endian float64 (cached: the nodes use a few sizes)."""
    got = _DOUBLES.get(n)
    if got is None:
        got = _DOUBLES[n] = struct.Struct(f"<{n}d")
    return got


_DOUBLES: dict[int, struct.Struct] = {}


class CdrWriter:
    """Appends CDR fields to one buffer that starts with the CDR_LE header."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE_HEADER)

    def align(self, size: int) -> None:
        """Pad to a multiple of ``size`` bytes after the header."""
        pad = -(len(self.buf) - HEADER_SIZE) % size
        if pad:
            self.buf += _PAD[:pad]

    def u32(self, value: int) -> None:
        """A uint32."""
        buf = self.buf
        pad = -len(buf) % 4  # the header is 4 bytes: alignment to 4 is that of the whole buffer
        if pad:
            buf += _PAD[:pad]
        buf += _U32.pack(value)

    def octet(self, value: int) -> None:
        """One unsigned byte."""
        self.buf.append(value)

    def time(self, sec: int, nanosec: int) -> None:
        """builtin_interfaces/Time or Duration: int32 sec, uint32 nanosec."""
        buf = self.buf
        pad = -len(buf) % 4
        if pad:
            buf += _PAD[:pad]
        buf += _TIME.pack(sec, nanosec)

    def string(self, text: str) -> None:
        """An unbounded string."""
        raw = text.encode()
        self.u32(len(raw) + 1)
        self.buf += raw
        self.buf.append(0)

    def strings(self, texts: Sequence[str]) -> None:
        """A sequence of strings."""
        self.u32(len(texts))
        for text in texts:
            self.string(text)

    def doubles(self, values: Sequence[float] | np.ndarray) -> None:
        """A sequence of float64."""
        n = len(values)
        self.u32(n)
        if n:
            self.align(8)
            if isinstance(values, np.ndarray):
                self.buf += np.ascontiguousarray(values, dtype="<f8").tobytes()
            else:
                self.buf += _doubles_struct(n).pack(*values)

    def fixed_doubles(self, values: Sequence[float]) -> None:
        """float64 fields one after the other (a Point, a Quaternion)."""
        self.align(8)
        self.buf += _doubles_struct(len(values)).pack(*values)

    def bytes(self) -> bytes:
        """The buffer (unpadded, as Cyclone DDS's serializer returns it; its writer pads to 4)."""
        return bytes(self.buf)


class CdrReader:
    """Reads CDR fields in order from a buffer with the CDR_LE header.

    Args:
        data: The sample as received, with its encapsulation header.

    Raises:
        CdrError: The header is not CDR_LE.
    """

    def __init__(self, data: bytes) -> None:
        if bytes(data[:2]) != CDR_LE_HEADER[:2]:
            raise CdrError(f"encapsulation {bytes(data[:2]).hex()}, not CDR_LE (0001)")
        self.data, self.at, self.size = bytes(data), HEADER_SIZE, len(data)

    def _take(self, size: int, align: int) -> int:
        start = self.at + (-(self.at - HEADER_SIZE) % align)
        end = start + size
        if end > self.size:
            raise CdrError(f"truncated: {size} bytes wanted at {start} of {self.size}")
        self.at = end
        return start

    def u32(self) -> int:
        """A uint32."""
        start = self.at + (-self.at % 4)
        self.at = start + 4
        if self.at > self.size:
            raise CdrError(f"truncated: a uint32 wanted at {start} of {self.size}")
        return _U32.unpack_from(self.data, start)[0]

    def octet(self) -> int:
        """One unsigned byte."""
        return self.data[self._take(1, 1)]

    def time(self) -> tuple[int, int]:
        """builtin_interfaces/Time or Duration: (sec, nanosec)."""
        return _TIME.unpack_from(self.data, self._take(8, 4))

    def string(self) -> str:
        """An unbounded string."""
        n = self.u32()
        start, end = self.at, self.at + n
        if n == 0 or end > self.size or self.data[end - 1] != 0:
            raise CdrError(f"a string of {n} bytes at {start} without its NUL or past the end ({self.size})")
        self.at = end
        try:
            return self.data[start : end - 1].decode()
        except UnicodeDecodeError as exc:
            raise CdrError(f"a string that is not UTF-8: {exc}") from None

    def strings(self) -> list[str]:
        """A sequence of strings."""
        return [self.string() for _ in range(self.count(5))]

    def count(self, min_size: int) -> int:
        """A sequence's length, checked against the bytes left (each element at least ``min_size``)."""
        n = self.u32()
        if n * min_size > self.size - self.at:
            raise CdrError(f"a sequence of {n} elements in {self.size - self.at} bytes")
        return n

    def doubles(self) -> list[float]:
        """A sequence of float64."""
        n = self.count(8)
        if not n:
            return []
        return list(_doubles_struct(n).unpack_from(self.data, self._take(8 * n, 8)))

    def fixed_doubles(self, n: int) -> tuple[float, ...]:
        """``n`` float64 fields one after the other."""
        return _doubles_struct(n).unpack_from(self.data, self._take(8 * n, 8))
