"""Scans written as robot recordings: ROS 1 bags, ROS 2 bags (sqlite3) and MCAP, as
``sensor_msgs/PointCloud2`` through the ``rosbags`` writers (``snowlo[bags]``).

The tests use them to make their own recordings (every field layout the readers accept) and
``snowlo bench --recordings`` to measure read throughput. A layout names the fields and their types,
the way drivers publish them: ``FIELD_LAYOUTS`` below.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..runtime.errors import UsageError
from ..runtime.io import Scan

# PointField datatypes (sensor_msgs/PointField): 1 INT8 .. 8 FLOAT64
_DATATYPE = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
RECORDING_KINDS = ("ros1", "ros2", "mcap")
SWEEP_S = 0.1  # one turn of the simulated sensor (sensor.SPIN_S)


@dataclass(frozen=True)
class FieldLayout:
    """How one driver lays a point out: (name, numpy type) in order, padding bytes after each point."""

    fields: tuple[tuple[str, str], ...]
    padding: int = 0
    intensity_scale: float = 1.0  # the stored value is intensity * scale (Ouster reflectivity: 0..255 integers)
    nan_rows: int = 0  # every nan_rows-th point is NaN (is_dense false), 0 for none
    # a raw return strength published beside the calibrated intensity (ouster_ros: "intensity" is the signal
    # photon count, falling with range squared), written as intensity x 1e4 / range^2; readers must not take it
    raw_strength: str | None = None
    # the per-point time field and how the driver writes it: a value = time since the scan's start x time_scale
    # (Ouster's t: ns since the start, the stamp at the start), or relative to a stamp at the scan's end (Velodyne's
    # time: s, negative); a scan without times is written without the field
    time_field: str | None = None
    time_scale: float = 1.0
    stamp_at_end: bool = False


FIELD_LAYOUTS = {
    "velodyne": FieldLayout(
        (("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("ring", "u2"), ("time", "f4")), padding=2, time_field="time", stamp_at_end=True
    ),
    "float64": FieldLayout((("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "f8"))),
    "ouster": FieldLayout(
        (("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"), ("t", "u4"), ("reflectivity", "u2"), ("ring", "u2")),
        padding=4,
        intensity_scale=255.0,
        nan_rows=7,
        raw_strength="intensity",
        time_field="t",
        time_scale=1e9,
    ),
    "no-intensity": FieldLayout((("x", "f4"), ("y", "f4"), ("z", "f4")), padding=4, nan_rows=5),
}


def check_recording(kind: str, layout: str) -> None:
    """A recording kind and field layout this module writes; refused before any scan is simulated."""
    if kind not in RECORDING_KINDS:
        raise UsageError(f"--recording {kind!r}: choose one of {', '.join(RECORDING_KINDS)}")
    if layout not in FIELD_LAYOUTS:
        raise UsageError(f"--layout {layout!r}: choose one of {', '.join(FIELD_LAYOUTS)}")


def write_recording(
    path: str | Path, scans: Sequence[Scan], stamps_s: Sequence[float], kind: str = "ros1", layout: str = "velodyne", topic: str = "/points"
) -> Path:
    """Write ``scans`` as PointCloud2 messages on ``topic`` (header stamp = log time = ``stamps_s``).
    ``kind``: ros1 (``path`` is the .bag file), ros2 (``path`` is the bag folder, sqlite3 storage) or
    mcap (a ROS 2 bag folder with MCAP storage; returns the .mcap file inside it). Returns what to
    give ``snowlo run``."""
    from rosbags.typesys import Stores, get_typestore

    check_recording(kind, layout)
    path = Path(path)
    typestore = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    chosen = FIELD_LAYOUTS[layout]
    stamps_s = [stamp + SWEEP_S if chosen.stamp_at_end and scan.time is not None else stamp for scan, stamp in zip(scans, stamps_s)]
    messages = [pointcloud2_message(typestore, scan, stamp, chosen) for scan, stamp in zip(scans, stamps_s)]
    msgtype = "sensor_msgs/msg/PointCloud2"
    if kind == "ros1":
        from rosbags.rosbag1 import Writer

        with Writer(path) as writer:
            conn = writer.add_connection(topic, msgtype, typestore=typestore)
            for msg, stamp in zip(messages, stamps_s):
                writer.write(conn, _ns(stamp), typestore.serialize_ros1(msg, msgtype))
        return path
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=typestore)
        for msg, stamp in zip(messages, stamps_s):
            writer.write(conn, _ns(stamp), typestore.serialize_cdr(msg, msgtype))
    return next(path.glob("*.mcap")) if kind == "mcap" else path


def pointcloud2_message(typestore, scan: Scan, stamp_s: float, layout: FieldLayout):
    """One PointCloud2 (height 1, little-endian) holding ``scan`` in ``layout``."""
    types = typestore.types
    dtype = np.dtype([(name, fmt) for name, fmt in layout.fields if name != layout.time_field or scan.time is not None])
    point_step = dtype.itemsize + layout.padding
    records = np.zeros(len(scan.xyz), dtype=np.dtype({"names": list(dtype.names), "formats": [dtype[n] for n in dtype.names],
                                                      "offsets": [dtype.fields[n][1] for n in dtype.names], "itemsize": point_step}))  # fmt: skip
    xyz = scan.xyz.astype(np.float64)
    if layout.nan_rows:
        xyz[:: layout.nan_rows] = np.nan
    for axis, name in enumerate("xyz"):
        records[name] = xyz[:, axis]
    if layout.time_field in dtype.names:  # scan.time: seconds since the scan's start
        records[layout.time_field] = (scan.time - (SWEEP_S if layout.stamp_at_end else 0.0)) * layout.time_scale
    intensity_name = next((n for n in dtype.names if n not in ("x", "y", "z", "ring", layout.time_field, layout.raw_strength)), None)
    if intensity_name is not None and scan.intensity is not None:
        records[intensity_name] = np.round(scan.intensity * layout.intensity_scale) if dtype[intensity_name].kind in "iu" else scan.intensity
        if layout.raw_strength is not None:
            records[layout.raw_strength] = scan.intensity * 1e4 / np.maximum(np.einsum("ij,ij->i", scan.xyz, scan.xyz), 1.0)
    fields = [types["sensor_msgs/msg/PointField"](name=n, offset=dtype.fields[n][1], datatype=_DATATYPE[dtype[n].str[1:]], count=1) for n in dtype.names]
    sec, nanosec = divmod(_ns(stamp_s), 1_000_000_000)
    header_type = types["std_msgs/msg/Header"]
    seq = {"seq": 0} if "seq" in header_type.__dataclass_fields__ else {}  # ROS 1's header has a sequence number
    header = header_type(**seq, stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id="lidar")
    return types["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=1,
        width=len(records),
        fields=fields,
        is_bigendian=False,
        point_step=point_step,
        row_step=point_step * len(records),
        data=np.frombuffer(records.tobytes(), dtype=np.uint8),
        is_dense=not layout.nan_rows,
    )


def _ns(stamp_s: float) -> int:
    return int(round(stamp_s * 1e9))
