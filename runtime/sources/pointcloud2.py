"""``sensor_msgs/PointCloud2`` -> Scan, in numpy: any field layout drivers publish.

x, y, z as float32 or float64 (any PointField type, really), the intensity under its common names
(intensity, reflectivity, signal, ...: ``pointfiles.INTENSITY_FIELDS``) and any numeric type, padding
between fields and at the end of a point or a row, big- or little-endian, ``is_dense`` false with NaN
points (dropped by preprocessing like any non-finite point). One structured-array view, no per-point
Python.
"""

from __future__ import annotations

import numpy as np

from ..io import Scan, ScanError
from ..pointfiles import intensity_field, time_field

# sensor_msgs/PointField datatypes
POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def pointcloud2_scan(msg, name: str) -> Scan:
    """The points of ``msg`` (a deserialized PointCloud2); ``name`` (file, topic, message) heads every error."""
    fields = {f.name: f for f in msg.fields}
    missing = [axis for axis in "xyz" if axis not in fields]
    if missing:
        raise ScanError(f"{name}: PointCloud2 has no {', '.join(missing)} field (fields: {', '.join(fields) or 'none'})")
    intensity, clock = intensity_field(fields), time_field(fields)
    used = ["x", "y", "z"] + ([intensity] if intensity else []) + ([clock] if clock else [])
    order = ">" if msg.is_bigendian else "<"
    formats = []
    for field_name in used:
        f = fields[field_name]
        if f.datatype not in POINTFIELD_TYPES:
            raise ScanError(f"{name}: field {field_name!r} has PointField datatype {f.datatype} (known: 1..8)")
        if f.count != 1:
            raise ScanError(f"{name}: field {field_name!r} has count {f.count}; it must have one value per point")
        formats.append(np.dtype(order + POINTFIELD_TYPES[f.datatype]))
        if f.offset + formats[-1].itemsize > msg.point_step:
            raise ScanError(f"{name}: field {field_name!r} at offset {f.offset} runs past point_step {msg.point_step}")
    records = _records(msg, np.dtype({"names": used, "formats": formats, "offsets": [fields[n].offset for n in used], "itemsize": msg.point_step}), name)
    xyz = np.stack([records[axis].astype(np.float32) for axis in "xyz"], axis=1)
    times = records[clock].astype(np.float64) if clock else None
    return Scan(xyz, records[intensity].astype(np.float32) if intensity else None, name=name, time=times, time_field=clock)


def _records(msg, dtype: np.dtype, name: str) -> np.ndarray:
    """The height x width points as one structured array (rows may carry padding: row_step > width * point_step)."""
    height, width, row_step = int(msg.height), int(msg.width), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if width * dtype.itemsize > row_step:
        raise ScanError(f"{name}: row_step {row_step} is less than width {width} x point_step {dtype.itemsize}")
    if len(data) < height * row_step:
        raise ScanError(f"{name}: data holds {len(data)} bytes; height {height} x row_step {row_step} needs {height * row_step}")
    if height * width == 0:  # a well-formed scan with nothing in it (a blocked sensor): coasted over, as every empty scan
        return np.empty(0, dtype)
    rows = data[: height * row_step].reshape(height, row_step)[:, : width * dtype.itemsize]
    return np.ascontiguousarray(rows).view(dtype).reshape(-1)
