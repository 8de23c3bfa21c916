"""Odometry methods side by side on one sequence with ground truth: snowlo's deployments and the baselines."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..runtime.options import NETWORK_ONLY, DeploymentOptions
from ..runtime.refine import Refinement

# each snowlo row is a deployment (runtime/options.py): the runtime as deployed, and with steps switched off
SNOWLO_VARIANTS = {
    "snowlo (runtime)": DeploymentOptions(),
    "snowlo, no refinement": DeploymentOptions(refinement=None),
    "snowlo, refinement from the prior": DeploymentOptions(refinement=Refinement(starts="prior")),
    "snowlo, mask off": DeploymentOptions(mask=False),
    "snowlo, no prior": DeploymentOptions(prior=False),
    "snowlo, no deskewing": DeploymentOptions(deskew=False),
    "snowlo, deskewed again": DeploymentOptions(deskew_again=True),
    "snowlo, deskewed to the stamp": DeploymentOptions(stamp="auto"),  # the default before 2026-12-21
    "snowlo, car platform": DeploymentOptions(platform="car"),
    "network + ground alignment": DeploymentOptions(guard=False, prior=False, refinement=None),
    "network only": DeploymentOptions(ground_alignment=False, guard=False, prior=False, refinement=None),
    # the network as deployed (from the constant-velocity prior), nothing after it: snowlo run --no-refine --no-ground-alignment --no-guard
    "network only, from the prior": DeploymentOptions(ground_alignment=False, guard=False, refinement=None),
    "network only, mask off": DeploymentOptions(mask=False, ground_alignment=False, guard=False, prior=False, refinement=None),
}
BASELINES = ("ICP-po2pl (Open3D)", "ICP-po2pl + mask", "KISS-ICP", "KISS-ICP (deskew)", "constant velocity")  # KISS-ICP where installed
METHODS = ("snowlo (runtime)", "snowlo, no refinement", "snowlo, mask off", "network only", "ICP-po2pl (Open3D)", "constant velocity")
CAR_BASELINES = ("ICP-po2pl (Open3D)", "ICP-po2pl + mask", "KISS-ICP", "constant velocity")
DESKEW_VARIANTS = ("snowlo, deskewed again", "snowlo, deskewed to the stamp", "snowlo, no deskewing")
REPORT_METHODS = (*(k for k in SNOWLO_VARIANTS if k not in (*DESKEW_VARIANTS, "snowlo, car platform")), *CAR_BASELINES)
NETWORK_ALONE = ("network only", "network only, from the prior")  # from the identity; as deployed (the gate's)
HELD_OUT_METHODS = ("snowlo (runtime)", "snowlo, no refinement", "snowlo, refinement from the prior", "snowlo, mask off", *NETWORK_ALONE, *CAR_BASELINES)
# a handheld or indoor set: the platform's deployment beside a car's limits and ground alignment
PLATFORM_METHODS = ("snowlo (runtime)", "snowlo, car platform", "snowlo, no refinement", *NETWORK_ALONE, "ICP-po2pl + mask", "KISS-ICP", "constant velocity")
# a skewed set: snowlo and KISS-ICP each with and without deskewing
SKEW_METHODS = (
    "snowlo (runtime)", *DESKEW_VARIANTS, *NETWORK_ALONE,
    "ICP-po2pl + mask", "KISS-ICP", "KISS-ICP (deskew)", "constant velocity",
)  # fmt: skip
UNSKEWED_METHODS = tuple(m for m in SKEW_METHODS if "deskew" not in m)  # nothing to deskew


@dataclass
class MethodResult:
    poses: np.ndarray
    ms_per_frame: float
    t_rel: float = float("nan")
    r_rel: float = float("nan")
    ate: float = float("nan")
    replaced: int | None = None  # steps the motion guard replaced (None: no guard)
    overruled: int | None = None  # steps over the translation change limit the guard kept by their fit (None: no guard)
    aligned: int | None = None  # steps whose z, roll, pitch came from the ground planes (None: off)
    offsets_s: np.ndarray | None = None  # each pose's instant after its scan's stamp (deskewing's reference; None: 0)


def compare_methods(
    model_dir: Path, seq_dir: Path, threads: int | None = None, methods=METHODS, platform: str = "car"
) -> tuple[np.ndarray, dict[str, MethodResult], tuple]:
    """Run each method over the sequence; evaluate against its ground truth. Returns (gt, results, the segments used).
    ``platform``: what carries the sensor, for every snowlo row but "snowlo, car platform"."""
    import importlib.util

    from snowlo.evaluation.baselines import IcpPointToPlane, KissIcp, constant_velocity
    from snowlo.runtime.metrics import evaluate_trajectory, fitting_lengths, segments_label
    from snowlo.runtime.poses import compose_steps, truth_at_instants
    from snowlo.runtime.sources import open_sequence
    from snowlo.runtime.steps import StepPostprocess

    seq = open_sequence(seq_dir)
    scans = [seq.read(i) for i in range(len(seq))]
    stamps = seq.stamps(np.arange(len(seq)))
    gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses
    results: dict[str, MethodResult] = {}
    network: dict[tuple, tuple[list, float]] = {}  # (use_mask, the network's extent) -> (step records, ms per frame)
    for name in methods:
        if name == "constant velocity":
            results[name] = MethodResult(constant_velocity(gt), 0.0)
        elif name in BASELINES:
            if name.startswith("KISS-ICP") and importlib.util.find_spec("kiss_icp") is None:
                continue  # an optional peer (pip install kiss-icp), not a dependency
            if name.startswith("KISS-ICP"):
                method = KissIcp(deskew=name.endswith("(deskew)"))
            else:
                method = IcpPointToPlane(mask_ratio=0.01 if name.endswith("mask") else None)
            t0 = time.perf_counter()
            poses = np.stack([method.register(s) for s in scans])
            results[name] = MethodResult(poses, (time.perf_counter() - t0) / len(scans) * 1e3)
            if getattr(method, "deskew", False):  # KISS-ICP deskews to the middle of each sweep: its poses are for then
                results[name].offsets_s = np.array([sweep_middle_s(s, stamps, i) for i, s in enumerate(scans)])
        else:
            v = SNOWLO_VARIANTS[name]
            v = v if name == "snowlo, car platform" else replace(v, platform=platform)
            if v.streamed:  # a streaming run of its own, as snowlo run does it
                steps, ms, offsets = _stream(v.odometry(model_dir, seq.frame_rate_hz, threads), scans, stamps)
            else:  # the network's steps from the identity, run once per mask and level setting; this row's post-processing replayed
                network_key = (v.mask, v.network_at(seq.frame_rate_hz))
                if network_key not in network:
                    alone = replace(NETWORK_ONLY, mask=v.mask, finest_level=v.finest_level, points_l0=v.points_l0, fast_from_hz=v.fast_from_hz)
                    network[network_key] = _stream(alone.odometry(model_dir, seq.frame_rate_hz, threads), scans, stamps)
                records, ms, offsets = network[network_key]
                steps = _replayed(StepPostprocess(v.ground(), v.motion_limits(seq.frame_rate_hz)), records)
            results[name] = MethodResult(
                compose_steps([s.step for s in steps]), ms,
                replaced=sum(s.replaced is not None for s in steps) if v.guard else None,
                overruled=sum(s.overruled is not None for s in steps) if v.guard else None,
                aligned=sum(s.ground_aligned for s in steps) if v.ground_alignment else None,
                offsets_s=offsets,
            )  # fmt: skip
    for r in results.values():  # each held against the truth at its poses' own instants
        truth = gt if r.offsets_s is None else truth_at_instants(gt, stamps, np.arange(len(gt)), r.offsets_s)
        m = evaluate_trajectory(truth, r.poses)
        r.t_rel, r.r_rel, r.ate = m.t_rel_percent, m.r_rel_deg_per_100m, m.ate_m
    return gt, results, segments_label(fitting_lengths(gt))


def _replayed(post, records: list) -> list:
    """``post`` (a StepPostprocess) applied to a network-only stream's records, as that row's own stream
    would have: a scan the stream coasted over takes this row's previous step (Odometry.coast)."""
    from snowlo.runtime.steps import StepRecord

    steps, coasted, gap = [], None, 1
    for r in records:
        if r.skipped is None:
            steps.append(post(r.raw, *r.planes, coasted=coasted, gap=gap))
            coasted, gap = None, 1
        else:
            step = steps[-1].motion if steps else np.eye(4)
            coasted, gap = (step if coasted is None else coasted @ step), gap + 1
            steps.append(StepRecord(step=step, skipped=r.skipped))
    return steps


def _stream(odometry, scans, stamps) -> tuple[list, float, np.ndarray]:
    """The StepRecord of every pair of a streaming run over ``scans`` (at their ``stamps``), its ms per frame, and
    each pose's instant after its scan's stamp (Odometry.pose_offset_s)."""
    t0, records, offsets = time.perf_counter(), [], []
    for scan, stamp in zip(scans, stamps):
        odometry.register(scan, float(stamp))
        records.append(odometry.last)
        offsets.append(odometry.pose_offset_s)
    return records[1:], (time.perf_counter() - t0) / len(scans) * 1e3, np.array(offsets)


def sweep_middle_s(scan, stamps: np.ndarray, index: int) -> float:
    """The middle of a scan's sweep after its stamp (0 without per-point time): KISS-ICP's deskewing reference."""
    from snowlo.runtime.deskew import point_times

    interval = float(stamps[index] - stamps[index - 1]) if index > 0 else float(stamps[1] - stamps[0]) if len(stamps) > 1 else 0.1
    return point_times(scan, interval, "middle", float(stamps[index]))[1].offset_s if scan.time is not None else 0.0


def plotted(results: dict[str, MethodResult]) -> dict[str, np.ndarray]:
    """Trajectories for the plot: the network-only rows are left out, one wild step would set its scale."""
    return {k: v.poses for k, v in results.items() if k != "constant velocity" and not k.startswith("network")}


def result_cells(name: str, r: MethodResult) -> tuple[str, ...]:
    ms = f"{r.ms_per_frame:.0f}" if r.ms_per_frame else "-"
    aligned = "-" if r.aligned is None else str(r.aligned)
    replaced = "-" if r.replaced is None else str(r.replaced)
    return name, f"{r.t_rel:.2f}", f"{r.r_rel:.2f}", f"{r.ate:.2f}", ms, aligned, replaced
