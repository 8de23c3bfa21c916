"""``snowlo bench``: medians over repeats, all measured in one process on one simulated scan."""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Callable


from .config import ModelConfig
from .geometry import build_pyramid, farthest_point_sample, knn, prepare_frame, spherical_morans_i
from .io import Scan
from .preprocess import preprocess


def median_ms(fn: Callable[[], object], repeat: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def bench_scans(count: int = 2) -> list[Scan]:
    """Consecutive clear hdl64 scans of the simulator (~112k points each)."""
    from .simulator import SimConfig, Simulator

    sim = Simulator(SimConfig(frames=count, snow="none", seed=42))
    return [Scan(p[:, :3], p[:, 3], name=f"sim{i}") for i, (p, _) in enumerate(sim.scan(i) for i in range(count))]


def host_rows(scans: list[Scan], cfg: ModelConfig, repeat: int) -> list[tuple[str, float]]:
    n0, n1 = cfg.points_per_level[:2]
    pre = preprocess(scans[0], n0)
    xyz = pre.xyz
    pyramid = build_pyramid(xyz, cfg)
    return [
        (f"preprocess one {len(scans[0].xyz) // 1000}k-point scan (crop, ground, voxel, normals)", median_ms(lambda: preprocess(scans[0], n0), repeat)),
        (f"exact FPS {n0} -> {n1}", median_ms(lambda: farthest_point_sample(xyz, n1), repeat)),
        (f"kNN k={cfg.cost_volume_k}, {n0} in {n0}", median_ms(lambda: knn(xyz, xyz, cfg.cost_volume_k), repeat)),
        (f"Moran's I, {cfg.points_per_level[3]} patches x {cfg.patch_size}", median_ms(lambda: spherical_morans_i(xyz, pyramid.patch_idx), repeat)),
        ("pyramid (FPS chain + every kNN)", median_ms(lambda: build_pyramid(xyz, cfg), repeat)),
        ("prepare_frame (pyramid + mask + Moran's I)", median_ms(lambda: prepare_frame(xyz, pre.normals, pre.intensity, cfg), repeat)),
    ]


def runtime_rows(model_dir: str | Path, scans: list[Scan], repeat: int, threads: int | None) -> list[tuple[str, float]]:
    """Latency of each onnxruntime graph and of the whole pair / streaming step."""
    from .odometry import Odometry

    odo = Odometry(model_dir, threads=threads)
    frames = [odo.prepare(s) for s in scans[:2]]
    encoded = [odo.encode(f) for f in frames]
    rows = [("graph encoder", median_ms(lambda: odo.encode(frames[0]), repeat))]
    # replay each flow head on the inputs it saw in that pair
    captured: dict[str, dict] = {}
    run = {name: s.run for name, s in odo.sessions.items()}
    for name, session in odo.sessions.items():
        if name.startswith("flow_head"):
            session.run = lambda feeds, name=name: captured.setdefault(name, feeds) and run[name](feeds)
    odo.estimate_encoded(encoded[1], encoded[0])
    for name in run:
        odo.sessions[name].run = run[name]
    for l in (3, 2, 1, 0):
        rows.append((f"graph flow_head{l}", median_ms(lambda: run[f"flow_head{l}"](captured[f"flow_head{l}"]), repeat)))
    rows.append(("pose estimator: 4 flow heads + host kNN + solves", median_ms(lambda: odo.estimate_encoded(encoded[1], encoded[0]), repeat)))
    odo.reset()
    odo.register(scans[0])
    rows.append(("register(): one new scan end to end", median_ms(lambda: odo.register(scans[1]), repeat, warmup=1)))
    return rows
