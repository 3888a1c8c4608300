"""Fixed-layout CDR: encode and decode all messages of one layout at once with numpy.

A ROS 2 message whose strings and sequence lengths are fixed (a JointState with the same
joint names every time, a PoseStamped with the same frame) has its numbers at the same
byte offsets in every message. :class:`Layout` records those offsets for one set of
strings; encoding fills a template row per message, decoding gathers the messages into a
``(n, L)`` byte matrix and reads each field as a column. The reader uses a layout only for
messages whose structural bytes (encapsulation header, string lengths and bytes, sequence
lengths) equal the layout's template; every other message goes through mcap-ros2-support.

Byte rules (XCDR1, little endian, as mcap-ros2-support and Fast DDS write them): a 4-byte
encapsulation header ``00 01 00 00``; every primitive aligned to its size counted from the
end of that header; strings as uint32 length (with the NUL) + bytes + NUL; sequences as a
uint32 count then the elements, each aligned (an empty sequence is only its count).
"""

from __future__ import annotations

import dataclasses
import struct

import numpy as np

ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"
COVARIANCE_LEN = 36
IMU_COVARIANCE_LEN = 9


@dataclasses.dataclass(frozen=True)
class Layout:
    """Byte offsets of one fixed message layout.

    Attributes:
        template: (L,) uint8, a message with every number zero.
        structural: (L,) bool, bytes that must equal the template for the layout to apply
            (padding and fields the reader does not use are free).
        slots: field name -> (byte offset, element count, numpy dtype string).
    """

    template: np.ndarray
    structural: np.ndarray
    slots: dict

    @property
    def size(self) -> int:
        """L, the message length in bytes."""
        return int(self.template.shape[0])


class _Builder:
    def __init__(self):
        self.buf = bytearray(ENCAPSULATION_CDR_LE)
        self.structural: list[tuple[int, int]] = [(0, 4)]
        self.slots: dict = {}

    def align(self, size: int) -> None:
        self.buf += b"\0" * ((-(len(self.buf) - 4)) % size)

    def u32(self, value: int) -> None:
        self.align(4)
        start = len(self.buf)
        self.buf += struct.pack("<I", value)
        self.structural.append((start, start + 4))

    def string(self, value: str) -> None:
        data = value.encode("utf-8") + b"\0"
        self.u32(len(data))
        start = len(self.buf)
        self.buf += data
        self.structural.append((start, start + len(data)))

    def stamp(self, name: str) -> None:
        self.align(4)
        start = len(self.buf)
        self.slots[name + ".sec"] = (start, 1, "<i4")
        self.slots[name + ".nanosec"] = (start + 4, 1, "<u4")
        self.buf += b"\0" * 8

    def f64(self, name: str | None, count: int, sequence: bool = False) -> None:
        if sequence:
            self.u32(count)
        if count:
            self.align(8)
        start = len(self.buf)
        if name is not None:
            self.slots[name] = (start, count, "<f8")
        self.buf += b"\0" * (8 * count)

    def header(self, frame_id: str) -> None:
        self.stamp("stamp")
        self.string(frame_id)

    def build(self) -> Layout:
        template = np.frombuffer(bytes(self.buf), np.uint8).copy()
        structural = np.zeros(template.shape, bool)
        for a, b in self.structural:
            structural[a:b] = True
        return Layout(template, structural, dict(self.slots))


def joint_state_layout(frame_id: str, names, n_position: int, n_velocity: int, n_effort: int) -> Layout:
    """Layout of a sensor_msgs/JointState with these strings and array lengths."""
    b = _Builder()
    b.header(frame_id)
    b.u32(len(names))
    for name in names:
        b.string(name)
    b.f64("position", n_position, sequence=True)
    b.f64("velocity", n_velocity, sequence=True)
    b.f64("effort", n_effort, sequence=True)
    return b.build()


def _pose(b: _Builder, prefix: str) -> None:
    b.f64(prefix + "position", 3)
    b.f64(prefix + "orientation", 4)


def pose_stamped_layout(frame_id: str) -> Layout:
    """Layout of a geometry_msgs/PoseStamped."""
    b = _Builder()
    b.header(frame_id)
    _pose(b, "")
    return b.build()


def odometry_layout(frame_id: str, child_frame_id: str) -> Layout:
    """Layout of a nav_msgs/Odometry (the covariances and twist are free bytes)."""
    b = _Builder()
    b.header(frame_id)
    b.string(child_frame_id)
    _pose(b, "")
    b.f64("pose_covariance", COVARIANCE_LEN)
    b.f64("twist", 6)
    b.f64("twist_covariance", COVARIANCE_LEN)
    return b.build()


def imu_layout(frame_id: str) -> Layout:
    """Layout of a sensor_msgs/Imu (every field a slot: element 0 of a covariance marks "not measured")."""
    b = _Builder()
    b.header(frame_id)
    for name, count in (("orientation", 4), ("angular_velocity", 3), ("linear_acceleration", 3)):
        b.f64(name, count)
        b.f64(name + "_covariance", IMU_COVARIANCE_LEN)
    return b.build()


def twist_stamped_layout(frame_id: str) -> Layout:
    """Layout of a geometry_msgs/TwistStamped: the twist slot is [linear x, y, z, angular x, y, z]."""
    b = _Builder()
    b.header(frame_id)
    b.f64("twist", 6)
    return b.build()


def tf_layout(frames) -> Layout:
    """Layout of a tf2_msgs/TFMessage with transforms [(frame_id, child_frame_id), ...]."""
    b = _Builder()
    b.u32(len(frames))
    for k, (frame_id, child) in enumerate(frames):
        b.stamp(f"{k}.stamp")
        b.string(frame_id)
        b.string(child)
        b.f64(f"{k}.position", 3)
        b.f64(f"{k}.orientation", 4)
    return b.build()


# ---------------------------------------------------------------------------------------

def encode_rows(layout: Layout, fields: dict) -> np.ndarray:
    """All messages of one layout: (n, L) uint8, from fields name -> (n,) or (n, k) arrays.

    Fields that are not given stay zero (covariances, twist). A stamp ``name`` is given as
    ``name.sec`` / ``name.nanosec`` integer arrays.
    """
    n = len(next(iter(fields.values())))
    rows = np.tile(layout.template, (n, 1))
    for name, values in fields.items():
        offset, count, dtype = layout.slots[name]
        values = np.asarray(values).astype(dtype).reshape(n, count)
        rows[:, offset:offset + values.itemsize * count] = values.view(np.uint8).reshape(n, -1)
    return rows


def gather_rows(buffer: np.ndarray, starts: np.ndarray, size: int) -> np.ndarray:
    """(n, size) uint8: the bytes buffer[starts[i] : starts[i] + size] for each i."""
    if len(starts) and (starts.min() < 0 or starts.max() + size > buffer.shape[0]):
        raise IndexError("message bytes outside the buffer")
    # A read-only view whose row k is buffer[k : k + size]; indexing its rows copies whole
    # rows (fast) instead of building an (n, size) index array.
    windows = np.lib.stride_tricks.as_strided(buffer, shape=(max(buffer.shape[0] - size + 1, 0), size),
                                              strides=(buffer.strides[0], buffer.strides[0]), writeable=False)
    return windows[starts]


def matches(layout: Layout, rows: np.ndarray) -> np.ndarray:
    """(n,) bool: which rows have the layout's structural bytes."""
    mask = layout.structural
    return (rows[:, mask] == layout.template[mask]).all(axis=1)


def field(layout: Layout, rows: np.ndarray, name: str) -> np.ndarray:
    """(n, count) of the slot's dtype, read from (n, L) rows that match the layout."""
    offset, count, dtype = layout.slots[name]
    width = np.dtype(dtype).itemsize * count
    return np.ascontiguousarray(rows[:, offset:offset + width]).view(dtype).reshape(len(rows), count)
