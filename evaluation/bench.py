"""``snowlo bench``: medians of every stage of a deployed frame, beside Open3D ICP-po2pl and the torch
model on the same scans, in one process; ratios are of figures measured in that same run."""

from __future__ import annotations

import importlib.util
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..runtime.config import ModelConfig
from ..runtime.errors import UsageError
from ..runtime.geometry import KnnIndex, build_pyramid, farthest_point_sample, spherical_morans_i
from ..runtime.io import Scan
from ..runtime.preprocess import PreprocessConfig, frame_from_scan, preprocess
from ..runtime.process import peak_rss_mb
from ..runtime.threads import SINGLE_THREADED_BLAS


def median_ms(fn: Callable[[], object], repeat: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


@dataclass
class BenchReport:
    scans: str  # where the scans came from
    points: int  # median raw points per scan
    rows: list[tuple[str, float]] = field(default_factory=list)  # (stage, median ms)
    ratios: list[tuple[str, float]] = field(default_factory=list)
    peak_rss_mb: float = 0.0
    graphs: list[dict] = field(default_factory=list)  # with profile: per graph ms, MACs, top ops
    gemm_peak_gflops: float | None = None

    def to_dict(self) -> dict:
        return {
            "scans": self.scans,
            "points": self.points,
            "median_ms": dict(self.rows),
            "ratios": dict(self.ratios),
            "peak_rss_mb": self.peak_rss_mb,
            **({"graphs": self.graphs, "gemm_peak_gflops": self.gemm_peak_gflops} if self.graphs else {}),
        }


def simulated_scans(count: int) -> list[Scan]:
    """Consecutive clear hdl64 scans of the simulator (~112k points each)."""
    from ..sim.simulator import SimConfig, Simulator

    sim = Simulator(SimConfig(frames=count, snow="none", seed=42))
    return [Scan(p[:, :3], p[:, 3], name=f"sim{i}") for i, (p, _) in enumerate(sim.scan(i) for i in range(count))]


def folder_scans(data: Path, count: int) -> list[Scan]:
    from ..runtime.sources import open_sequence

    sequence = open_sequence(data)
    if len(sequence) < 2:
        raise UsageError(f"{data}: bench needs at least 2 scans, found {len(sequence)}")
    return [sequence.read(i) for i in range(min(count, len(sequence)))]


def deskew_row(scan: Scan, repeat: int) -> tuple[str, float]:
    """Reading the scan's point times and moving every point to its reference instant (deskew.py), by a 2 m step;
    a scan without a time field gets each point's time from its azimuth (a 10 Hz spin)."""
    from ..runtime.deskew import deskewed, point_times

    if scan.time is None:
        azimuth = np.arctan2(scan.xyz[:, 1], scan.xyz[:, 0])
        scan = Scan(scan.xyz, scan.intensity, name=scan.name, time=(azimuth + np.pi) / (2 * np.pi) * 0.1, time_field="t")
    step = np.eye(4)
    step[:3, 3] = (2.0, 0.0, 0.0)

    def once():
        seconds, _ = point_times(scan, 0.1)
        return deskewed(scan, seconds, step, 0.1)

    return (f"deskew: point times and every point moved ({len(scan.xyz) // 1000}k points; deskew.py)", median_ms(once, repeat))


def host_rows(scans: list[Scan], cfg: ModelConfig, repeat: int) -> list[tuple[str, float]]:
    """What the vehicle runs per frame before the graphs, with the deployment's preprocessing config
    and threading (numpy's BLAS at one thread, as Odometry runs it: runtime/threads.py)."""
    from scipy.spatial import cKDTree

    pre_cfg = PreprocessConfig.for_model(cfg)
    n0, n1 = cfg.points_per_level[:2]
    with SINGLE_THREADED_BLAS:
        pre = preprocess(scans[0], n0, pre_cfg)
        xyz, k = pre.xyz, cfg.cost_volume_k
        pyramid = build_pyramid(xyz, cfg)
        index = KnnIndex(xyz)
        return [
            (f"preprocess (crop, ground, voxels, normals; {len(scans[0].xyz) // 1000}k points)", median_ms(lambda: preprocess(scans[0], n0, pre_cfg), repeat)),
            (f"exact FPS {n0} -> {n1}", median_ms(lambda: farthest_point_sample(xyz, n1), repeat)),
            (f"kNN k={k}, {n0} in {n0}: pykdtree, tree reused (deployed)", median_ms(lambda: index.query(xyz, k), repeat)),
            (f"kNN k={k}, {n0} in {n0}: scipy cKDTree build + query", median_ms(lambda: cKDTree(xyz).query(xyz, k), repeat)),
            (f"Moran's I, {cfg.points_per_level[3]} patches x {cfg.patch_size}", median_ms(lambda: spherical_morans_i(xyz, pyramid.patch_idx), repeat)),
            ("pyramid + mask + Moran's I (frame_from_scan after preprocess)", median_ms(lambda: frame_from_scan(scans[0], cfg, preprocessed=pre), repeat)),
        ]


REGISTER = "register()"
OVERLAPPED = "snowlo run's loop: next scan prepared while the graphs run, per frame"
ICP_ROW = "ICP-po2pl (Open3D; 30 m, 0.2 m voxels, const. velocity), per frame"
KISS_ROW = "KISS-ICP (its defaults for a 100 m sensor), per frame"


def runtime_rows(
    model_dir: str | Path, scans: list[Scan], repeat: int, threads: int | None, profile: bool = False, baselines: dict | None = None
) -> tuple[list[tuple[str, float]], dict[str, float], list[dict]]:
    """Each onnxruntime graph, the pose estimator, and register() streaming over the scans, its passes taken in
    turn with those of ``baselines`` (name: one streaming pass; their medians come back among the figures); with
    ``profile``, each graph's top ops and MACs per run (graph_cost.py)."""
    baselines = baselines or {}
    from ..runtime.options import DeploymentOptions
    from ..runtime.refine import refinement_cloud

    odo = DeploymentOptions().odometry(model_dir, threads=threads)  # as snowlo run deploys it at 10 Hz
    frames = [odo.prepare(s) for s in scans[:2]]
    encoded = [odo.encode(f) for f in frames]
    rows = [("graph encoder", median_ms(lambda: odo.encode(frames[0]), repeat))]
    captured = {}  # replay each flow head on the inputs it saw in that pair
    heads = {name: s for name, s in odo.sessions.items() if name.startswith("flow_head")}
    for name, session in heads.items():
        session.on_run = lambda feeds, name=name: captured.setdefault(name, feeds)
    odo.estimate_encoded(encoded[1], encoded[0])
    for session in heads.values():
        session.on_run = None
    for l in (3, 2, 1, 0):
        rows.append((f"graph flow_head{l}", median_ms(lambda: heads[f"flow_head{l}"].run(captured[f"flow_head{l}"]), repeat)))
    rows.append(("pose estimator: 4 flow heads + host kNN + solves", median_ms(lambda: odo.estimate_encoded(encoded[1], encoded[0]), repeat)))
    deployed = median_ms(lambda: odo.estimate_encoded(encoded[1], encoded[0], finest_level=odo.finest_level), repeat)
    rows.append((f"pose estimator as deployed, to level {odo.finest_level}: {4 - odo.finest_level} flow heads + host kNN + solves", deployed))
    network_step = odo.estimate_encoded(encoded[1], encoded[0]).pose
    cloud = frames[0].refinement_cloud
    refine_cfg = odo.refinement
    rows.append(
        (f"refinement cloud: {refine_cfg.voxel_m:g} m voxels within {refine_cfg.range_m:g} m, normals ({len(cloud.xyz)} points; refine.py)",
         median_ms(lambda: refinement_cloud(scans[0].xyz, scans[0].intensity, refine_cfg, odo.config.mask_ratio if odo.config.use_mask else None), repeat))
    )  # fmt: skip
    rows += refinement_cloud_rows(scans[0], refine_cfg, odo.config.mask_ratio if odo.config.use_mask else None, repeat)
    rows.append(("refinement: point-to-plane iterations, one start (refine.py)", median_ms(lambda: odo.refine(encoded[1], encoded[0], network_step), repeat)))
    rows += nearest_rows(frames[1].refinement_cloud.xyz, cloud, network_step, refine_cfg.max_distance_m, repeat)
    pair = median_ms(lambda: odo.estimate_encoded(odo.encode(frames[1]), odo.encode(frames[0])), repeat)
    rows.append(("runtime pair: 2 encoders + pose estimator (preprocessed frames)", pair))
    streamed = {**baselines, REGISTER: lambda: streaming_pass(odo.register, odo.reset, scans), OVERLAPPED: lambda: overlapped_pass(odo, scans)}
    figures = interleaved_medians(streamed, repeat)
    rows.append((f"register(): streaming over {len(scans)} scans, per frame", figures[REGISTER]))
    if odo.local_map is not None and len(odo.local_map) > 1:  # as the streaming runs above left it
        scans_in_map, points = len(odo.local_map), len(odo.local_map.target().xyz)
        rows.append((f"local map: {scans_in_map} scans, {points} points (local_map.py, within register)", median_ms(odo.local_map.build, repeat)))
    rows.append((OVERLAPPED, figures[OVERLAPPED]))
    # profiled last: its sessions (and their thread pools) exist only after every timing above
    graphs = graph_profiles(odo, {"encoder": {k: v[None] for k, v in frames[0].arrays().items()}, **captured}, threads) if profile else []
    return rows, {"pair": pair, "register": figures.pop(REGISTER), "overlapped": figures.pop(OVERLAPPED), **figures}, graphs


def refinement_cloud_rows(scan: Scan, config, mask_ratio: float | None, repeat: int) -> list[tuple[str, float]]:
    """The refinement cloud's stages: the crop and mask with the voxels, the normals, the grid index."""
    from ..runtime.geometry import intensity_mask
    from ..runtime.nearest import NearestIndex
    from ..runtime.normals import normals_and_spread_at
    from ..runtime.voxels import voxel_downsample

    range2 = np.einsum("ij,ij->i", scan.xyz, scan.xyz)
    keep = (range2 <= config.range_m**2) & (range2 >= config.min_range_m**2)
    if mask_ratio is not None and scan.intensity is not None:
        keep &= intensity_mask(scan.intensity, mask_ratio)
    voxels = voxel_downsample(scan.xyz[keep], config.voxel_m)[0]
    normals_ms = median_ms(lambda: normals_and_spread_at(voxels, voxels, config.normal_radius_m, config.normal_max_nn, search="grid"), repeat)
    return [
        (
            f"  its {config.voxel_m:g} m voxels ({keep.sum() // 1000}k points in, {len(voxels)} out)",
            median_ms(lambda: voxel_downsample(scan.xyz[keep], config.voxel_m), repeat),
        ),
        (f"  its normals ({config.normal_max_nn} nearest within {config.normal_radius_m:g} m, grid)", normals_ms),
        ("  its grid index (nearest.py)", median_ms(lambda: NearestIndex(voxels.astype(np.float32), config.max_distance_m), repeat)),
    ]


def nearest_rows(source: np.ndarray, target, step: np.ndarray, reach: float, repeat: int) -> list[tuple[str, float]]:
    """One refinement iteration's search (each warped source voxel's nearest target voxel within reach):
    the deployed grid (nearest.py) beside pykdtree, each on a structure built once, as refine.py uses it."""
    from pykdtree.kdtree import KDTree

    from ..runtime.solver import transform_points

    warped = transform_points(step, source.astype(np.float64)).astype(np.float32)
    tree = KDTree(target.xyz, leafsize=16)
    what = f"nearest voxel within {reach:g} m, {len(warped)} in {len(target.xyz)}"
    return [
        (f"{what}: grid, reused (deployed; nearest.py)", median_ms(lambda: target.index.nearest(warped, reach), repeat)),
        (f"{what}: pykdtree, reused", median_ms(lambda: tree.query(warped, k=1, distance_upper_bound=reach), repeat)),
    ]


def graph_profiles(odo, feeds: dict[str, dict[str, np.ndarray]], threads: int | None) -> list[dict]:
    """Per graph (encoder once, each flow head once per frame): ms per run, MACs, top op types and nodes."""
    from ..runtime.sessions import session_options
    from .graph_cost import profile_graph

    out = []
    for name in ("encoder", "flow_head3", "flow_head2", "flow_head1", "flow_head0"):
        p = profile_graph(name, odo.model_dir.graph_bytes[name], feeds[name], session_options(threads))
        out.append(
            {
                "graph": name,
                "ms": p.ms_per_run,
                "macs": p.macs,
                "top_ops": [{"op": op, "ms": ms, "share": share} for op, ms, share in p.top_ops()],
                "top_nodes": [{"op": op, "node": node, "output": shape, "ms": ms} for (op, node, shape), ms in p.node_ms.most_common(3)],
            }
        )
    return out


def overlapped_pass(odo, scans: list[Scan]) -> list[float]:
    """Wall time per frame of one pass of the run pipeline's overlapped loop (``runtime.pipeline.prepared_frames``),
    with the BLAS limit held around the loop as ``run_sequence`` holds it (runtime/threads.py)."""
    from ..runtime.pipeline import prepared_frames

    times = []
    odo.reset()
    with SINGLE_THREADED_BLAS:
        t0 = time.perf_counter()
        for i, (_, frame, _) in enumerate(prepared_frames(odo, scans, lambda scan: scan)):
            odo.register_frame(frame)
            now = time.perf_counter()
            if i:  # the first frame has no pair and nothing to overlap with
                times.append((now - t0) * 1e3)
            t0 = now
    return times


def streaming_pass(register: Callable[[Scan], object], reset: Callable[[], None], scans: list[Scan]) -> list[float]:
    """Time of ``register`` per frame over one pass of the scans (the first has no pair)."""
    reset()
    register(scans[0])
    times = []
    for scan in scans[1:]:
        t0 = time.perf_counter()
        register(scan)
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def interleaved_medians(passes: dict[str, Callable[[], list[float]]], repeat: int, rounds: int = 3) -> dict[str, float]:
    """The median per frame of each method, its passes taken in turn with the others' (at least ``rounds`` each,
    and ``repeat`` frames), the order rotated every round: this VM's speed drifts by 10-30 % over a minute, and
    a ratio of two figures timed a minute apart measures the drift as much as the methods."""
    times: dict[str, list[float]] = {name: [] for name in passes}
    names = list(passes)
    done = 0
    while done < rounds or min(len(t) for t in times.values()) < repeat:
        for name in names[done % len(names) :] + names[: done % len(names)]:
            times[name] += passes[name]()
        done += 1
    return {name: statistics.median(t) for name, t in times.items()}


def streaming_ms(register: Callable[[Scan], object], reset: Callable[[], None], scans: list[Scan], repeat: int) -> float:
    """Median time of ``register`` per frame, streaming over the scans."""
    return interleaved_medians({"register": lambda: streaming_pass(register, reset, scans)}, repeat, rounds=1)["register"]


def overlapped_ms(odo, scans: list[Scan], repeat: int) -> float:
    """Median wall time per frame of the overlapped loop (``overlapped_pass``)."""
    return interleaved_medians({"overlapped": lambda: overlapped_pass(odo, scans)}, repeat, rounds=1)["overlapped"]


def torch_pair_ms(checkpoint: Path, scans: list[Scan], repeat: int) -> tuple[str, float]:
    """The torch eager forward of one pair (the checkpoint's config), on the frames the runtime sees."""
    import torch

    from ..model import FrameInputs, load_checkpoint

    net = load_checkpoint(checkpoint).eval()
    cfg = net.config
    pre_cfg = PreprocessConfig.for_model(cfg)
    src, tgt = (FrameInputs.from_frames([frame_from_scan(s, cfg, pre_cfg)]) for s in (scans[1], scans[0]))
    with torch.inference_mode():
        ms = median_ms(lambda: net(src, tgt), max(3, repeat // 3))
    return f"torch eager forward, one pair ({torch.get_num_threads()} threads)", ms


def export_in_child(checkpoint: Path, out_dir: Path) -> Path:
    """Export in a child process: torch's thread pool, once started, slows the onnxruntime graphs
    timed after it in the same process (the encoder by ~60 % here), which would flatter nothing but
    falsify the figures. The torch forward is timed last for the same reason."""
    code = "import sys; from snowlo.export import export_model; export_model(sys.argv[1], sys.argv[2])"
    done = subprocess.run([sys.executable, "-c", code, str(checkpoint), str(out_dir)], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"exporting {checkpoint} for the bench failed:\n{done.stderr[-2000:]}")
    return out_dir


def run_bench(
    model_dir: Path | None,
    scans: list[Scan],
    source: str,
    repeat: int,
    threads: int | None,
    checkpoint: Path | None,
    icp: bool = True,
    profile: bool = False,
) -> BenchReport:
    """``icp=False`` leaves out the ICP-po2pl row (Open3D not installed); ``profile`` adds each graph's
    top ops and MACs, against this machine's GEMM peak."""
    from ..runtime.manifest import open_model_dir
    from ..runtime.options import DeploymentOptions

    cfg = open_model_dir(model_dir).config if model_dir is not None else ModelConfig()
    cfg = cfg.deployed(*DeploymentOptions().network_at(None)[1:])  # the host side of the model timed, as deployed at 10 Hz
    report = BenchReport(source, int(np.median([len(s.xyz) for s in scans])))
    report.rows += host_rows(scans, cfg, repeat)
    report.rows.append(deskew_row(scans[0], repeat))
    baselines = {}  # one streaming pass each, timed in turn with register()'s (interleaved_medians)
    if icp:
        from .baselines import IcpPointToPlane

        icp_baseline = IcpPointToPlane(max_range=30.0)
        baselines[ICP_ROW] = lambda: streaming_pass(icp_baseline.register, icp_baseline.reset, scans)
    if importlib.util.find_spec("kiss_icp") is not None:
        from .baselines import KissIcp

        peer = KissIcp()
        baselines[KISS_ROW] = lambda: streaming_pass(peer.register, peer.reset, scans)
    if model_dir is not None:
        rows, figures, report.graphs = runtime_rows(model_dir, scans, repeat, threads, profile, baselines)
    else:
        rows, figures = [], interleaved_medians(baselines, repeat) if baselines else {}
    report.rows += [(name, figures[name]) for name in baselines] + rows
    icp_ms = figures.get(ICP_ROW)
    if model_dir is not None:
        if profile:
            from .graph_cost import gemm_peak_gflops

            report.gemm_peak_gflops = gemm_peak_gflops()
        if icp_ms is not None:
            report.ratios.append(("register() / ICP-po2pl", figures["register"] / icp_ms))
            report.ratios.append(("snowlo run's overlapped loop / ICP-po2pl", figures["overlapped"] / icp_ms))
        if checkpoint is not None:
            name, torch_ms = torch_pair_ms(checkpoint, scans, repeat)
            report.rows.append((name, torch_ms))
            report.ratios.append(("torch eager pair / runtime pair", torch_ms / figures["pair"]))
    report.peak_rss_mb = peak_rss_mb()
    return report


def write_bin_folder(scans: list[Scan], folder: Path) -> Path:
    """The scans as KITTI .bin files (x, y, z, intensity float32) in a new ``folder``."""
    folder.mkdir(parents=True)
    for i, scan in enumerate(scans):
        np.hstack([scan.xyz, scan.intensity[:, None]]).astype(np.float32).tofile(folder / f"{i:06d}.bin")
    return folder


def source_read_rates(scans: list[Scan], workdir: Path, repeat: int) -> list[tuple[str, float, float, float]]:
    """The same scans as a KITTI folder, a ROS 1 bag, a ROS 2 bag (sqlite3) and an MCAP file:
    (source, ms to open it (indexing a recording), scans read per second in order, MB read per second)."""
    from ..runtime.sources import open_sequence
    from ..sim.recordings import write_recording

    stamps = 1.7e9 + 0.1 * np.arange(len(scans))
    sources = {"KITTI folder (.bin)": write_bin_folder(scans, workdir / "kitti" / "velodyne").parent}
    for kind, name in (("ros1", "ROS 1 bag"), ("ros2", "ROS 2 bag (sqlite3)"), ("mcap", "MCAP file")):
        sources[name] = write_recording(workdir / (f"{kind}.bag" if kind == "ros1" else kind), scans, stamps, kind=kind, layout="velodyne")
    megabytes = sum(s.xyz.nbytes * 4 / 3 for s in scans) / 1e6  # x, y, z, intensity as float32
    rows = []
    for name, path in sources.items():
        open_ms = median_ms(lambda: open_sequence(path), repeat)
        sequence = open_sequence(path)
        read_ms = median_ms(lambda: [sequence.read(i) for i in range(len(sequence))], repeat)
        rows.append((name, open_ms, len(sequence) / read_ms * 1e3, megabytes / read_ms * 1e3))
    return rows


_SCALING_CHILD = """
import json, sys
from pathlib import Path
from snowlo.evaluation.bench import overlapped_ms, streaming_ms
from snowlo.runtime.process import peak_rss_mb
from snowlo.runtime.odometry import Odometry
from snowlo.runtime.sources import open_sequence
model_dir, data, points, repeat, threads = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
sequence = open_sequence(data)
scans = [sequence.read(i) for i in range(len(sequence))]
odo = Odometry(model_dir, threads=int(threads) if threads != "-" else None, points_l0=points)
register = streaming_ms(odo.register, odo.reset, scans, repeat)
overlapped = overlapped_ms(odo, scans, repeat)
print(json.dumps({"register_ms": register, "overlapped_ms": overlapped, "peak_rss_mb": peak_rss_mb()}))
"""


def point_scaling_rows(model_dir: Path, scans: list[Scan], counts: list[int], workdir: Path, repeat: int, threads: int | None) -> list[tuple[int, dict]]:
    """(N0, {register_ms, overlapped_ms, peak_rss_mb}) of the same graphs at each N0, each in a process of
    its own, so that the peak RSS is that N0's and not the largest one's so far."""
    import json

    folder = write_bin_folder(scans, workdir / "scans")
    rows = []
    for count in counts:
        args = [str(model_dir), str(folder), str(count), str(repeat), str(threads) if threads else "-"]
        done = subprocess.run([sys.executable, "-c", _SCALING_CHILD, *args], capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"timing N0 = {count} failed:\n{done.stderr[-2000:]}")
        rows.append((count, json.loads(done.stdout.strip().splitlines()[-1])))
    return rows


def fleet_against_sequential(model_dir: Path, root: Path, drives: int, frames: int, workers: int) -> dict:
    """Frames per second over the same simulated drives and model, three ways: ``snowlo run`` once per drive, one
    process after another (the shell loop a fleet replaces); the drives one after another in one warm process (all
    cores each, the next scan prepared beside the graphs); and ``snowlo fleet`` with ``workers`` tasks of one core
    each, Ray's start-up included. The ratios are the fleet's rate over each of the two."""
    from ..runtime.pipeline import RunOptions, run_sequence
    from ..sim.simulator import SimConfig, write_sequence
    from .fleet import FleetOptions, discover_logs, run_fleet

    for seed in range(drives):
        write_sequence(root / "drives" / f"drive{seed:02d}", SimConfig(frames=frames, snow="light", seed=700 + seed))
    logs = discover_logs([str(root / "drives")])
    t0 = time.perf_counter()
    for log in logs:
        cmd = [sys.executable, "-m", "snowlo", "run", str(model_dir), str(log), "--out", str(root / "shell-loop")]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    shell_loop = time.perf_counter() - t0
    t0 = time.perf_counter()
    for log in logs:
        run_sequence(model_dir, log, root / "one-process", options=RunOptions())
    one_process = time.perf_counter() - t0
    fleet = run_fleet(model_dir, logs, root / "fleet", FleetOptions(threads=1, cpus=workers))
    total = drives * frames
    fleet_fps = fleet.frames / fleet.wall_s
    return {
        "frames": total,
        "snowlo run per drive, one after another: s": shell_loop,
        "snowlo run per drive, one after another: fps": total / shell_loop,
        "one process, drives one after another: s": one_process,
        "one process, drives one after another: fps": total / one_process,
        "snowlo fleet: s": fleet.wall_s,
        "snowlo fleet: fps": fleet_fps,
        "fleet / snowlo run per drive": fleet_fps / (total / shell_loop),
        "fleet / one process": fleet_fps / (total / one_process),
    }


def realtime_replay(model_dir: Path, data: Path, workdir: Path, speed: float = 1.0, max_frames: int | None = None, threads: int | None = None) -> dict:
    """``snowlo run --realtime`` over ``data`` at ``speed`` times its own rate: frames processed against delivered, the
    latency percentiles, the scans passed over; with ground truth, the same scans run frame by frame beside it, and
    both trajectories' metrics (what keeping up costs in accuracy)."""
    from ..runtime.pipeline import RunOptions, run_sequence

    live = run_sequence(model_dir, data, workdir / "realtime", options=RunOptions(threads=threads, max_frames=max_frames, realtime=True, realtime_speed=speed))
    figures = {**live.realtime_summary(), "frame_rate_hz": live.sequence.frame_rate_hz, "speed": speed, "metrics": live.metrics}
    if live.metrics is not None:
        every = run_sequence(model_dir, data, workdir / "every", options=RunOptions(threads=threads, max_frames=max_frames))
        figures["metrics_every_frame"] = every.metrics
    return figures
