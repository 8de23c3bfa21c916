"""Robot recordings: ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage, the folder or its file) and MCAP
files, read with the pure-Python ``rosbags`` (``pip install 'snowlo[bags]'``; no ROS install).

The frames are the ``sensor_msgs/PointCloud2`` messages of one topic, in log-time order; timestamps are the
header stamps where every message has an increasing one, otherwise the log times. Opening indexes the topic
once (nothing decoded), so frames can be read in any order. A recording cut short (a killed recorder) is read
as far as it is intact (salvage.py), with a warning saying where it stops.
"""

from __future__ import annotations

import struct
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..io import SCAN_SUFFIXES, Scan, ScanError
from . import salvage
from .pointcloud2 import pointcloud2_scan
from .salvage import ros2_type_name
from .sequence import DatasetError, ScanSequence

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
SUFFIXES = (".bag", ".mcap", ".db3")


def accepts(path: Path) -> bool:
    if path.is_dir():  # a ROS 2 bag folder, or one whose metadata.yaml was lost (a recorder killed early)
        return (path / "metadata.yaml").is_file() or bool(_bag_files(path)) and not any(p.suffix.lower() in SCAN_SUFFIXES for p in path.iterdir())
    return path.suffix.lower() in SUFFIXES or path.name.lower().endswith(".bag.active")


def _bag_files(folder: Path) -> list[Path]:
    """The storage files of a ROS 2 bag folder (MCAP or sqlite3), in name order."""
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".mcap", ".db3") and p.is_file())


def kind_of(path: Path) -> str:
    if path.is_dir():
        return "ROS 2 bag"
    return {".bag": "ROS 1 bag", ".mcap": "MCAP file", ".db3": "ROS 2 bag (sqlite3)"}.get(path.suffix.lower(), "ROS 1 bag (unfinished .bag.active)")


@dataclass
class PointCloudMessages:
    """The PointCloud2 messages of one topic; ``read(i)`` decodes the i-th."""

    path: Path
    topic: str
    log_ns: np.ndarray  # (N,) int64
    occurrence: np.ndarray  # (N,) how many earlier messages of the topic share this log time
    located: salvage.Located | None = None  # where each message is, read without rosbags: a damaged recording, a ROS 1-profile MCAP
    _open: dict = field(default_factory=dict, repr=False)  # per thread: the reader (or mapped file) and chunk cache

    def __len__(self) -> int:
        return len(self.log_ns)

    def __getstate__(self) -> dict:  # DataLoader workers get the index, and open the file themselves
        return {**self.__dict__, "_open": {}}

    def name(self, index: int) -> str:
        return f"{self.path} {self.topic} message {index}"

    def read(self, index: int) -> Scan:
        from rosbags.highlevel import AnyReaderError
        from rosbags.rosbag1 import ReaderError as Ros1Error
        from rosbags.rosbag2 import ReaderError as Ros2Error
        from rosbags.serde import SerdeError

        try:
            return pointcloud2_scan(self._message(index), self.name(index))
        except ScanError:
            raise
        except (AnyReaderError, Ros1Error, Ros2Error, SerdeError, salvage.Cut, struct.error, ValueError, OSError) as exc:
            raise ScanError(f"{self.name(index)}: cannot be read ({type(exc).__name__}: {exc})") from None

    def _message(self, index: int):
        opened = self._open.setdefault(threading.get_ident(), {})
        if self.located is not None:
            from rosbags.typesys import Stores, get_typestore

            if "buffer" not in opened:
                opened["buffer"] = salvage.mapped(self.path)
            raw = self.located.raw(opened["buffer"], index, opened)
            if self.located.ros1:
                return get_typestore(Stores.ROS1_NOETIC).deserialize_ros1(raw, POINTCLOUD2)
            return get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(raw, POINTCLOUD2)
        if "reader" not in opened:
            opened["reader"] = _open_reader(self.path)
        reader = opened["reader"]
        connections = [c for c in reader.connections if c.topic == self.topic]
        t = int(self.log_ns[index])
        for k, (connection, _, raw) in enumerate(reader.messages(connections, start=t, stop=t + 1)):
            if k == self.occurrence[index]:
                return reader.deserialize(raw, connection.msgtype)
        raise ScanError(f"{self.name(index)}: no longer in the recording (log time {t} ns)")


def open_source(path: Path, topic: str | None = None) -> ScanSequence:
    """The PointCloud2 frames of ``topic`` in the recording at ``path``."""
    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise UsageError(f"{path}: reading a {kind_of(path)} needs the rosbags library: pip install 'snowlo[bags]'") from None
    log_ns, stamps, topic, located, read_from = _index(path, topic)
    damage = f"damaged after message {len(log_ns)} of {topic} ({located.damage})" if located is not None and located.damage else None
    if damage:
        warnings.warn(f"{path}: {damage}; using the {len(log_ns)} intact messages before it", stacklevel=2)
    if len(log_ns) == 0:
        raise DatasetError(f"{path}: no readable messages on {topic}")
    log_ns = np.asarray(log_ns, dtype=np.int64)
    occurrence = np.zeros(len(log_ns), dtype=np.int64)
    for i in range(1, len(log_ns)):
        occurrence[i] = occurrence[i - 1] + 1 if log_ns[i] == log_ns[i - 1] else 0
    stamps = np.asarray(stamps, dtype=np.int64)
    use_header = bool((stamps > 0).all() and (np.diff(stamps) > 0).all())
    name = path.name if path.is_dir() else path.name.split(".")[0]
    sequence = ScanSequence(name, path, PointCloudMessages(read_from, topic, log_ns, occurrence, located), kind=kind_of(path), damage=damage)
    sequence.times = (stamps if use_header else log_ns) / 1e9
    sequence.times_from = f"{topic} header stamps" if use_header else f"{topic} log times"
    return sequence


def _open_reader(path: Path):
    """An open AnyReader; standard message types are known even to a bag without their definitions."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if path.suffix.lower() == ".bag" else Stores.ROS2_HUMBLE)
    reader = AnyReader([path], default_typestore=store)
    reader.open()
    return reader


def _index(path: Path, topic: str | None) -> tuple[list[int], list[int], str, salvage.Located | None, Path]:
    """(log times, header stamps, topic, None, path) of a sound recording; of a damaged one, what salvage finds
    in the file it reads (a ROS 2 bag folder's MCAP file)."""
    from rosbags.highlevel import AnyReaderError

    if path.is_dir() and not (path / "metadata.yaml").is_file():  # a recorder killed before it wrote the metadata
        path = _salvageable(path, "no metadata.yaml")
    elif not path.name.lower().endswith(".bag.active"):
        try:
            reader = _open_reader(path)
        except (AnyReaderError, UnicodeDecodeError, ValueError) as exc:  # a damaged file, or a bag folder's bad metadata.yaml
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            path = _salvageable(path, first)
        else:
            try:
                topic = _choose_topic(path, topic, {c.topic: ros2_type_name(c.msgtype) for c in reader.connections})
                chosen = [c for c in reader.connections if c.topic == topic]
                # an MCAP of the ROS 1 profile (mcap convert of a ROS 1 bag, a ROS 1 driver): rosbags would read its
                # messages as CDR; they are indexed below and read with the ROS 1 definitions they were written in
                if not (reader.is2 and any(getattr(c.ext, "serialization_format", "") == "ros1" for c in chosen)):
                    log_ns, stamps, ros1 = [], [], not reader.is2
                    for _, t, raw in reader.messages(chosen):
                        log_ns.append(t)
                        stamps.append(header_stamp_ns(raw, ros1))
                    return log_ns, stamps, topic, None, path
            finally:
                reader.close()
    buffer = salvage.mapped(path)
    is_mcap = bytes(buffer[: len(salvage.MCAP_MAGIC)]) == salvage.MCAP_MAGIC
    everything, topics = (salvage.locate_mcap if is_mcap else salvage.locate_ros1)(buffer)
    topic = _choose_topic(path, topic, topics)
    located, cache = everything.only(topic), {}
    stamps = [header_stamp_ns(located.raw(buffer, i, cache), located.ros1) for i in range(len(located.log_ns))]
    return located.log_ns, stamps, topic, located, path


def _salvageable(path: Path, problem: str) -> Path:
    """The file to salvage messages from when ``path`` cannot be opened whole: a ROS 1 bag or MCAP file itself; of a
    ROS 2 bag folder its MCAP file (its metadata.yaml missing, not text, or not YAML, or its .mcap cut short).
    An sqlite3 recording is refused: its journal keeps a crashed recording whole, so a cut file is damage."""
    if path.is_dir():
        files = _bag_files(path)
        if len(files) == 1 and files[0].suffix.lower() == ".mcap":
            warnings.warn(f"{path}: {problem}; reading its MCAP file {files[0].name} as far as it is intact", stacklevel=3)
            return files[0]
        raise DatasetError(f"{path}: damaged ROS 2 bag ({problem})")
    if path.suffix.lower() not in (".bag", ".mcap"):
        raise DatasetError(f"{path}: damaged {kind_of(path)} ({problem})")
    return path


def header_stamp_ns(raw: bytes, ros1: bool) -> int:
    """A message's header stamp from its serialised bytes (0 when it has none): ROS 1 puts seq, sec,
    nsec first; CDR a 4-byte encapsulation header (byte 1: 1 = little-endian), then sec, nanosec."""
    if len(raw) < 12:
        return 0
    order = "<" if ros1 or raw[1] == 1 else ">"
    sec, nsec = struct.unpack_from(order + "II", raw, 4)
    return sec * 1_000_000_000 + nsec


# drivers' raw packet messages: a recording of these holds no scan until the driver's node turns them into PointCloud2
RAW_PACKETS = {"velodyne_msgs/msg/VelodyneScan", "ouster_ros/msg/PacketMsg", "ouster_sensor_msgs/msg/PacketMsg", "hesai_ros_driver/msg/UdpFrame",
               "rslidar_msg/msg/RslidarPacket", "livox_ros_driver/msg/CustomMsg", "livox_ros_driver2/msg/CustomMsg"}  # fmt: skip


def _choose_topic(path: Path, topic: str | None, topics: dict[str, str]) -> str:
    clouds = sorted(t for t, msgtype in topics.items() if msgtype == POINTCLOUD2)
    listing = ", ".join(f"{t} [{m}]" for t, m in sorted(topics.items())) or "none"
    if topic is None:
        if len(clouds) == 1:
            return clouds[0]
        if not clouds:
            packets = sorted(t for t, msgtype in topics.items() if msgtype in RAW_PACKETS)
            hint = f"; {', '.join(packets)} carries raw sensor packets: publish them as PointCloud2 with the driver's own node first" if packets else ""
            raise DatasetError(f"{path}: no sensor_msgs/PointCloud2 topic, and snowlo reads scans only as PointCloud2{hint} (topics: {listing})")
        raise DatasetError(f"{path}: {len(clouds)} PointCloud2 topics ({', '.join(clouds)}); choose one with --topic")
    if topic not in topics:
        raise DatasetError(f"{path}: no topic {topic!r} (topics: {listing})")
    if topics[topic] != POINTCLOUD2:
        hint = ": raw sensor packets, which carry no scan until the driver's own node publishes them as PointCloud2" if topics[topic] in RAW_PACKETS else ""
        raise DatasetError(f"{path}: topic {topic} carries {topics[topic]}, not sensor_msgs/msg/PointCloud2{hint}")
    return topic
