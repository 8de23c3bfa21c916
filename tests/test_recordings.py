"""ROS 1 bags, ROS 2 bags and MCAP files, written here with rosbags' writers from simulated scans,
run through ``snowlo run`` and held to the poses of the same scans read from a KITTI folder."""

from __future__ import annotations

import json
import re
import sys
import warnings

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.rosbag1 import Writer as Ros1Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from snowlo.runtime.config import ModelConfig  # noqa: E402
from snowlo.runtime.io import Scan  # noqa: E402
from snowlo.runtime.sources import DatasetError, open_sequence  # noqa: E402
from snowlo.sim.recordings import FIELD_LAYOUTS, pointcloud2_message, write_recording  # noqa: E402
from snowlo.sim.simulator import SimConfig, write_sequence  # noqa: E402

from .conftest import run_cli as run  # noqa: E402

EPOCH = 1_700_000_000.0  # recordings carry wall-clock stamps
CASES = [("ros1", "velodyne"), ("ros2", "float64"), ("mcap", "ouster"), ("ros2", "no-intensity")]


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    seq = open_sequence(write_sequence(tmp_path_factory.mktemp("sim") / "drive", SimConfig(frames=6, snow="heavy", seed=21)))
    return [seq.read(i) for i in range(len(seq))], EPOCH + seq.times


def as_stored(scan: Scan, layout: str) -> Scan:
    """What a recording in ``layout`` holds of ``scan``, as float32: NaN rows, intensity in its scale and type."""
    spec = FIELD_LAYOUTS[layout]
    xyz = scan.xyz.copy()
    if spec.nan_rows:
        xyz[:: spec.nan_rows] = np.nan
    names = [n for n, _ in spec.fields]
    if not {"intensity", "reflectivity"} & set(names):
        return Scan(xyz, None)
    scale = spec.intensity_scale
    return Scan(xyz, np.round(scan.intensity * scale) if scale != 1.0 else scan.intensity)


def kitti_folder(root, scans: list[Scan], stamps) -> str:
    """The reference: the same scans as a KITTI folder (.bin, or .npy x, y, z without intensity)."""
    velodyne = root / "velodyne"
    velodyne.mkdir(parents=True)
    for i, scan in enumerate(scans):
        if scan.intensity is None:
            np.save(velodyne / f"{i:06d}.npy", scan.xyz)
        else:
            np.hstack([scan.xyz, scan.intensity[:, None]]).astype(np.float32).tofile(velodyne / f"{i:06d}.bin")
    np.savetxt(root / "times.txt", stamps, fmt="%.9f")
    return str(root)


def run_json(model_dir, data, out, *extra) -> tuple[dict, dict]:
    result = run("run", str(model_dir), str(data), "--out", str(out), "--threads", "1", "--json", *extra)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    run_dir = out / summary["run_dir"].split("/")[-1]
    return summary, {"kitti": (run_dir / "poses_kitti.txt").read_text(), "tum": (run_dir / "poses_tum.txt").read_text(), "dir": run_dir}


@pytest.mark.parametrize(("kind", "layout"), CASES)
def test_a_recording_gives_the_poses_of_the_same_scans_in_a_kitti_folder(scans, exported_small, tmp_path, kind, layout):
    _, model_dir = exported_small
    clouds, stamps = scans
    recording = write_recording(tmp_path / ("drive.bag" if kind == "ros1" else "drive"), clouds, stamps, kind=kind, layout=layout)
    reference = kitti_folder(tmp_path / "kitti", [as_stored(s, layout) for s in clouds], stamps)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        from_bag, bag = run_json(model_dir, recording, tmp_path / "runs")
    notices = [str(w.message) for w in caught if "intensity" in str(w.message)]
    assert len(notices) == (1 if layout == "no-intensity" else 0), notices  # once per sequence, not once per frame
    _, folder = run_json(model_dir, reference, tmp_path / "runs-ref")
    assert bag["kitti"] == folder["kitti"]  # identical poses, to the last printed digit
    assert [float(line.split()[0]) for line in bag["tum"].splitlines()] == pytest.approx(stamps, abs=1e-6)  # header stamps
    meta = json.loads((bag["dir"] / "metadata.json").read_text())
    assert meta["timestamps"] == "/points header stamps" and meta["frame_rate_hz"] == pytest.approx(10.0)
    assert from_bag["frames"] == 6 and meta["source"] in ("ROS 1 bag", "ROS 2 bag", "MCAP file")


def test_the_frame_rate_of_the_recording_scales_the_motion_guard(scans, tmp_path):
    clouds, _ = scans
    bag = write_recording(tmp_path / "slow.bag", clouds[:3], EPOCH + np.arange(3) * 0.5, kind="ros1")
    seq = open_sequence(bag)
    assert seq.frame_rate_hz == pytest.approx(2.0) and len(seq) == 3
    from snowlo.runtime.motion_guard import MotionLimits

    limits = MotionLimits.for_frame_rate(2.0)
    assert limits.max_translation_m == pytest.approx(25.0) and limits.max_translation_change_m == pytest.approx(25.0)
    assert MotionLimits.for_frame_rate(None) == MotionLimits() == MotionLimits.for_frame_rate(10.0)


def test_training_and_parity_read_recordings(scans, exported_small, tmp_path):
    checkpoint, model_dir = exported_small
    clouds, stamps = scans
    bag = write_recording(tmp_path / "drive.mcap-bag", clouds[:3], stamps[:3], kind="mcap", layout="velodyne")
    parity = run("parity", str(checkpoint), str(model_dir), "--data", str(bag), "--frames", "3", "--threads", "1")
    assert parity.returncode == 0, parity.stdout + parity.stderr
    from snowlo.model import load_checkpoint
    from snowlo.model.pairs import PairDataset

    data = PairDataset([open_sequence(bag)], load_checkpoint(checkpoint).config)
    pair = data[0]
    assert len(data) == 2 and pair.source.xyz.shape == pair.target.xyz.shape


def _write_ros1(path, topics: dict[str, str], clouds, stamps):
    """A ROS 1 bag with the given topics (name -> type); PointCloud2 topics get ``clouds``, String ones a text."""
    store = get_typestore(Stores.ROS1_NOETIC)
    with Ros1Writer(path) as writer:
        for topic, msgtype in topics.items():
            conn = writer.add_connection(topic, msgtype, typestore=store)
            for scan, stamp in zip(clouds, stamps):
                if msgtype.endswith("PointCloud2"):
                    msg = pointcloud2_message(store, scan, stamp, FIELD_LAYOUTS["velodyne"])
                else:
                    msg = store.types[msgtype](data="hello")
                writer.write(conn, int(stamp * 1e9), store.serialize_ros1(msg, msgtype))
    return path


@pytest.mark.parametrize(
    ("topics", "option", "message"),
    [
        (
            {"/chatter": "std_msgs/msg/String"},
            (),
            r"no sensor_msgs/PointCloud2 topic, and snowlo reads scans only as PointCloud2 \(topics: /chatter \[std_msgs/msg/String\]\)",
        ),
        ({"/a": "sensor_msgs/msg/PointCloud2", "/b": "sensor_msgs/msg/PointCloud2"}, (), r"2 PointCloud2 topics \(/a, /b\); choose one with --topic"),
        ({"/points": "sensor_msgs/msg/PointCloud2"}, ("--topic", "/lidar"), r"no topic '/lidar' \(topics: /points"),
        ({"/points": "sensor_msgs/msg/PointCloud2", "/chatter": "std_msgs/msg/String"}, ("--topic", "/chatter"), "carries std_msgs/msg/String, not"),
    ],
)
def test_topic_problems_are_one_line_errors(scans, exported_small, tmp_path, topics, option, message):
    _, model_dir = exported_small
    clouds, stamps = scans
    bag = _write_ros1(tmp_path / "rec.bag", topics, clouds[:2], stamps[:2])
    result = run("run", str(model_dir), str(bag), "--out", str(tmp_path / "runs"), *option)
    assert result.returncode == 2 and str(bag) in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert re.search(message, result.stderr), result.stderr
    assert not (tmp_path / "runs").exists()


def test_the_topic_option_picks_one_of_several(scans, exported_small, tmp_path):
    _, model_dir = exported_small
    clouds, stamps = scans
    bag = _write_ros1(tmp_path / "two.bag", {"/a": "sensor_msgs/msg/PointCloud2", "/b": "sensor_msgs/msg/PointCloud2"}, clouds[:3], stamps[:3])
    summary, _ = run_json(model_dir, bag, tmp_path / "runs", "--topic", "/b")
    assert summary["frames"] == 3


@pytest.mark.parametrize("kind", ["ros1", "mcap", "ros1-active"])
def test_a_truncated_recording_keeps_the_poses_of_the_messages_before_the_damage(scans, exported_small, tmp_path, kind):
    _, model_dir = exported_small
    clouds, stamps = scans
    whole = write_recording(tmp_path / ("whole.bag" if kind.startswith("ros1") else "whole"), clouds, stamps, kind=kind.split("-")[0])
    _, full = run_json(model_dir, whole, tmp_path / "runs-full")
    cut = tmp_path / ("cut.bag.active" if kind == "ros1-active" else f"cut{whole.suffix}")
    data = whole.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])  # the recorder died 60 % of the way through
    with pytest.warns(UserWarning, match=r"damaged after message 3 of /points"):
        summary, kept = run_json(model_dir, cut, tmp_path / "runs-cut")
    assert summary["frames"] == 3 and kept["kitti"] == "".join(full["kitti"].splitlines(keepends=True)[:3])


def test_a_truncated_sqlite_bag_is_a_one_line_error(scans, exported_small, tmp_path):
    _, model_dir = exported_small
    clouds, stamps = scans
    bag = write_recording(tmp_path / "rec", clouds[:3], stamps[:3], kind="ros2")
    db = next(bag.glob("*.db3"))
    db.write_bytes(db.read_bytes()[: db.stat().st_size // 2])
    result = run("run", str(model_dir), str(db), "--out", str(tmp_path / "runs"))
    assert result.returncode == 2 and "damaged ROS 2 bag (sqlite3)" in result.stderr and str(db) in result.stderr


def test_a_scan_that_breaks_mid_run_keeps_the_frames_before_it(scans, exported_small, tmp_path):
    _, model_dir = exported_small
    clouds, _ = scans
    folder = tmp_path / "npy"
    folder.mkdir()
    for i, scan in enumerate(clouds):
        np.save(folder / f"{i:02d}.npy", np.hstack([scan.xyz, scan.intensity[:, None]]))
    (folder / "03.npy").write_bytes(b"\x93NUMPY garbage")
    result = run("run", str(model_dir), str(folder), "--out", str(tmp_path / "runs"), "--threads", "1")
    assert result.returncode == 2 and "03.npy: not a numpy array file" in result.stderr and "the 3 frames before it are in" in result.stderr
    (run_dir,) = [p for p in (tmp_path / "runs").iterdir() if p.name != "latest"]
    meta = json.loads((run_dir / "metadata.json").read_text())
    assert meta["interrupted"] and "03.npy" in meta["stopped_by"] and len((run_dir / "poses_kitti.txt").read_text().splitlines()) == 3
    assert not (tmp_path / "runs" / "latest").exists()


def test_without_rosbags_a_recording_says_what_to_install(tmp_path, monkeypatch):
    bag = tmp_path / "rec.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n")
    monkeypatch.setitem(sys.modules, "rosbags", None)  # import rosbags -> ImportError
    with pytest.raises(Exception, match=r"pip install 'snowlo\[bags\]'"):
        open_sequence(bag)


def test_a_folder_refuses_a_topic(tmp_path):
    (tmp_path / "a.npy").write_bytes(b"")
    with pytest.raises(Exception, match="--topic is for recordings"):
        open_sequence(tmp_path, topic="/points")
    with pytest.raises(DatasetError, match="no such file or folder"):
        open_sequence(tmp_path / "missing.bag")


def _write_ros1_mcap(path, clouds, stamps, topic="/os1_cloud_node/points", packets_topic=None):
    """An MCAP of the ROS 1 profile, as ``mcap convert`` of a ROS 1 bag or a ROS 1 driver writes one: ros1msg
    schemas named without /msg/, ros1-encoded messages."""
    from mcap.writer import Writer

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    definition, _ = ros1.generate_msgdef("sensor_msgs/msg/PointCloud2", ros_version=1)
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros1", library="test")
        schema = writer.register_schema(name="sensor_msgs/PointCloud2", encoding="ros1msg", data=definition.encode())
        channel = writer.register_channel(topic=topic, message_encoding="ros1", schema_id=schema)
        if packets_topic:
            raw = writer.register_schema(name="velodyne_msgs/VelodyneScan", encoding="ros1msg", data=b"Header header\nVelodynePacket[] packets\n")
            packets = writer.register_channel(topic=packets_topic, message_encoding="ros1", schema_id=raw)
        for scan, stamp in zip(clouds, stamps):
            message = ros1.serialize_ros1(pointcloud2_message(ros1, scan, stamp, FIELD_LAYOUTS["ouster"]), "sensor_msgs/msg/PointCloud2")
            writer.add_message(channel, log_time=int(stamp * 1e9), data=message, publish_time=int(stamp * 1e9))
            if packets_topic:
                writer.add_message(packets, log_time=int(stamp * 1e9), data=b"\x00" * 16, publish_time=int(stamp * 1e9))
        writer.finish()
    return path


def test_an_mcap_of_the_ros1_profile_is_read_with_its_ros1_definitions(tmp_path, rng):
    clouds = [Scan(rng.normal(0, 10, (300, 3)), rng.uniform(0, 1, 300), time=np.linspace(0.0, 0.099, 300)) for _ in range(3)]
    stamps = [1_600_000_000.0 + 0.1 * i for i in range(3)]
    for packets in (None, "/velodyne_packets"):  # the sibling: a raw-packet topic beside the clouds is passed over
        path = _write_ros1_mcap(tmp_path / f"ros1-{bool(packets)}.mcap", clouds, stamps, packets_topic=packets)
        sequence = open_sequence(path)
        assert len(sequence) == 3 and np.allclose(sequence.times, stamps) and "header stamps" in sequence.times_from
        for cloud, i in zip(clouds, range(3)):
            scan = sequence.read(i)
            kept = np.isfinite(scan.xyz).all(axis=1)  # the ouster layout publishes a no-return point as NaN (is_dense false)
            assert kept.sum() > 200 and np.array_equal(scan.xyz[kept], cloud.xyz[kept])
            assert np.allclose(scan.intensity[kept] / 255, cloud.intensity[kept], atol=1 / 255)  # the layout writes 0..255
            assert scan.time_field == "t" and np.allclose(scan.time * 1e-9, cloud.time, atol=1e-9)  # ouster's uint32 ns
    with pytest.raises(DatasetError, match="VelodyneScan, not sensor_msgs/msg/PointCloud2: raw sensor packets") as caught:
        open_sequence(path, "/velodyne_packets")
    assert len(str(caught.value).splitlines()) == 1


def test_a_recording_of_raw_packets_only_says_that_scans_must_be_pointcloud2(tmp_path):
    ros1 = get_typestore(Stores.ROS1_NOETIC)
    for name in ("packets.mcap", "packets.bag"):
        path = tmp_path / name
        if name.endswith(".mcap"):
            from mcap.writer import Writer

            with open(path, "wb") as stream:
                writer = Writer(stream)
                writer.start(profile="ros1", library="test")
                schema = writer.register_schema(name="velodyne_msgs/VelodyneScan", encoding="ros1msg", data=b"Header header\n")
                channel = writer.register_channel(topic="/velodyne_packets", message_encoding="ros1", schema_id=schema)
                writer.add_message(channel, log_time=1, data=b"\x00" * 16, publish_time=1)
                writer.finish()
        else:  # the sibling: a ROS 1 bag of them
            with Ros1Writer(path) as writer:
                connection = writer.add_connection("/velodyne_packets", "std_msgs/msg/String", typestore=ros1)
                writer.write(connection, 1, ros1.serialize_ros1(ros1.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
        out = run("run", str(tmp_path / "nowhere"), str(path))
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
        with pytest.raises(DatasetError, match="reads scans only as PointCloud2") as caught:
            open_sequence(path)
        assert ("raw sensor packets" in str(caught.value)) == name.endswith(".mcap")


def test_a_run_written_as_mcap_replays_its_poses_tf_and_deskewed_scans(exported_small, tmp_path):
    """``snowlo run --mcap``: read back with rosbags, /odom and /tf are poses_tum.txt's poses at its stamps, and /points
    the scans in the sensor frame; the file is refused where it exists, and a bad name before any work."""
    from rosbags.highlevel import AnyReader

    from snowlo.runtime.poses import read_poses

    drive = write_sequence(tmp_path / "drive", SimConfig(frames=6, snow="none", seed=8, skew=True))  # scans with point times: deskewed
    out = run("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "runs"), "--mcap", str(tmp_path / "run.mcap"), "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    tum = np.loadtxt(tmp_path / "runs" / "latest" / "poses_tum.txt")
    poses = read_poses(tmp_path / "runs" / "latest" / "poses_tum.txt")
    assert summary["mcap"] == str(tmp_path / "run.mcap") and summary["deskewed_scans"] >= 4
    with AnyReader([tmp_path / "run.mcap"]) as reader:
        got = {topic: [] for topic in ("/odom", "/tf", "/points")}
        for connection, log_ns, raw in reader.messages():
            got[connection.topic].append((log_ns, reader.deserialize(raw, connection.msgtype)))
    assert all(len(messages) == len(tum) for messages in got.values())
    for (log_ns, odom), (_, tf), (_, cloud), row, pose in zip(got["/odom"], got["/tf"], got["/points"], tum, poses):
        stamp = odom.header.stamp.sec + odom.header.stamp.nanosec * 1e-9
        assert log_ns == round(row[0] * 1e9) and stamp == pytest.approx(row[0], abs=1e-9)  # the recording's stamps
        p, q = odom.pose.pose.position, odom.pose.pose.orientation
        assert np.allclose([p.x, p.y, p.z], pose[:3, 3], atol=1e-6) and np.allclose(np.abs(np.dot([q.x, q.y, q.z, q.w], row[4:])), 1.0, atol=1e-6)
        moved = tf.transforms[0]
        assert (moved.header.frame_id, moved.child_frame_id, odom.child_frame_id) == ("odom", "sensor", "sensor")
        assert np.allclose([moved.transform.translation.x, moved.transform.translation.y, moved.transform.translation.z], pose[:3, 3], atol=1e-6)
        assert cloud.header.frame_id == "sensor" and cloud.width == ModelConfig.small().points_per_level[0]
        xyz = np.frombuffer(cloud.data, dtype=np.float32).reshape(-1, 4)[:, :3]
        assert np.isfinite(xyz).all() and 1.0 < np.median(np.linalg.norm(xyz, axis=1)) < 80.0  # in the sensor frame
    again = run("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "runs"), "--mcap", str(tmp_path / "run.mcap"))
    assert again.returncode == 2 and "already exists" in again.stderr  # never overwritten, and refused before any work
    bad = run("run", str(exported_small[1]), str(drive), "--out", str(tmp_path / "runs2"), "--mcap", str(tmp_path / "run.bag"))
    assert bad.returncode == 2 and "must end in .mcap" in bad.stderr and not (tmp_path / "runs2").exists()
    assert not list(tmp_path.glob(".run.mcap.*"))  # no staging left behind
