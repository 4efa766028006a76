"""MCAP (protobuf foxglove schemas, SPEC 7 layout): a frame source and writers.

Layout read and written (the public nuScenes-to-MCAP converter's):
  /CAM_*/image_rect_compressed  foxglove.CompressedImage (jpeg); `timestamp` is each
                                camera's own time (the six images of a keyframe may share
                                a log time)
  /CAM_*/camera_info            foxglove.CameraCalibration (K, P, R row-major, D, model)
  /tf                           foxglove.FrameTransform: map -> base_link (ego pose, over
                                time), base_link -> CAM_* / LIDAR_TOP (calibration)
  /markers/annotations          foxglove.SceneUpdate: one entity per box (id = instance),
                                a cube in frame 'map' (size x = length, y = width);
                                metadata category, attribute, visibility, num_lidar_pts,
                                num_radar_pts, sample_token, optional velocity
                                ('vx,vy,vz' global: used instead of a centre difference)
Topics and frame ids may be upper- or lower-case (newer files). Chunks may be zstd or lz4.

`McapSource(paths)` finds the keyframes (the log times of /markers/annotations, with each
camera's image nearest in time; without annotations, groups of six images within
0.1 s), interpolates the ego pose at
every camera's own timestamp (linear translation, slerp rotation) and builds `lidar2img`
exactly as `NuScenesSource` does, so both give the same frames for the same data.
`can_bus_layout` 'relative' (default) or 'reference' picks the CAN-bus layout
(`common.CAN_BUS_LAYOUTS`); 'reference' takes translation and quaternion of the
map -> base_link message at the keyframe time as given (x, y, z, w reordered to
w, x, y, z; slerped between the neighbouring messages' quaternions when none is exactly
at that time).
Cameras with distortion are rectified to their K in `[i]` (maps precomputed once with
`geometry.project_camera` in the main process).

Reading goes through the data section record by record (`_DataSection`), checking the
chunk CRCs, the data-section CRC and the chunk index against what it finds; the summary
(itself CRC-checked; a damaged one is ignored with a warning) is needed only to go on
after a damaged record length. Images are read again from their chunk in `[i]`.

Errors: truncated or corrupt files, missing calibration, unknown encodings raise
`McapFormatError` naming the file, the topic and the log time (and the byte offset of
the damage). With `allow_truncated=True` only the damaged parts are skipped (a chunk
that fails its CRC, an unreadable record; a truncation ends the file), with a warning:
the keyframes that needed them (an image, an ego pose, a neighbouring annotation's
velocity: `_depends_on_gap`, `_box_velocities`) are dropped or get NaN velocities,
every other keyframe is read as in the intact file, and `frames_lost` says how many
were lost (exact when the file carries the 'bevjax' metadata record with the keyframe
count, else the incomplete and dropped keyframes seen).

Writing: `KeyframeMcapWriter` is the one writer of the layout above (used by
`SceneMcapWriter` for the synthetic world and by `bevjax.data.to_mcap` for nuScenes and
Waymo splits; its 'bevjax' metadata record names the cameras, which `McapSource` then
takes by default); `McapDetectionWriter` writes detections. Zstd chunks, messages in
log-time order, the data-section CRC written; a copied input keeps its metadata and
attachments.
"""

from __future__ import annotations

import bisect
import dataclasses
import glob
import io
import logging
import math
import os
import re
import struct
import zlib
from collections.abc import Iterator, Sequence

import numpy as np
import zstandard
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    ChunkIndex,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk

from bevjax import poses
from bevjax.data.common import (
    ATTRIBUTE_NAMES,
    CAMERA_NAMES,
    CATEGORY_TO_DETECTION,
    CLASS_NAMES,
    DETECTION_TO_CATEGORY,
    LIDAR_NAME,
    MAX_VELOCITY_TIME_DIFF,
    DataFormatError,
    can_bus_in_layout,
    check_can_bus_layout,
    decode_jpeg,
    devkit_velocity,
    global_boxes_to_bev,
)
from bevjax.data.nuscenes import _token

IMAGE_TOPIC = re.compile(r"^/(cam_[a-z_]+)/image_rect_compressed$", re.IGNORECASE)
INFO_TOPIC = re.compile(r"^/(cam_[a-z_]+)/camera_info$", re.IGNORECASE)
TF_TOPIC = "/tf"
ANNOTATION_TOPIC = "/markers/annotations"
DETECTION_TOPIC = "/bevformer/detections"
KEYFRAME_GROUP_WINDOW_NS = 100_000_000  # images of one keyframe lie within 0.1 s
MAX_POSE_EXTRAPOLATION_S = 0.5
# Detection cube colours by class (RGBA in [0, 1]).
CLASS_RGBA = {
    "car": (0.1, 0.3, 0.9, 0.5),
    "truck": (1.0, 0.6, 0.1, 0.5),
    "construction_vehicle": (0.9, 0.85, 0.1, 0.5),
    "bus": (0.8, 0.1, 0.15, 0.5),
    "trailer": (0.5, 0.3, 0.15, 0.5),
    "barrier": (0.1, 0.8, 0.8, 0.5),
    "motorcycle": (0.6, 0.15, 0.7, 0.5),
    "bicycle": (0.1, 0.8, 0.3, 0.5),
    "pedestrian": (1.0, 0.55, 0.7, 0.5),
    "traffic_cone": (1.0, 0.2, 0.0, 0.5),
}


class McapFormatError(DataFormatError):
    """An MCAP file is truncated, corrupt or incomplete; names file, topic and log time."""

    def __init__(self, path: str, topic: str | None, log_time: int | None, what: str):
        self.path, self.topic, self.log_time = path, topic, log_time
        when = "(none)" if log_time is None else str(log_time)
        where = f"topic {topic or '(none)'}, log time {when} ns"
        super().__init__(f"{path}: {what} ({where})")


# ------------------------------------------------------------------ helpers
def _stamp_ns(stamp: Timestamp) -> int:
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)


def _to_stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=int(ns // 1_000_000_000), nanos=int(ns % 1_000_000_000))


def _wxyz(q: Quaternion) -> np.ndarray:
    """`[4]` (w, x, y, z) of a foxglove Quaternion (fields x, y, z, w)."""
    return np.array([q.w, q.x, q.y, q.z], np.float64)


def _quaternion_msg(R: np.ndarray) -> Quaternion:
    """The foxglove Quaternion of a rotation `[3, 3]` (w >= 0)."""
    w, x, y, z = poses.matrix_to_quat(R)
    return Quaternion(x=x, y=y, z=z, w=w)


def _transform_of(msg: FrameTransform) -> np.ndarray:
    """Rigid transform `[4, 4]` (child -> parent) of a FrameTransform."""
    t = msg.translation
    return poses.make_transform(
        poses.quat_to_matrix(_wxyz(msg.rotation)), np.array([t.x, t.y, t.z])
    )


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (w, x, y, z), shortest arc."""
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(1.0, dot))
    return (math.sin((1 - a) * theta) * q0 + math.sin(a * theta) * q1) / math.sin(theta)


def interpolate_quaternion(times_ns: np.ndarray, quaternions: np.ndarray, t_ns: int) -> np.ndarray:
    """Quaternion `[4]` (w, x, y, z) at `t_ns` from sorted samples (`quaternions [P, 4]`).

    The sample itself where one lies exactly at `t_ns` (the first such), else the slerp of
    its neighbours (clamped to the end samples outside the range), as `interpolate_pose`.
    """
    i = int(np.searchsorted(times_ns, t_ns))
    if i < len(times_ns) and times_ns[i] == t_ns:
        return np.array(quaternions[i], np.float64)
    if i == 0 or i == len(times_ns):
        return np.array(quaternions[0 if i == 0 else -1], np.float64)
    t0, t1 = times_ns[i - 1], times_ns[i]
    a = (t_ns - t0) / (t1 - t0)
    return _slerp(np.asarray(quaternions[i - 1], np.float64), np.asarray(quaternions[i]), a)


def interpolate_pose(times_ns: np.ndarray, transforms: np.ndarray, t_ns: int) -> np.ndarray:
    """Pose `[4, 4]` at `t_ns` from sorted samples (`times_ns [P]`, `transforms [P, 4, 4]`).

    Linear in translation, slerp in rotation; clamped to the end poses outside the range.
    """
    i = int(np.searchsorted(times_ns, t_ns))
    if i == 0 or i == len(times_ns):
        return transforms[0 if i == 0 else -1].copy()
    t0, t1 = times_ns[i - 1], times_ns[i]
    a = 0.0 if t1 == t0 else (t_ns - t0) / (t1 - t0)
    if a == 0.0:
        return transforms[i - 1].copy()
    q0 = poses.matrix_to_quat(transforms[i - 1, :3, :3])
    q1 = poses.matrix_to_quat(transforms[i, :3, :3])
    R = poses.quat_to_matrix(_slerp(q0, q1, a))
    t = (1 - a) * transforms[i - 1, :3, 3] + a * transforms[i, :3, 3]
    return poses.make_transform(R, t)


def _camera_name(raw: str) -> str:
    return raw.upper()


# ------------------------------------------------------------------ reading
MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, content length
_FOOTER_TAIL = _RECORD_HEADER.size + 20 + len(MAGIC)  # the Footer record and the magic
_MAX_CHUNK_BYTES = 2**32  # mcap's own limit on a record's size
# Records whose loss loses no message (a lost Schema or Channel loses the messages on it,
# counted one by one).
_RECORDS_WITHOUT_MESSAGES = (
    Opcode.HEADER,
    Opcode.SCHEMA,
    Opcode.CHANNEL,
    Opcode.MESSAGE_INDEX,
    Opcode.ATTACHMENT,
    Opcode.METADATA,
)


def _record_name(opcode: int) -> str:
    try:
        return f"{Opcode(opcode).name.lower()} record"
    except ValueError:
        return f"record of unknown opcode {opcode:#04x}"


def _records_of(opcode: int, body: bytes) -> list[McapRecord]:
    """The records a top-level record holds: a chunk's records (CRC checked), else the
    record itself; [] for records the reader does not use (indexes, unknown opcodes).
    Raises (mcap, zstd, lz4, struct or utf-8 errors) on a damaged record."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.CHUNK:
        chunk = Chunk.read(stream)
        declared = chunk.uncompressed_size
        if chunk.compression == "zstd":
            # A damaged size must not make the decompressor allocate it.
            framed = zstandard.frame_content_size(chunk.data)
            if framed not in (-1, declared):
                raise ValueError(f"chunk says {declared} bytes uncompressed, zstd {framed}")
        if declared > _MAX_CHUNK_BYTES:
            raise ValueError(f"chunk says {declared} bytes uncompressed")
        return breakup_chunk(chunk, validate_crc=True)
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    if opcode == Opcode.ATTACHMENT:
        stored = struct.unpack_from("<I", body, len(body) - 4)[0]
        if stored and zlib.crc32(body[:-4]) != stored:
            raise ValueError("attachment CRC mismatch")
        return [Attachment.read(stream)]
    parse = {
        Opcode.SCHEMA: Schema.read,
        Opcode.CHANNEL: Channel.read,
        Opcode.METADATA: Metadata.read,
    }.get(opcode)
    return [] if parse is None else [parse(stream)]


def _read_tail(f, size: int) -> bytes | None:
    """The Footer record and the trailing magic, None where the file does not end with
    them (a truncated file)."""
    if size < len(MAGIC) + _FOOTER_TAIL:
        return None
    f.seek(size - _FOOTER_TAIL)
    tail = f.read(_FOOTER_TAIL)
    opcode, length = _RECORD_HEADER.unpack_from(tail)
    if tail[-len(MAGIC) :] != MAGIC or opcode != Opcode.FOOTER or length != 20:
        return None
    return tail


class _Summary:
    """What the reader takes from an intact summary section: where it starts (where the
    data section ends), the chunks (offset and log-time range: to go on after a record
    whose length is damaged, and to check each was read), and the schemas and channels
    (for messages whose channel record was in a skipped chunk)."""

    def __init__(self, start: int, chunks: list[tuple[int, int, int]], schemas, channels):
        self.start = start
        self.chunks = sorted(chunks)
        self.chunk_offsets = [offset for offset, _, _ in self.chunks]
        self.schemas, self.channels = schemas, channels

    def next_chunk(self, offset: int) -> int | None:
        """The offset of the first chunk after `offset` (None: there is none)."""
        i = bisect.bisect_right(self.chunk_offsets, offset)
        return self.chunk_offsets[i] if i < len(self.chunk_offsets) else None

    @classmethod
    def read(cls, f, tail: bytes, size: int, path: str) -> _Summary | None:
        """The summary of the file ending with `tail` (`_read_tail`); None without one,
        or when it is damaged (logged: reading needs only the data section)."""
        if struct.unpack_from("<Q", tail, _RECORD_HEADER.size)[0] == 0:
            return None
        try:
            return cls._load(f, tail, size - _FOOTER_TAIL)
        except Exception as e:  # a CRC mismatch; mcap, struct or utf-8 errors
            logging.warning(
                "%s: the summary section (chunk index) is corrupt (%s: %s); reading the "
                "data section without it",
                path,
                type(e).__name__,
                e,
            )
            return None

    @classmethod
    def _load(cls, f, tail: bytes, footer_offset: int) -> _Summary:
        start, _, stored_crc = struct.unpack_from("<QQI", tail, _RECORD_HEADER.size)
        if not len(MAGIC) <= start <= footer_offset:
            raise ValueError(f"the footer's summary_start {start} lies outside the file")
        f.seek(start)
        data = f.read(footer_offset - start)
        # The CRC runs from the summary's start through the footer's summary_offset_start.
        crc = zlib.crc32(tail[: _RECORD_HEADER.size + 16], zlib.crc32(data))
        if stored_crc and crc != stored_crc:
            raise ValueError(f"summary CRC mismatch: stored {stored_crc}, computed {crc}")
        chunks, schemas, channels = [], {}, {}
        pos = 0
        while pos < len(data):
            opcode, length = _RECORD_HEADER.unpack_from(data, pos)
            body = data[pos + _RECORD_HEADER.size : pos + _RECORD_HEADER.size + length]
            if len(body) != length:
                raise ValueError(f"the record at byte {start + pos} runs past the summary")
            stream = ReadDataStream(io.BytesIO(body))
            if opcode == Opcode.CHUNK_INDEX:
                index = ChunkIndex.read(stream)
                chunks.append(
                    (index.chunk_start_offset, index.message_start_time, index.message_end_time)
                )
            elif opcode == Opcode.SCHEMA:
                schema = Schema.read(stream)
                schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel = Channel.read(stream)
                channels[channel.id] = channel
            pos += _RECORD_HEADER.size + length
        return cls(start, chunks, schemas, channels)


class _DataSection:
    """The records of an MCAP file's data section, in file order, chunks opened.

    Iterating yields `(position, record)` for every Message, Metadata and Attachment
    record; position = (file offset of the top-level record, index among the chunk's
    records; 0 outside a chunk), what `_read_messages` reads a message again from.
    `schemas` / `channels` (by id) hold those seen so far; a message is yielded only once
    its channel is known.

    The framing is read record by record (so one damaged record never garbles the rest)
    and checked: chunk CRCs, the data-section CRC, a Data End or Footer record only where
    the data section ends, every chunk of the chunk index read. A damaged record, a
    message on an unknown channel or a file that ends before the Data End record raise
    McapFormatError naming the file, the byte offset and the last message read (topic,
    log time). With `allow_truncated` the damaged record is skipped instead, described
    in `damage` with the log times around it in `gaps`, and reading goes on: with the
    next record, or, after a record whose length is damaged, with the next chunk the
    summary's chunk index lists; a truncated file ends.
    """

    def __init__(self, f, path: str, allow_truncated: bool):
        self.f, self.path, self.allow_truncated = f, path, allow_truncated
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.damage: list[str] = []
        # (start, end) log times (ns) around each skipped part: the last message before
        # it and the first after; `open_gap` is the start of one no message has followed.
        self.gaps: list[tuple[float, float]] = []
        self.open_gap: float | None = None
        self.skipped_messages = 0  # whose channel or schema was in a skipped record
        self.last_topic: str | None = None
        self.last_time: int | None = None

    def _damaged(self, offset: int, what: str, *, messages_lost: bool = True) -> None:
        """Raise, or (allow_truncated) note the damage, and a gap in log time when
        messages may have been lost with it (a chunk, a message, unreadable framing)."""
        if not self.allow_truncated:
            where = "after this message" if self.last_topic else "before the first message"
            raise McapFormatError(
                self.path,
                self.last_topic,
                self.last_time,
                f"truncated or corrupt at byte {offset}, {where}: {what}",
            )
        self.damage.append(f"byte {offset}: {what}")
        if messages_lost and self.open_gap is None:
            self.open_gap = -math.inf if self.last_time is None else self.last_time

    def __iter__(self) -> Iterator[tuple[tuple[int, int], McapRecord]]:
        f = self.f
        size = os.fstat(f.fileno()).st_size
        f.seek(0)
        magic = f.read(len(MAGIC))
        if magic != MAGIC:
            raise McapFormatError(
                self.path, None, None, f"not an MCAP file (it starts with {magic!r})"
            )
        tail = _read_tail(f, size)
        summary = None if tail is None else _Summary.read(f, tail, size, self.path)
        # Where the data section ends, when the file says so reliably.
        data_end = summary.start if summary else None
        if tail is not None and struct.unpack_from("<Q", tail, _RECORD_HEADER.size)[0] == 0:
            data_end = size - _FOOTER_TAIL
        crc: int | None = zlib.crc32(magic)  # None once bytes were skipped
        chunks_read: set[int] = set()
        offset = len(MAGIC)
        while True:
            f.seek(offset)
            header = f.read(_RECORD_HEADER.size)
            if len(header) < _RECORD_HEADER.size:
                self._damaged(offset, "the file ends before the data section does")
                return
            opcode, length = _RECORD_HEADER.unpack(header)
            end = offset + _RECORD_HEADER.size + length
            if end > size:
                resume = summary.next_chunk(offset) if summary else None
                self._damaged(
                    offset,
                    f"a record (opcode {opcode:#04x}) of {length} bytes runs past the end "
                    f"of the file ({size} bytes)"
                    + ("" if resume is None else f"; going on at the chunk at byte {resume}"),
                )
                if resume is None:
                    return
                chunks_read.update(o for o in summary.chunk_offsets if offset <= o < resume)
                offset, crc = resume, None
                continue
            body = f.read(length)
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                expected_end = data_end if opcode == Opcode.DATA_END else size - len(MAGIC)
                if expected_end is None or end == expected_end:
                    if opcode == Opcode.DATA_END and len(body) >= 4:
                        self._check_chunks(summary, chunks_read)
                        self._check_crc(offset, struct.unpack_from("<I", body)[0], crc)
                    return
                # A damaged opcode (a chunk's 0x06 with one bit flipped is a footer's 0x02).
                self._damaged(
                    offset,
                    f"a {_record_name(opcode)} in the middle of the data section (it ends at "
                    f"byte {end}, the data section at byte {expected_end})",
                )
                offset = end
                continue
            if crc is not None:
                crc = zlib.crc32(body, zlib.crc32(header, crc))
            if opcode == Opcode.CHUNK:
                chunks_read.add(offset)
            try:
                records = _records_of(opcode, body)
            except Exception as e:  # mcap, zstd, lz4, struct or utf-8 errors
                self._damaged(
                    offset,
                    f"corrupt {_record_name(opcode)}: {type(e).__name__}: {e}",
                    messages_lost=opcode not in _RECORDS_WITHOUT_MESSAGES,
                )
                records = []
            for index, record in enumerate(records):
                if isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Channel):
                    self.channels[record.id] = record
                elif not isinstance(record, Message) or self._known_channel(record, summary):
                    yield (offset, index), record
            offset = end

    def _check_chunks(self, summary: _Summary | None, chunks_read: set[int]) -> None:
        """Every chunk the chunk index lists was read (or skipped as damaged): a chunk
        whose opcode is damaged reads as a record of unknown type, which is skipped."""
        if summary is None:
            return
        for offset, start, end in summary.chunks:
            if offset not in chunks_read:
                self._damaged(
                    offset,
                    "the chunk index lists a chunk here that the data section does not hold",
                    messages_lost=False,
                )
                self.gaps.append((start, end))

    def _known_channel(self, message: Message, summary: _Summary | None) -> bool:
        """Whether `message`'s channel and schema are known (from the summary where the
        data section has not given them): if not, a skipped message after damage, an
        error naming the channel before."""
        channel = self.channels.get(message.channel_id)
        if channel is None and summary is not None:
            channel = summary.channels.get(message.channel_id)
        schema_id = 0 if channel is None else channel.schema_id
        if schema_id and schema_id not in self.schemas and summary is not None:
            if schema_id in summary.schemas:
                self.schemas[schema_id] = summary.schemas[schema_id]
        if channel is not None:
            self.channels[channel.id] = channel
        if channel is None or (schema_id and schema_id not in self.schemas):
            if self.damage:  # defined in a skipped record
                self.skipped_messages += 1
                self.gaps.append((message.log_time, message.log_time))
                return False
            if channel is None:
                raise McapFormatError(
                    self.path,
                    None,
                    message.log_time,
                    f"message on unknown channel {message.channel_id}",
                )
        self.last_topic, self.last_time = channel.topic, message.log_time
        if self.open_gap is not None:  # files need not be in log-time order
            start, self.open_gap = self.open_gap, None
            self.gaps.append((min(start, message.log_time), max(start, message.log_time)))
        return True

    def _check_crc(self, offset: int, stored: int, computed: int | None) -> None:
        """The Data End record's CRC of the data section (the magic, header and every
        record before it, as the mcap library computes it); 0 means none was written."""
        if stored and computed is not None and not self.damage and stored != computed:
            self._damaged(
                offset,
                f"data section CRC mismatch (stored {stored}, computed {computed}): a record "
                "outside the chunks is damaged",
                messages_lost=False,
            )


def _read_messages(path: str, positions: Sequence[tuple[int, int]]) -> dict:
    """The messages at `positions` (from `_DataSection`) of the file: {position:
    Message}. Each chunk holding some is read (and CRC-checked) once."""
    messages = {}
    with open(path, "rb") as f:
        for offset in sorted({offset for offset, _ in positions}):
            f.seek(offset)
            opcode, length = _RECORD_HEADER.unpack(f.read(_RECORD_HEADER.size))
            records = _records_of(opcode, f.read(length))
            for position in positions:
                if position[0] == offset:
                    messages[position] = records[position[1]]
    return messages


def _keyframe_count(metadata: Metadata) -> int | None:
    """The keyframe count the 'bevjax' metadata record gives (None: none or unreadable)."""
    try:
        return int(metadata.metadata.get("keyframes", "0")) or None
    except ValueError:
        return None


class _FileScan:
    """Everything of one MCAP file but the image bytes.

    `images[cam]` holds (log time, camera timestamp, position of the message in the
    file); `McapSource[i]` reads the bytes again (`_read_images`).
    `damage` lists what `allow_truncated` skipped (see `_DataSection`).
    """

    def __init__(self, path: str, allow_truncated: bool, cameras: Sequence[str] | None):
        self.path = path
        self.images: dict[str, list[tuple[int, int, tuple[int, int]]]] = {
            c: [] for c in cameras or ()
        }
        self.calibration: dict[str, tuple[int, CameraCalibration]] = {}
        self.static_tf: dict[str, np.ndarray] = {}
        self.ego_times: list[int] = []
        self.ego_poses: list[np.ndarray] = []
        self.ego_quaternions: list[np.ndarray] = []  # [4] w, x, y, z
        self.annotations: dict[int, list] = {}
        self.expected_keyframes: int | None = None
        self.named_cameras: tuple[str, ...] = ()  # the 'bevjax' record's, in order
        cameras = None if cameras is None else set(cameras)
        with open(path, "rb") as f:
            section = _DataSection(f, path, allow_truncated)
            for position, record in section:
                if isinstance(record, Metadata) and record.name == "bevjax":
                    self.expected_keyframes = _keyframe_count(record)
                    named = record.metadata.get("cameras", "")
                    self.named_cameras = tuple(c.upper() for c in named.split(",") if c)
                elif isinstance(record, Message):
                    channel = section.channels[record.channel_id]
                    schema = section.schemas.get(channel.schema_id)
                    self._message(channel.topic, schema, record, position, cameras)
        self.damage = section.damage
        self.gaps = section.gaps + (
            [] if section.open_gap is None else [(section.open_gap, math.inf)]
        )
        if section.skipped_messages:
            self.damage.append(
                f"{section.skipped_messages} messages whose channel or schema was in a "
                "skipped record"
            )

    def _message(self, topic: str, schema, record, position, cameras: set[str] | None) -> None:
        path, log_time = self.path, record.log_time

        def parse(cls):
            if (
                schema is None
                or schema.encoding != "protobuf"
                or schema.name != cls.DESCRIPTOR.full_name
            ):
                got = None if schema is None else f"{schema.encoding}:{schema.name}"
                raise McapFormatError(
                    path,
                    topic,
                    log_time,
                    f"unknown encoding {got}; expected protobuf {cls.DESCRIPTOR.full_name}",
                )
            msg = cls()
            try:
                msg.ParseFromString(record.data)
            except Exception as e:
                raise McapFormatError(
                    path, topic, log_time, f"corrupt {cls.DESCRIPTOR.full_name}"
                ) from e
            return msg

        m = IMAGE_TOPIC.match(topic)
        if m and (cameras is None or _camera_name(m.group(1)) in cameras):
            msg = parse(CompressedImage)
            if msg.format.lower() not in ("jpeg", "jpg", "png"):
                raise McapFormatError(path, topic, log_time, f"unknown image format {msg.format!r}")
            stamp = _stamp_ns(msg.timestamp) if msg.HasField("timestamp") else log_time
            self.images.setdefault(_camera_name(m.group(1)), []).append((log_time, stamp, position))
            return
        m = INFO_TOPIC.match(topic)
        if m and (cameras is None or _camera_name(m.group(1)) in cameras):
            self.calibration.setdefault(
                _camera_name(m.group(1)), (log_time, parse(CameraCalibration))
            )
            return
        if topic.lower() == TF_TOPIC:
            msg = parse(FrameTransform)
            parent, child = msg.parent_frame_id.lower(), msg.child_frame_id
            if parent == "map" and child.lower() == "base_link":
                stamp = _stamp_ns(msg.timestamp) if msg.HasField("timestamp") else log_time
                self.ego_times.append(stamp)
                self.ego_poses.append(_transform_of(msg))
                self.ego_quaternions.append(_wxyz(msg.rotation))
            elif parent == "base_link":
                self.static_tf.setdefault(child.upper(), _transform_of(msg))
            return
        if topic.lower() == ANNOTATION_TOPIC:
            self.annotations.setdefault(log_time, []).append(parse(SceneUpdate))


class McapSource:
    """Random-access keyframes from MCAP files (one scene per file): `len`, `[i]`.

    Args:
      paths: a file, a directory (all `*.mcap` in it, sorted) or a list of files; the
        file's position is its `scene_id`.
      bev_frame: 'ego' (base_link at the keyframe time) or 'lidar' (needs base_link ->
        LIDAR_TOP on /tf).
      allow_truncated: skip the damaged parts of a file, keeping every keyframe that
        does not depend on them (see the module docstring).
      cameras: camera names (upper case) in the order of the frame's camera axis; None:
        those the first file's 'bevjax' metadata record names (files bevjax writes, e.g.
        the five Waymo cameras of `to_mcap`), else the six nuScenes cameras. Cameras of
        different image sizes are zero-padded at the bottom / right to the largest (which
        moves no pixel, so lidar2img holds), as `WaymoSource` does.
      can_bus_layout: 'relative' (bevjax) or 'reference' (the official absolute pose;
        see the module docstring).
    """

    def __init__(
        self,
        paths: str | Sequence[str],
        bev_frame: str = "ego",
        allow_truncated: bool = False,
        cameras: Sequence[str] | None = None,
        can_bus_layout: str = "relative",
    ):
        if bev_frame not in ("ego", "lidar"):
            raise ValueError(f"bev_frame must be 'ego' or 'lidar', got {bev_frame!r}")
        self.can_bus_layout = check_can_bus_layout(can_bus_layout)
        if isinstance(paths, (str, os.PathLike)):
            paths = (
                sorted(glob.glob(os.path.join(paths, "*.mcap")))
                if os.path.isdir(paths)
                else [paths]
            )
        if not paths:
            raise DataFormatError("McapSource: no MCAP files given (or none in the directory)")
        self.paths = [str(p) for p in paths]
        self.cameras: tuple[str, ...] | None = None if cameras is None else tuple(cameras)
        self.bev_frame = bev_frame
        self.frames_lost = 0
        self.truncation_errors: dict[str, str] = {}
        self._frames: list[dict] = []
        self._rectify: dict[tuple[int, int], np.ndarray] = {}
        for scene_id, path in enumerate(self.paths):
            if not os.path.isfile(path):
                raise DataFormatError(f"missing MCAP file {path}")
            self._frames.extend(self._index_file(scene_id, path, allow_truncated))
        if self._frames:
            can_bus = can_bus_in_layout(
                self.can_bus_layout,
                bev2global=np.stack([f["bev2global"] for f in self._frames]),
                timestamps=np.asarray([f["timestamp"] for f in self._frames]),
                scene_ids=np.asarray([f["scene_id"] for f in self._frames]),
                ego_translations=np.stack([f["ego_translation"] for f in self._frames]),
                ego_quaternions_wxyz=np.stack([f["_ego_quaternion"] for f in self._frames]),
            )
            for f, c in zip(self._frames, can_bus, strict=True):
                f["can_bus"] = c
        self.scene_ids = np.asarray([f["scene_id"] for f in self._frames], np.int32)
        self.timestamps = np.asarray([f["timestamp"] for f in self._frames], np.float64)
        self.sample_tokens = [f["sample_token"] for f in self._frames]

    def __len__(self) -> int:
        return len(self._frames)

    def _index_file(self, scene_id: int, path: str, allow_truncated: bool) -> list[dict]:
        """The frames of one file (no `can_bus` yet), in time order.

        Also records the file's truncation (`truncation_errors`, `frames_lost`) and the
        rectification maps of its distorted cameras (`_rectify`).
        """
        scan = _FileScan(path, allow_truncated, self.cameras)
        if self.cameras is None:
            self.cameras = scan.named_cameras or CAMERA_NAMES
        for cam in self.cameras:
            scan.images.setdefault(cam, [])
        groups = self._keyframe_groups(scan)
        if not groups:
            return []
        _check_streams(scan, self.cameras, self.bev_frame)
        ego = _EgoTrajectory(scan)
        intrinsics = self._intrinsics(scene_id, scan)
        lidar2ego = scan.static_tf.get(LIDAR_NAME, np.eye(4))
        boxes_at, tracks, tokens_at = _boxes_and_tracks(scan)
        instance_ids = {name: i for i, name in enumerate(tracks)}
        image_hw = [
            (scan.calibration[c][1].height, scan.calibration[c][1].width) for c in self.cameras
        ]
        frames = []
        first_time = groups[0]["log_time"]
        for g in groups:
            t_key = g["log_time"]
            ego2global_key, bev2global, lidar2img = self._camera_geometry(
                g, ego, lidar2ego, intrinsics, scan.static_tf
            )
            boxes = boxes_at[t_key]
            gt = _ground_truth(
                boxes, _box_velocities(boxes, tracks, t_key, scan.gaps), bev2global, instance_ids
            )
            token = tokens_at.get(t_key)
            frames.append(
                {
                    "lidar2img": lidar2img.astype(np.float32),
                    "bev2global": bev2global,
                    "timestamp": np.float64((t_key - first_time) * 1e-9),
                    "scene_id": np.int32(scene_id),
                    "sample_token": token or f"{os.path.basename(path)}@{t_key}",
                    "ego_translation": ego2global_key[:3, 3].copy(),
                    "log_time_ns": np.int64(t_key),
                    "_ego_quaternion": ego.quaternion_at(t_key),
                    **gt,
                    "_path": path,
                    "_images": g["images"],
                    "_image_hw": list(image_hw),
                }
            )
        return frames

    def _keyframe_groups(self, scan: _FileScan) -> list[dict]:
        """The file's complete keyframes (see `_keyframes_at`, `_group_keyframes`).

        Parts skipped as damaged (`allow_truncated`) also drop the keyframes that
        depended on them (`_depends_on_gap`: an image or an ego pose may have been
        there), add to `truncation_errors` and `frames_lost`, and are logged.
        """
        if scan.annotations:
            groups, incomplete = _keyframes_at(sorted(scan.annotations), scan.images, self.cameras)
        else:
            groups, incomplete = _group_keyframes(scan.images, self.cameras)
        if scan.damage:
            ego_times = np.sort(np.asarray(scan.ego_times, np.int64))
            kept = [g for g in groups if not _depends_on_gap(g, ego_times, scan.gaps)]
            self.truncation_errors[scan.path] = "; ".join(scan.damage)
            lost = (
                incomplete + len(groups) - len(kept)
                if scan.expected_keyframes is None
                else scan.expected_keyframes - len(kept)
            )
            lost = max(0, lost)
            self.frames_lost += lost
            logging.warning(
                "%s: skipped what is damaged (%s): kept %d complete keyframes, lost %d",
                scan.path,
                self.truncation_errors[scan.path],
                len(kept),
                lost,
            )
            groups = kept
        return groups

    def _intrinsics(self, scene_id: int, scan: _FileScan) -> list[np.ndarray]:
        """`K [3, 3]` of each camera; a distorted camera's rectification map goes to
        `_rectify[(scene_id, camera index)]`."""
        intrinsics = []
        for c, cam in enumerate(self.cameras):
            info_time, info = scan.calibration[cam]
            if len(info.K) != 9:
                raise McapFormatError(
                    scan.path,
                    f"/{cam}/camera_info",
                    info_time,
                    f"K has {len(info.K)} values, expected 9",
                )
            K = np.asarray(info.K, np.float64).reshape(3, 3)
            intrinsics.append(K)
            model = info.distortion_model or "pinhole"
            D = np.asarray(info.D, np.float64)
            if model not in ("pinhole", "") and np.any(D != 0):
                self._rectify[(scene_id, c)] = _rectification_map(
                    K, D, model, (info.height, info.width)
                )
        return intrinsics

    def _camera_geometry(
        self,
        group: dict,
        ego: _EgoTrajectory,
        lidar2ego: np.ndarray,
        intrinsics: list[np.ndarray],
        static_tf: dict[str, np.ndarray],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ego2global `[4, 4]` and bev2global `[4, 4]` at the keyframe time, lidar2img
        `[N, 4, 4] float64`), each camera through the ego pose at its own timestamp."""
        t_key = group["log_time"]
        ego2global_key = ego.pose_at(t_key, TF_TOPIC)
        bev2global = ego2global_key @ lidar2ego if self.bev_frame == "lidar" else ego2global_key
        global2bev = poses.invert_transform(bev2global)
        lidar2img = []
        for c, cam in enumerate(self.cameras):
            stamp = group["stamps"][cam]
            cam2bev = (
                global2bev @ ego.pose_at(stamp, f"/{cam}/image_rect_compressed") @ static_tf[cam]
            )
            lidar2img.append(poses.lidar2img_from_calibration(intrinsics[c], cam2bev))
        return ego2global_key, bev2global, np.stack(lidar2img)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self._frames):
            raise IndexError(f"frame index {index} out of range [0, {len(self._frames)})")
        meta = self._frames[index]
        payloads = _read_images(meta["_path"], meta["_images"])
        images = []
        for c, cam in enumerate(self.cameras):
            log_time, _, data = payloads[cam]
            hw = meta["_image_hw"][c]
            name = f"{meta['_path']} (topic /{cam}/image_rect_compressed, log time {log_time} ns)"
            try:
                image = decode_jpeg(data, name=name, expected_hw=hw if all(hw) else None)
            except DataFormatError as e:
                raise McapFormatError(
                    meta["_path"], f"/{cam}/image_rect_compressed", log_time, str(e)
                ) from e
            remap = self._rectify.get((int(meta["scene_id"]), c))
            if remap is not None:
                import cv2

                image = cv2.remap(image, remap[..., 0], remap[..., 1], cv2.INTER_LINEAR)
            images.append(image)
        frame = {k: v for k, v in meta.items() if not k.startswith("_")}
        height, width = max(i.shape[0] for i in images), max(i.shape[1] for i in images)
        stacked = np.zeros((len(images), height, width, 3), np.uint8)
        for c, image in enumerate(images):  # bottom / right zero padding moves no pixel
            stacked[c, : image.shape[0], : image.shape[1]] = image
        frame["images"] = stacked
        return frame


def _check_streams(scan: _FileScan, cameras: Sequence[str], bev_frame: str) -> None:
    """Raise unless the file has every camera's calibration and base_link transform, ego
    poses, and (for the LiDAR BEV frame) base_link -> LIDAR_TOP."""
    missing = []
    for cam in cameras:
        if cam not in scan.calibration:
            missing.append((f"/{cam}/camera_info", f"missing calibration of {cam}"))
        if cam not in scan.static_tf:
            missing.append((TF_TOPIC, f"missing transform base_link -> {cam}"))
    if not scan.ego_times:
        missing.append((TF_TOPIC, "no ego pose (map -> base_link) transforms"))
    if bev_frame == "lidar" and LIDAR_NAME not in scan.static_tf:
        missing.append((TF_TOPIC, f"missing transform base_link -> {LIDAR_NAME}"))
    if missing:
        topic, what = missing[0]
        if scan.damage:
            what += f" (it may have been in what was skipped as damaged: {scan.damage[0]})"
        raise McapFormatError(scan.path, topic, None, what)


class _EgoTrajectory:
    """The map -> base_link messages of one file, sorted by time (stable).

    `times [P] int64` ns, `ego2global [P, 4, 4]`, `quaternions [P, 4]` (w, x, y, z, as given).
    """

    def __init__(self, scan: _FileScan):
        self.path = scan.path
        order = np.argsort(scan.ego_times, kind="stable")
        self.times = np.asarray(scan.ego_times, np.int64)[order]
        self.ego2global = np.stack(scan.ego_poses)[order]
        self.quaternions = np.asarray(scan.ego_quaternions, np.float64)[order]

    def pose_at(self, t_ns: int, topic: str) -> np.ndarray:
        """Ego pose `[4, 4]` at `t_ns` (`interpolate_pose`); raises (naming `topic`) more
        than MAX_POSE_EXTRAPOLATION_S outside the messages' time range."""
        if (
            t_ns < self.times[0] - MAX_POSE_EXTRAPOLATION_S * 1e9
            or t_ns > self.times[-1] + MAX_POSE_EXTRAPOLATION_S * 1e9
        ):
            raise McapFormatError(self.path, topic, t_ns, "no ego pose on /tf near this time")
        return interpolate_pose(self.times, self.ego2global, t_ns)

    def quaternion_at(self, t_ns: int) -> np.ndarray:
        """Ego quaternion `[4]` (w, x, y, z) at `t_ns` (`interpolate_quaternion`)."""
        return interpolate_quaternion(self.times, self.quaternions, t_ns)


def _boxes_and_tracks(
    scan: _FileScan,
) -> tuple[dict[int, list[dict]], dict[str, list[tuple[int, np.ndarray]]], dict[int, str]]:
    """Boxes (`_entity_boxes`) by annotation log time, each instance's track: (log
    time, global translation `[3]`) at the annotation times that have it, in time order
    (every annotation counts, as in the nuScenes tables, with or without its images),
    and the sample token by log time (the first entity's that names one, whatever its
    category)."""
    boxes_at: dict[int, list[dict]] = {}
    tracks: dict[str, list[tuple[int, np.ndarray]]] = {}
    tokens_at: dict[int, str] = {}
    for t in sorted(scan.annotations):
        boxes = []
        for update in scan.annotations[t]:
            for entity in update.entities:
                try:
                    boxes.extend(_entity_boxes(entity))
                except ValueError as e:
                    raise McapFormatError(scan.path, ANNOTATION_TOPIC, t, str(e)) from None
                token = next((kv.value for kv in entity.metadata if kv.key == "sample_token"), "")
                if token:
                    tokens_at.setdefault(t, token)
        boxes_at[t] = boxes
        for b in boxes:
            tracks.setdefault(b["instance"], []).append((t, b["translation"]))
    return boxes_at, tracks, tokens_at


def _box_velocities(
    boxes: list[dict],
    tracks: dict[str, list[tuple[int, np.ndarray]]],
    t_key: int,
    gaps: Sequence[tuple[float, float]] = (),
) -> np.ndarray:
    """Devkit velocities `[M, 3]` (global; NaN where unknown) of the keyframe's boxes, from
    each instance's neighbouring annotations on its track; a box whose entity gives its
    velocity (metadata 'velocity', e.g. Waymo's measured speed) keeps that.

    Unknown too where a neighbour may be in one of `gaps` (log times around what was
    skipped as damaged): one between the box and the neighbour on its track, or within
    the devkit's reach where the track has none, would have given another velocity.
    """
    reach = int(2 * MAX_VELOCITY_TIME_DIFF * 1e9)

    def clear(lo: float, hi: float) -> bool:
        return not any(start < hi and lo < end for start, end in gaps)

    velocity = np.zeros((len(boxes), 3))
    for k, b in enumerate(boxes):
        if b["velocity"] is not None:
            velocity[k] = b["velocity"]
            continue
        track = tracks[b["instance"]]
        j = next(i for i, (t, _) in enumerate(track) if t == t_key)
        first = track[j - 1] if j > 0 else track[j]
        last = track[j + 1] if j + 1 < len(track) else track[j]
        known = clear(first[0] if j > 0 else t_key - reach, t_key) and clear(
            t_key, last[0] if j + 1 < len(track) else t_key + reach
        )
        velocity[k] = (
            devkit_velocity(
                [first[1], last[1]],
                [first[0] * 1e-9, last[0] * 1e-9],
                j > 0,
                j + 1 < len(track),
            )
            if known
            else np.nan
        )
    return velocity


def _ground_truth(
    boxes: list[dict], velocity: np.ndarray, bev2global: np.ndarray, instance_ids: dict
) -> dict:
    """The `gt_*` arrays of a frame: `gt_boxes [M, 9] float32` in the BEV frame of
    `bev2global`, `gt_labels` / `gt_attrs` / `gt_visibility` / `gt_num_pts` /
    `gt_instance [M] int32` (instance: index of the entity id in the file)."""
    m = len(boxes)

    def column(key: str) -> np.ndarray:
        return np.asarray([b[key] for b in boxes], np.int32).reshape(m)

    gt = global_boxes_to_bev(
        np.asarray([b["translation"] for b in boxes]).reshape(m, 3),
        np.asarray([b["size_wlh"] for b in boxes]).reshape(m, 3),
        np.asarray([b["rotation"] for b in boxes]).reshape(m, 3, 3),
        velocity,
        bev2global,
    )
    return {
        "gt_boxes": gt.astype(np.float32),
        "gt_labels": column("label"),
        "gt_attrs": column("attribute"),
        "gt_visibility": column("visibility"),
        "gt_num_pts": column("num_pts"),
        "gt_instance": np.asarray([instance_ids[b["instance"]] for b in boxes], np.int32).reshape(
            m
        ),
    }


def _read_images(path: str, wanted: dict) -> dict:
    """Read the images of one keyframe again.

    `wanted[cam] = (log time, camera timestamp, position)` -> `(log time, timestamp,
    bytes)`, position as `_DataSection` yields it.
    """
    try:
        messages = _read_messages(path, [position for _, _, position in wanted.values()])
    except Exception as e:  # the file changed or broke since it was indexed
        start = min(lt for lt, _, _ in wanted.values())
        raise McapFormatError(path, None, start, f"cannot re-read keyframe images: {e}") from e
    found = {}
    for cam, (log_time, stamp, position) in wanted.items():
        topic = f"/{cam}/image_rect_compressed"
        message = messages.get(position)
        if not isinstance(message, Message) or message.log_time != log_time:
            raise McapFormatError(path, topic, log_time, "image message not found when re-reading")
        msg = CompressedImage()
        try:
            msg.ParseFromString(message.data)
        except Exception as e:
            raise McapFormatError(path, topic, log_time, "corrupt foxglove.CompressedImage") from e
        found[cam] = (log_time, stamp, bytes(msg.data))
    return found


def _keyframes_at(
    times: Sequence[int], images: dict, cameras: Sequence[str]
) -> tuple[list[dict], int]:
    """Keyframes at the annotation times: per camera the image whose own timestamp is
    nearest (within 0.1 s). Files with 12 Hz sweeps have annotations only at keyframes.

    Returns (complete keyframes in time order, number of annotation times lacking a camera).
    """
    stamps = {cam: np.asarray([s for _, s, _ in images[cam]], np.int64) for cam in cameras}
    groups, incomplete = [], 0
    for t in times:
        group = {"log_time": int(t), "stamps": {}, "images": {}}
        for cam in cameras:
            if len(stamps[cam]) == 0:
                break
            k = int(np.argmin(np.abs(stamps[cam] - t)))
            if abs(int(stamps[cam][k]) - t) > KEYFRAME_GROUP_WINDOW_NS:
                break
            group["stamps"][cam] = int(stamps[cam][k])
            group["images"][cam] = images[cam][k]
        if len(group["stamps"]) == len(cameras):
            groups.append(group)
        else:
            incomplete += 1
    return groups, incomplete


def _depends_on_gap(group: dict, ego_times: np.ndarray, gaps: Sequence[tuple]) -> bool:
    """Whether keyframe `group` may have lost data in one of `gaps` ((start, end) log
    times around a skipped part): its images' search window (KEYFRAME_GROUP_WINDOW_NS
    around its time), or the pair of ego poses (`ego_times [P]`, sorted) an ego pose it
    needs is interpolated between, overlaps one. Such a keyframe would look complete
    but with another image or a pose interpolated across the gap."""
    t_key = group["log_time"]
    lo, hi = t_key - KEYFRAME_GROUP_WINDOW_NS, t_key + KEYFRAME_GROUP_WINDOW_NS
    if len(ego_times):
        for t in (t_key, *group["stamps"].values()):
            i = int(np.searchsorted(ego_times, t))
            lo = min(lo, int(ego_times[max(i - 1, 0)]))
            hi = max(hi, int(ego_times[min(i, len(ego_times) - 1)]))
    return any(start < hi and lo < end for start, end in gaps)


def _group_keyframes(images: dict, cameras: Sequence[str]) -> tuple[list[dict], int]:
    """Group camera images into keyframes (one per camera, log times within 0.1 s).

    Returns (complete groups in time order, number of incomplete groups).
    """
    events = sorted((lt, cam, stamp, data) for cam in cameras for lt, stamp, data in images[cam])
    groups, incomplete, current = [], 0, None
    for log_time, cam, stamp, data in events:
        if current is not None and (
            cam in current["stamps"] or log_time - current["log_time"] > KEYFRAME_GROUP_WINDOW_NS
        ):
            if len(current["stamps"]) == len(cameras):
                groups.append(current)
            else:
                incomplete += 1
            current = None
        if current is None:
            current = {"log_time": log_time, "stamps": {}, "images": {}}
        current["stamps"][cam] = stamp
        current["images"][cam] = (log_time, stamp, data)
    if current is not None:
        if len(current["stamps"]) == len(cameras):
            groups.append(current)
        else:
            incomplete += 1
    return groups, incomplete


def _entity_boxes(entity: SceneEntity) -> list[dict]:
    meta = {kv.key: kv.value for kv in entity.metadata}
    name = meta.get("detection_name") or CATEGORY_TO_DETECTION.get(meta.get("category", ""))
    if name not in CLASS_NAMES:
        return []
    attr = meta.get("attribute", "")
    velocity = None
    if meta.get("velocity"):
        try:
            velocity = np.array([float(v) for v in meta["velocity"].split(",")], np.float64)
        except ValueError:
            velocity = np.zeros(0)
        if velocity.shape != (3,):
            raise ValueError(
                f"annotation {entity.id!r} has velocity {meta['velocity']!r}, expected three "
                "comma-separated numbers (vx, vy, vz global)"
            )
    out = []
    for cube in entity.cubes:
        p, s = cube.pose.position, cube.size
        out.append(
            {
                "instance": entity.id,
                "label": CLASS_NAMES.index(name),
                "translation": np.array([p.x, p.y, p.z], np.float64),
                "size_wlh": np.array([s.y, s.x, s.z], np.float64),
                "rotation": poses.quat_to_matrix(_wxyz(cube.pose.orientation)),
                "attribute": ATTRIBUTE_NAMES.index(attr) if attr in ATTRIBUTE_NAMES else -1,
                "visibility": int(meta.get("visibility", "0") or 0),
                "num_pts": int(meta.get("num_lidar_pts", "0") or 0)
                + int(meta.get("num_radar_pts", "0") or 0),
                "sample_token": meta.get("sample_token", ""),
                "velocity": velocity,
            }
        )
    return out


def _rectification_map(K: np.ndarray, D: np.ndarray, model: str, hw: tuple[int, int]) -> np.ndarray:
    """`[H, W, 2] float32` source pixel of every pixel of the rectified (pinhole K) image."""
    import jax

    from bevjax import geometry

    h, w = hw
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], -1) @ np.linalg.inv(K).T
    pixels, _ = jax.jit(geometry.project_camera, static_argnums=3)(rays, K, D, model)
    return np.asarray(pixels, np.float32).reshape(h, w, 2)


# ------------------------------------------------------------------ writing
class _RawWriter:
    """An mcap Writer with protobuf schemas and channels registered on first use."""

    def __init__(self, path: str, chunk_size: int = 256 * 1024):
        from mcap.writer import CompressionType, Writer

        self._file = open(path, "wb")  # noqa: SIM115
        self.writer = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
            enable_data_crcs=True,  # the Data End record's CRC of the data section
        )
        self.writer.start(profile="", library="bevjax")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def write(self, topic: str, message, log_time: int) -> None:
        from mcap_protobuf.schema import register_schema

        name = type(message).DESCRIPTOR.full_name
        if topic not in self._channels:
            if name not in self._schemas:
                self._schemas[name] = register_schema(self.writer, type(message))
            self._channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=self._schemas[name]
            )
        self.writer.add_message(
            channel_id=self._channels[topic],
            log_time=int(log_time),
            data=message.SerializeToString(),
            publish_time=int(log_time),
        )

    def close(self) -> None:
        self.writer.finish()
        self._file.close()

    def abort(self) -> None:
        """Close the file unfinished (an error stopped the writing; the caller removes it)."""
        self._file.close()


def _pose_msg(T: np.ndarray) -> Pose:
    t = T[:3, 3]
    return Pose(position=Vector3(x=t[0], y=t[1], z=t[2]), orientation=_quaternion_msg(T[:3, :3]))


def _frame_transform(parent: str, child: str, T: np.ndarray, stamp_ns: int) -> FrameTransform:
    t = T[:3, 3]
    return FrameTransform(
        timestamp=_to_stamp(stamp_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=t[0], y=t[1], z=t[2]),
        rotation=_quaternion_msg(T[:3, :3]),
    )


@dataclasses.dataclass(frozen=True)
class McapCamera:
    """One camera of a log: `name` (upper case, e.g. 'CAM_FRONT'), pinhole `K [3, 3]`,
    `image_hw` (H, W) of its images, `cam2ego [4, 4]` (optical frame: x right, y down,
    z forward -> base_link), and the distortion of its images (`distortion_model` with
    coefficients `D` in OpenCV order; `McapSource` rectifies them to K)."""

    name: str
    K: np.ndarray
    image_hw: tuple[int, int]
    cam2ego: np.ndarray
    distortion_model: str = "pinhole"
    D: tuple[float, ...] = ()


@dataclasses.dataclass(frozen=True)
class McapBox:
    """One annotated box of a keyframe, in the world ('map') frame.

    `translation [3]` (centre), `rotation [3, 3]` (box -> map; the length axis is the
    box's x), `size_wlh [3]`; `category` a nuScenes category name (`McapSource` keeps
    those that map to a detection class); `velocity [3]` (global, m/s; NaN: unknown) when
    the source measures it, else None (the reader then takes the devkit's centre
    difference over the instance's neighbouring annotations); `extra` more metadata
    shown in a viewer (not read back)."""

    instance: str
    category: str
    translation: np.ndarray
    rotation: np.ndarray
    size_wlh: np.ndarray
    attribute: str = ""
    visibility: int = 0
    num_lidar_pts: int = 0
    num_radar_pts: int = 0
    velocity: np.ndarray | None = None
    extra: tuple[tuple[str, str], ...] = ()


_OTHER_RGBA = (0.6, 0.6, 0.6, 0.5)  # boxes of no detection class


def _annotation_entity(box: McapBox, t_key: int, sample_token: str) -> SceneEntity:
    """The SceneEntity of one box: a cube in frame 'map' (size x = length) with id = the
    instance and the nuScenes fields as metadata (what `_entity_boxes` reads back)."""
    T = poses.make_transform(box.rotation, box.translation)
    wlh = box.size_wlh
    rgba = CLASS_RGBA.get(CATEGORY_TO_DETECTION.get(box.category, ""), _OTHER_RGBA)
    metadata = [
        KeyValuePair(key="category", value=box.category),
        KeyValuePair(key="attribute", value=box.attribute),
        KeyValuePair(key="visibility", value=str(int(box.visibility))),
        KeyValuePair(key="num_lidar_pts", value=str(int(box.num_lidar_pts))),
        KeyValuePair(key="num_radar_pts", value=str(int(box.num_radar_pts))),
        KeyValuePair(key="sample_token", value=sample_token),
    ]
    if box.velocity is not None:
        # repr keeps every bit of a float64 (and writes NaN as 'nan', which float() reads).
        value = ",".join(repr(float(v)) for v in box.velocity)
        metadata.append(KeyValuePair(key="velocity", value=value))
    metadata.extend(KeyValuePair(key=k, value=v) for k, v in box.extra)
    return SceneEntity(
        timestamp=_to_stamp(t_key),
        frame_id="map",
        id=box.instance,
        metadata=metadata,
        cubes=[
            CubePrimitive(
                pose=_pose_msg(T),
                size=Vector3(x=wlh[1], y=wlh[0], z=wlh[2]),
                color=Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
            )
        ],
    )


class KeyframeMcapWriter:
    """Writes one scene (log) as an MCAP file in the layout `McapSource` reads (zstd
    chunks): the one writer of that layout, for the synthetic world (`SceneMcapWriter`)
    and the dataset converters (`bevjax.data.to_mcap`).

    Per keyframe (`write_keyframe`): map -> base_link at the keyframe time and at each
    camera's own time, each camera's CameraCalibration and CompressedImage (at the
    keyframe's log time, stamped with the camera's time), and a SceneUpdate of its boxes
    on /markers/annotations. Messages go in log-time order; the static base_link ->
    camera / sensor transforms come first, at the first message's log time. The
    'bevjax' metadata record gives the scene name, the keyframe count (the reader counts
    lost keyframes against it) and the camera names (the reader's default cameras).

    Args:
      path: the output file.
      cameras: the cameras, in the order of every keyframe's images.
      sensors: other base_link -> frame transforms `[4, 4]` to publish (e.g. LIDAR_TOP).
      scene: the scene's name; num_keyframes: how many keyframes will be written.
      lower_case: lower-case topics and frame ids (as newer converter files).
    """

    def __init__(
        self,
        path: str,
        cameras: Sequence[McapCamera],
        sensors: dict[str, np.ndarray] | None = None,
        *,
        scene: str,
        num_keyframes: int,
        lower_case: bool = False,
        chunk_size: int = 256 * 1024,
    ):
        self.cameras = tuple(cameras)
        self.sensors = dict(sensors or {})
        self.raw = _RawWriter(path, chunk_size)
        self.case = str.lower if lower_case else (lambda s: s)
        self.raw.writer.add_metadata(
            "bevjax",
            {
                "scene": scene,
                "keyframes": str(num_keyframes),
                "cameras": ",".join(c.name for c in self.cameras),
            },
        )
        self._static_written = False

    def _write_static(self, t_ns: int) -> None:
        """The base_link -> camera / sensor calibration transforms, at `t_ns`."""
        case = self.case
        frames = [(c.name, c.cam2ego) for c in self.cameras] + list(self.sensors.items())
        for name, T in frames:
            self.raw.write(TF_TOPIC, _frame_transform("base_link", case(name), T, t_ns), t_ns)
        self._static_written = True

    def write_keyframe(
        self,
        time_ns: int,
        ego2global: np.ndarray,
        camera_times_ns: Sequence[int],
        camera_ego2global: np.ndarray,
        jpegs: Sequence[bytes],
        boxes: Sequence[McapBox],
        sample_token: str,
    ) -> None:
        """One keyframe: its time, ego pose `[4, 4]` then, each camera's time, ego pose
        (`camera_ego2global [N, 4, 4]`) and JPEG bytes (written as given), its boxes."""
        case = self.case
        t_key = int(time_ns)
        if not len(camera_times_ns) == len(camera_ego2global) == len(jpegs) == len(self.cameras):
            raise ValueError(
                f"write_keyframe: {len(self.cameras)} cameras, got {len(camera_times_ns)} "
                f"times, {len(camera_ego2global)} poses and {len(jpegs)} images"
            )
        messages = [(t_key, TF_TOPIC, _frame_transform("map", "base_link", ego2global, t_key))]
        for c, cam in enumerate(self.cameras):
            t_cam = int(camera_times_ns[c])
            pose = _frame_transform("map", "base_link", camera_ego2global[c], t_cam)
            messages.append((t_cam, TF_TOPIC, pose))
            h, w = cam.image_hw
            P = np.concatenate([cam.K, np.zeros((3, 1))], axis=1)
            info = CameraCalibration(
                timestamp=_to_stamp(t_cam),
                frame_id=case(cam.name),
                width=w,
                height=h,
                distortion_model=cam.distortion_model,
                D=list(cam.D),
                K=np.asarray(cam.K).ravel().tolist(),
                R=np.eye(3).ravel().tolist(),
                P=P.ravel().tolist(),
            )
            messages.append((t_key, f"/{case(cam.name)}/camera_info", info))
            image = CompressedImage(
                timestamp=_to_stamp(t_cam), frame_id=case(cam.name), data=jpegs[c], format="jpeg"
            )
            messages.append((t_key, f"/{case(cam.name)}/image_rect_compressed", image))
        update = SceneUpdate()
        for box in boxes:
            update.entities.append(_annotation_entity(box, t_key, sample_token))
        messages.append((t_key, ANNOTATION_TOPIC, update))
        messages.sort(key=lambda m: m[0])  # stable: same-time messages keep their order
        if not self._static_written:
            self._write_static(messages[0][0])
        for log_time, topic, message in messages:
            self.raw.write(topic, message, log_time)

    def close(self, static_time_ns: int = 0) -> None:
        """Finish the file (the static transforms at `static_time_ns` if no keyframe was
        written)."""
        if not self._static_written:
            self._write_static(static_time_ns)
        self.raw.close()

    def abort(self) -> None:
        """Close the file unfinished (an error stopped the writing)."""
        self.raw.abort()


class SceneMcapWriter(KeyframeMcapWriter):
    """Writes one synthetic scene (`synthetic.make_scene`) through `KeyframeMcapWriter`:
    the rig's six cameras, LIDAR_TOP, and each rendered keyframe (`write_sample`)."""

    def __init__(
        self,
        path: str,
        scene,
        num_samples: int,
        lower_case: bool = False,
        chunk_size: int = 256 * 1024,
    ):
        self.scene = scene
        rig = scene.rig
        h, w = rig["image_hw"]
        cameras = [
            McapCamera(
                name=cam,
                K=rig["K"][c],
                image_hw=(h, w),
                cam2ego=rig["cam2ego"][c],
                distortion_model=rig.get("model", "pinhole"),
                D=tuple(rig.get("D", ())),
            )
            for c, cam in enumerate(CAMERA_NAMES)
        ]
        super().__init__(
            path,
            cameras,
            {LIDAR_NAME: scene.lidar2ego},
            scene=scene.name,
            num_keyframes=num_samples,
            lower_case=lower_case,
            chunk_size=chunk_size,
        )

    def write_sample(self, k: int, rendered, jpegs: Sequence[bytes]) -> None:
        """Keyframe `k` of the scene (`synthetic.RenderedSample`) with its six JPEGs."""
        scene = self.scene
        boxes = []
        for m in range(len(rendered.instance)):
            attr = int(rendered.attribute[m])
            boxes.append(
                McapBox(
                    instance=_token(scene.seed, scene.name, "instance", int(rendered.instance[m])),
                    category=DETECTION_TO_CATEGORY[CLASS_NAMES[int(rendered.label[m])]],
                    translation=rendered.translation[m],
                    rotation=poses.quat_to_matrix(poses.yaw_to_quat(float(rendered.yaw[m]))),
                    size_wlh=rendered.size_wlh[m],
                    attribute=ATTRIBUTE_NAMES[attr] if attr >= 0 else "",
                    visibility=int(rendered.visibility[m]),
                    num_lidar_pts=int(rendered.num_lidar_pts[m]),
                    num_radar_pts=int(rendered.num_radar_pts[m]),
                )
            )
        self.write_keyframe(
            rendered.lidar_time_us * 1000,
            rendered.lidar_ego2global,
            [t * 1000 for t in rendered.camera_times_us],
            rendered.camera_ego2global,
            jpegs,
            boxes,
            _token(scene.seed, scene.name, "sample", k),
        )

    def close(self) -> None:
        super().close(self.scene.start_time_us * 1000)


def _check_detections(
    boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, index: np.ndarray
) -> None:
    """What a viewer would show wrong without a word: a label outside the classes (-1
    would index the last, traffic_cone), a score outside [0, 1], a non-finite or empty
    box. `index` [K] names each box by its position in the caller's arrays."""
    problems = (
        ((labels < 0) | (labels >= len(CLASS_NAMES)), f"a label outside 0..{len(CLASS_NAMES) - 1}"),
        (~((scores >= 0) & (scores <= 1)), "a score outside [0, 1]"),
        (~np.all(np.isfinite(boxes[:, :7]), axis=1), "a non-finite box"),
        (np.any(boxes[:, 3:6] <= 0, axis=1), "a box without positive size (w, l, h)"),
    )
    for bad, what in problems:
        if np.any(bad):
            k = int(index[np.flatnonzero(bad)[0]])
            raise ValueError(
                f"detection {k} has {what}: boxes[{k}]={boxes[np.flatnonzero(bad)[0]].tolist()}"
            )


class McapDetectionWriter:
    """Writes detections as foxglove.SceneUpdate on /bevformer/detections.

    One SceneEntity per frame (frame 'map', id 'detections'): a CubePrimitive per box
    (centre pose, size x = length, colour by class), a TextPrimitive label per box
    ("car 0.87"), and metadata 'classes' / 'scores' (comma-separated, box order).

    Args:
      path: output file.
      copy_from: an input MCAP whose messages are copied too (so a viewer shows the
        detections over the camera streams), merged with the detections by log time at
        `close`: the output is in log-time order wherever the input is (a detection
        follows the input's messages of the same log time).
    """

    def __init__(self, path: str, copy_from: str | None = None, topic: str = DETECTION_TOPIC):
        self.topic = topic
        self.raw = _RawWriter(path)
        self.copy_from = copy_from
        if copy_from is not None and not os.path.isfile(copy_from):
            self.raw.close()
            raise FileNotFoundError(f"McapDetectionWriter: copy_from {copy_from} does not exist")
        # (log_time_ns, SceneUpdate) in call order; written at close, merged with the copy.
        self._pending: list[tuple[int, SceneUpdate]] = []

    def _flush_pending(self, up_to: int | None) -> None:
        """Write the pending detections with log time <= up_to (None: all), in log-time
        order (stable: equal times keep their call order)."""
        if not self._pending:
            return
        self._pending.sort(key=lambda item: item[0])  # stable
        count = len(self._pending)
        if up_to is not None:
            count = next((i for i, (t, _) in enumerate(self._pending) if t > up_to), count)
        for log_time, update in self._pending[:count]:
            self.raw.write(self.topic, update, log_time)
        del self._pending[:count]

    def _copy(self, source: str) -> None:
        """Every message, metadata record and attachment of `source`, in file order, with
        the pending detections written before the first message of a later log time
        (`_DataSection`: a damaged input raises McapFormatError naming it)."""
        writer = self.raw.writer
        schemas, channels = {}, {}
        with open(source, "rb") as f:
            section = _DataSection(f, source, allow_truncated=False)
            for _, record in section:
                if isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time,
                        record.log_time,
                        record.name,
                        record.media_type,
                        record.data,
                    )
                else:
                    channel = section.channels[record.channel_id]
                    if channel.id not in channels:
                        schema = section.schemas.get(channel.schema_id)
                        if schema is not None and schema.id not in schemas:
                            schemas[schema.id] = writer.register_schema(
                                schema.name, schema.encoding, schema.data
                            )
                        channels[channel.id] = writer.register_channel(
                            channel.topic,
                            channel.message_encoding,
                            0 if schema is None else schemas[schema.id],
                            dict(channel.metadata),
                        )
                    self._flush_pending(int(record.log_time) - 1)
                    writer.add_message(
                        channels[channel.id],
                        record.log_time,
                        record.data,
                        record.publish_time,
                        record.sequence,
                    )

    def write(
        self,
        log_time_ns: int,
        boxes: np.ndarray,
        scores: np.ndarray,
        labels: np.ndarray,
        bev2global: np.ndarray,
        valid: np.ndarray | None = None,
    ) -> None:
        """Write one frame's detections (`boxes [K, 9]` in the BEV frame of `bev2global`)."""
        boxes = np.asarray(boxes, np.float64)
        if boxes.ndim != 2 or boxes.shape[1] != 9:
            raise ValueError(f"boxes must have shape [K, 9], got {list(boxes.shape)}")
        scores = np.asarray(scores, np.float64).reshape(-1)
        labels = np.asarray(labels).reshape(-1)
        keep = np.ones(len(boxes), bool) if valid is None else np.asarray(valid, bool).reshape(-1)
        bev2global = np.asarray(bev2global, np.float64)
        _check_detections(boxes[keep], scores[keep], labels[keep], np.flatnonzero(keep))
        entity = SceneEntity(timestamp=_to_stamp(log_time_ns), frame_id="map", id="detections")
        classes, score_text = [], []
        for k in np.nonzero(keep)[0]:
            x, y, z, w, l, h, yaw = boxes[k, :7]
            name = CLASS_NAMES[int(labels[k])]
            R = poses.quat_to_matrix(poses.yaw_to_quat(yaw))
            T = bev2global @ poses.make_transform(R, np.array([x, y, z]))
            rgba = CLASS_RGBA[name]
            colour = Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
            entity.cubes.append(
                CubePrimitive(pose=_pose_msg(T), size=Vector3(x=l, y=w, z=h), color=colour)
            )
            top = T.copy()
            top[:3, 3] += bev2global[:3, :3] @ np.array([0.0, 0.0, h / 2 + 0.3])
            entity.texts.append(
                TextPrimitive(
                    pose=_pose_msg(top),
                    billboard=True,
                    font_size=14.0,
                    scale_invariant=True,
                    color=colour,
                    text=f"{name} {scores[k]:.2f}",
                )
            )
            classes.append(name)
            score_text.append(f"{scores[k]:.4f}")
        entity.metadata.append(KeyValuePair(key="classes", value=",".join(classes)))
        entity.metadata.append(KeyValuePair(key="scores", value=",".join(score_text)))
        self._pending.append((int(log_time_ns), SceneUpdate(entities=[entity])))

    def close(self, copy: bool = True) -> None:
        """Copy the input (merged with the detections by log time) and finish the file;
        `copy=False` (an exception left the `with` block) only finishes it."""
        try:
            if copy and self.copy_from is not None:
                self._copy(self.copy_from)
            if copy:
                self._flush_pending(None)
        finally:
            self._pending = []
            self.copy_from = None
            self.raw.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(copy=exc_type is None)
