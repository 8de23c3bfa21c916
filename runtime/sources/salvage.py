"""The messages before the damage, from a recording cut short (a killed recorder, a full disk).

A ROS 1 bag keeps its index at the end of the file and an MCAP file its summary and footer;
``rosbags`` needs them and refuses a truncated file. Both formats are also a plain sequence of
records, so here they are read front to back, as far as they are intact: each message of the
wanted topic is located (file offset, or chunk + offset inside it), nothing more is decoded. A
ROS 2 sqlite3 bag has no such mode: sqlite's journal rolls a torn write back, so a crashed recording
stays a readable database; a truncated one is reported as damaged. Formats: ROS bag v2.0 (http://wiki.ros.org/Bags/Format/2.0), MCAP (https://mcap.dev/spec).
"""

from __future__ import annotations

import bz2
import mmap
import struct
from dataclasses import dataclass, field
from pathlib import Path

ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class Located:
    """Where the intact messages of one topic are: log times (ns) and (chunk, offset, size) in it."""

    log_ns: list[int] = field(default_factory=list)
    places: list[tuple[int, int, int]] = field(default_factory=list)  # chunk: the byte its record's data starts at
    topics: list[str] = field(default_factory=list)  # of each message
    chunks: dict[int, str] = field(default_factory=dict)  # ROS 1 chunk -> its compression
    damage: str | None = None  # what stopped the scan; None if the file ended cleanly
    cdr: bool = False  # an MCAP file (its messages CDR unless its channel says ros1) rather than a ROS 1 bag
    ros1_topics: set[str] = field(default_factory=set)  # an MCAP's topics whose messages are ROS 1 serialised (ros1 profile)

    @property
    def ros1(self) -> bool:
        """Whether the messages (of the one topic ``only`` kept) are ROS 1 serialised."""
        return not self.cdr or bool(self.topics) and self.topics[0] in self.ros1_topics

    def only(self, topic: str) -> Located:
        keep = [i for i, t in enumerate(self.topics) if t == topic]
        kept = [self.log_ns[i] for i in keep], [self.places[i] for i in keep], [topic] * len(keep)
        return Located(*kept, self.chunks, self.damage, self.cdr, self.ros1_topics & {topic})

    def raw(self, buf, index: int, cache: dict) -> bytes:
        """Message ``index``'s serialised bytes; ``cache`` keeps the last chunk decompressed (neighbours share it)."""
        chunk, offset, size = self.places[index]
        if chunk < 0:  # an MCAP message outside any chunk
            return bytes(buf[offset : offset + size])
        if cache.get("chunk") != chunk:
            cache["chunk"], cache["data"] = chunk, (_mcap_chunk(buf, chunk) if self.cdr else _ros1_chunk(buf, chunk, self.chunks[chunk]))
        return cache["data"][offset : offset + size]


def mapped(path: Path):
    """The file as a read-only buffer (mmap: a multi-GB recording is not read into memory)."""
    with open(path, "rb") as f:
        return memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))


class Cut(Exception):
    """The file ends (or stops making sense) here."""


def _take(buf, pos: int, size: int) -> int:
    """The position after ``size`` bytes at ``pos``; Cut if the buffer ends first."""
    if size < 0 or pos + size > len(buf):
        raise Cut(f"a record at byte {pos} runs past the end ({len(buf)} bytes)")
    return pos + size


# ---- ROS 1 ------------------------------------------------------------------------------------


def _ros1_fields(buf, pos: int, end: int) -> dict[str, bytes]:
    """Length-prefixed name=value fields in buf[pos:end]."""
    fields = {}
    while pos < end:
        size = struct.unpack_from("<I", buf, pos)[0]
        name, _, value = bytes(buf[pos + 4 : _take(buf, pos + 4, size)]).partition(b"=")
        fields[name.decode("latin-1")] = value
        pos += 4 + size
    return fields


def _ros1_records(buf, pos: int, end: int):
    """(header fields, data start, data size) of each record in buf[pos:end]: header length, header, data length, data."""
    while pos < end:
        header_end = _take(buf, pos + 4, struct.unpack_from("<I", buf, _take(buf, pos, 4) - 4)[0])
        fields = _ros1_fields(buf, pos + 4, header_end)
        size = struct.unpack_from("<I", buf, _take(buf, header_end, 4) - 4)[0]
        pos = _take(buf, header_end + 4, size)
        yield fields, header_end + 4, size


def _ros1_chunk(buf, start: int, compression: str) -> bytes:
    data = bytes(buf[start : start + struct.unpack_from("<I", buf, start - 4)[0]])
    if compression == "none":
        return data
    if compression == "bz2":
        return bz2.decompress(data)
    if compression == "lz4":
        import lz4.frame  # a dependency of rosbags

        return lz4.frame.decompress(data)
    raise Cut(f"chunk compression {compression!r} is not known")


def locate_ros1(buf) -> tuple[Located, dict[str, str]]:
    """The intact messages, and the topics seen (topic -> message type)."""
    found, topics, connections = Located(), {}, {}
    try:
        if bytes(buf[: len(ROS1_MAGIC)]) != ROS1_MAGIC:
            raise Cut("not a ROS bag v2.0 file")
        for fields, start, _ in _ros1_records(buf, len(ROS1_MAGIC), len(buf)):
            if fields.get("op") != b"\x05":  # only chunks hold messages; index records may be missing
                continue
            compression = fields.get("compression", b"none").decode()
            data = _ros1_chunk(buf, start, compression)
            for inner, at, size in _ros1_records(data, 0, len(data)):
                if inner.get("op") == b"\x07":  # connection: topic in its header, type among its data's fields
                    msgtype = ros2_type_name(_ros1_fields(data, at, at + size).get("type", b"").decode())
                    connections[inner["conn"]] = (inner["topic"].decode(), msgtype)
                    topics[inner["topic"].decode()] = msgtype
                elif inner.get("op") == b"\x02" and inner.get("conn") in connections:
                    sec, nsec = struct.unpack("<II", inner["time"])
                    found.log_ns.append(sec * 1_000_000_000 + nsec)
                    found.places.append((start, at, size))
                    found.topics.append(connections[inner["conn"]][0])
                    found.chunks[start] = compression
    except (Cut, struct.error, KeyError, ValueError, OSError) as exc:
        found.damage = str(exc) or type(exc).__name__
    return found, topics


# ---- MCAP -------------------------------------------------------------------------------------


def _mcap_records(buf, pos: int, end: int):
    """(opcode, body start, body size) of each record in buf[pos:end]."""
    while pos < end:
        _take(buf, pos, 9)
        opcode, size = buf[pos], struct.unpack_from("<Q", buf, pos + 1)[0]
        start = pos + 9
        pos = _take(buf, start, size)
        yield opcode, start, size


def _mcap_string(buf, pos: int) -> tuple[str, int]:
    size = struct.unpack_from("<I", buf, pos)[0]
    return bytes(buf[pos + 4 : _take(buf, pos + 4, size)]).decode(), pos + 4 + size


def _mcap_chunk(buf, start: int) -> bytes:
    """A chunk record's records, decompressed."""
    compression, pos = _mcap_string(buf, start + 28)
    size = struct.unpack_from("<Q", buf, pos)[0]
    data = bytes(buf[pos + 8 : _take(buf, pos + 8, size)])
    if compression == "":
        return data
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression == "zstd":
        try:
            from compression import zstd  # Python 3.14
        except ImportError:
            from backports import zstd  # a dependency of rosbags before 3.14
        return zstd.decompress(data)
    raise Cut(f"chunk compression {compression!r} is not known")


def ros2_type_name(msgtype: str) -> str:
    """A message type as ROS 2 names it: sensor_msgs/PointCloud2 (ROS 1) is sensor_msgs/msg/PointCloud2."""
    package, _, name = msgtype.partition("/")
    return msgtype if not name or "/" in name else f"{package}/msg/{name}"


def locate_mcap(buf) -> tuple[Located, dict[str, str]]:
    """As ``locate_ros1``, for MCAP (chunks uncompressed, lz4 or zstd, or messages outside chunks)."""
    found, topics, schemas, channels = Located(cdr=True), {}, {}, {}

    def visit(records, data, chunk: int) -> None:
        for opcode, start, size in records:
            if opcode == 0x02:  # footer: the file's end
                return
            if opcode == 0x03:  # schema: id, name (a ROS 1 profile's lacks the /msg/ part)
                schemas[struct.unpack_from("<H", data, start)[0]] = ros2_type_name(_mcap_string(data, start + 2)[0])
            elif opcode == 0x04:  # channel: id, schema id, topic, message encoding
                channel, schema = struct.unpack_from("<HH", data, start)
                name, at = _mcap_string(data, start + 4)
                channels[channel] = name
                topics[name] = schemas.get(schema, "?")
                if _mcap_string(data, at)[0] == "ros1":
                    found.ros1_topics.add(name)
            elif opcode == 0x05:  # message: channel, sequence, log time, publish time, data
                channel, _, log_time = struct.unpack_from("<HIQ", data, start)
                if channel in channels:
                    found.log_ns.append(log_time)
                    found.places.append((chunk, start + 22, size - 22))
                    found.topics.append(channels[channel])
            elif opcode == 0x06:
                inner = _mcap_chunk(data, start)
                visit(_mcap_records(inner, 0, len(inner)), inner, start)

    try:
        if bytes(buf[: len(MCAP_MAGIC)]) != MCAP_MAGIC:
            raise Cut("not an MCAP file")
        visit(_mcap_records(buf, len(MCAP_MAGIC), len(buf)), buf, -1)
    except (Cut, struct.error, OSError, ValueError, UnicodeDecodeError) as exc:
        found.damage = str(exc) or type(exc).__name__
    return found, topics
