"""``snowlo run --mcap FILE``: the run as an MCAP file that Foxglove and RViz replay as it is.

Per frame, at its pose's instant (the TUM stamp): ``/odom`` (nav_msgs/Odometry, odom -> sensor), ``/tf`` (the same
transform) and ``/points`` (the scan as the network saw it: deskewed, downsampled to N0 points, in the sensor frame,
with intensity). ROS 2 messages (CDR), written as the frames finish into a hidden file beside FILE, which is renamed
onto FILE when the run ends: FILE is complete or not there. Needs rosbags (``pip install 'snowlo[bags]'``).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import UsageError
from .files import OutputExistsError, publish_mode, rename_no_replace, writable_folder

TOPICS = {"/odom": "nav_msgs/msg/Odometry", "/tf": "tf2_msgs/msg/TFMessage", "/points": "sensor_msgs/msg/PointCloud2"}
ODOM_FRAME, SENSOR_FRAME = "odom", "sensor"  # the world (the first scan's sensor frame) and the moving sensor


def check_mcap_output(path: Path) -> None:
    """Before any work: a new .mcap file in a writable folder, and rosbags to write it."""
    if path.suffix.lower() != ".mcap":
        raise UsageError(f"--mcap {path}: the file name must end in .mcap")
    if path.exists():
        raise OutputExistsError(f"{path}: already exists; not overwriting it (choose a new --mcap file)")
    writable_folder(path.parent, "--mcap folder")
    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise UsageError("--mcap needs the rosbags library: pip install 'snowlo[bags]'") from None


class RunRecording:
    """The MCAP file of a run, written frame by frame; ``finish`` publishes it, ``discard`` removes it."""

    def __init__(self, path: str | Path) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        check_mcap_output(self.path)
        self._staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".partial", dir=self.path.parent))
        self._store = get_typestore(Stores.ROS2_HUMBLE)
        self._writer = Writer(self._staging / "bag", version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections = {topic: self._writer.add_connection(topic, msgtype, typestore=self._store) for topic, msgtype in TOPICS.items()}
        self.frames, self._finished = 0, False

    def add(self, stamp_s: float, pose: np.ndarray, xyz: np.ndarray | None, intensity: np.ndarray | None) -> None:
        """One frame: its world pose (sensor into odom) and its points (sensor frame; None for a scan coasted over,
        which has a pose and no cloud) at ``stamp_s``."""
        types, ns = self._store.types, int(round(stamp_s * 1e9))
        header = types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=ODOM_FRAME
        )
        x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
        position, orientation = pose[:3, 3].astype(float), types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)
        odometry = types["nav_msgs/msg/Odometry"](
            header=header,
            child_frame_id=SENSOR_FRAME,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](
                pose=types["geometry_msgs/msg/Pose"](position=types["geometry_msgs/msg/Point"](*position), orientation=orientation),
                covariance=np.zeros(36),  # unknown: zeros, as drivers publish them
            ),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](linear=types["geometry_msgs/msg/Vector3"](0, 0, 0), angular=types["geometry_msgs/msg/Vector3"](0, 0, 0)),
                covariance=np.zeros(36),
            ),
        )
        transform = types["geometry_msgs/msg/TransformStamped"](
            header=header,
            child_frame_id=SENSOR_FRAME,
            transform=types["geometry_msgs/msg/Transform"](translation=types["geometry_msgs/msg/Vector3"](*position), rotation=orientation),
        )
        messages = {
            "/odom": odometry,
            "/tf": types["tf2_msgs/msg/TFMessage"](transforms=[transform]),
        }
        if xyz is not None:
            messages["/points"] = self._cloud(types, types["std_msgs/msg/Header"](stamp=header.stamp, frame_id=SENSOR_FRAME), xyz, intensity)
        for topic, message in messages.items():
            self._writer.write(self._connections[topic], ns, self._store.serialize_cdr(message, TOPICS[topic]))
        self.frames += 1

    @staticmethod
    def _cloud(types, header, xyz: np.ndarray, intensity: np.ndarray):
        records = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
        records["x"], records["y"], records["z"], records["intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity
        field = types["sensor_msgs/msg/PointField"]
        fields = [field(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(("x", "y", "z", "intensity"))]  # 7: FLOAT32
        return types["sensor_msgs/msg/PointCloud2"](
            header=header, height=1, width=len(records), fields=fields, is_bigendian=False, point_step=16, row_step=16 * len(records),
            data=records.view(np.uint8), is_dense=True,
        )  # fmt: skip

    def finish(self) -> Path:
        """The file closed and renamed onto ``path`` (never onto a file another writer made meanwhile)."""
        self._writer.close()
        written = next((self._staging / "bag").glob("*.mcap"))
        publish_mode(written)
        rename_no_replace(written, self.path)
        shutil.rmtree(self._staging, ignore_errors=True)
        self._finished = True
        return self.path

    def discard(self) -> None:
        """The unfinished file removed (a finished one is the user's and stays)."""
        if self._finished:
            return
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001  (a writer that broke: what matters is that its file goes)
            pass
        shutil.rmtree(self._staging, ignore_errors=True)


__all__ = ["RunRecording", "check_mcap_output"]
