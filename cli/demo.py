"""``snowlo demo``: simulate snow, export the bundled checkpoint, run the runtime, compare with ICP."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table



def bundled_checkpoint() -> Path | None:
    """The checkpoint shipped inside the package (snowlo/data/snowlo-sim.pt), if this install has it."""
    import snowlo

    path = Path(snowlo.__file__).resolve().parent / "data" / "snowlo-sim.pt"
    return path if path.is_file() else None


def run_demo(out: Path, frames: int, seed: int, snow: str, console: Console, threads: int | None = None) -> dict:
    import torch

    from snowlo.export import export_model
    from snowlo.model import ModelConfig, SnowLO, save_checkpoint
    from snowlo.runtime.baselines import IcpPointToPlane, constant_velocity
    from snowlo.runtime.dataset import open_sequence
    from snowlo.runtime.io import read_scan
    from snowlo.runtime.metrics import absolute_trajectory_error, fitting_lengths, kitti_errors
    from snowlo.runtime.odometry import Odometry
    from snowlo.runtime.plot import plot_trajectories
    from snowlo.runtime.simulator import SimConfig, write_sequence

    t_demo = time.perf_counter()
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: already exists and is not empty; choose a new --out (earlier demos are kept)")
    out.mkdir(parents=True, exist_ok=True)
    # 1. data
    t0 = time.perf_counter()
    seq_dir = write_sequence(out / "sequence", SimConfig(frames=frames, snow=snow, seed=seed))
    console.print(f"[bold]1/4[/bold] simulated {frames} scans, snow '{snow}', seed {seed} -> {seq_dir} ({time.perf_counter() - t0:.1f} s)")
    # 2. checkpoint -> model directory
    ckpt = bundled_checkpoint()
    if ckpt is None:
        torch.manual_seed(0)
        ckpt = save_checkpoint(SnowLO(ModelConfig()), out / "untrained.pt")
        console.print("[bold yellow]note:[/bold yellow] no trained checkpoint is bundled with this install: using a freshly "
                      "initialised model, whose poses are meaningless (near identity). The numbers below show the pipeline, not accuracy.")  # fmt: skip
    t0 = time.perf_counter()
    model_dir = export_model(ckpt, out / "model")
    console.print(f"[bold]2/4[/bold] exported {ckpt.name} -> {model_dir} ({time.perf_counter() - t0:.1f} s)")
    # 3. runtime, its mask ablation, and ICP on the same scans
    seq = open_sequence(seq_dir)
    scans = [read_scan(p) for p in seq.scans]
    gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses
    results: dict[str, tuple[np.ndarray, float]] = {}
    for name, runner in (
        ("snowlo (runtime)", Odometry(model_dir, threads=threads)),
        ("snowlo, mask off", Odometry(model_dir, threads=threads, use_mask=False)),
        ("ICP-po2pl (Open3D)", IcpPointToPlane()),
    ):
        t0 = time.perf_counter()
        poses = np.stack([runner.register(s) for s in scans])
        results[name] = (poses, (time.perf_counter() - t0) / len(scans) * 1e3)
    results["constant velocity"] = (constant_velocity(gt), 0.0)
    console.print(f"[bold]3/4[/bold] ran the runtime (with and without the mask) and ICP on {len(scans)} scans")
    # 4. evaluation
    lengths = fitting_lengths(gt)
    label = "KITTI 100..800 m" if lengths[0] == 100 else f"{lengths[0]:.0f}..{lengths[-1]:.0f} m (short sequence)"
    table = Table(title=f"{frames} simulated scans in '{snow}' snow, segments {label}")
    for col in ("method", "t_rel (%)", "r_rel (deg/100 m)", "ATE (m)", "ms / frame"):
        table.add_column(col, justify="left" if col == "method" else "right")
    summary = {}
    for name, (poses, ms) in results.items():
        t_rel, r_rel = kitti_errors(gt, poses, lengths)
        ate = absolute_trajectory_error(gt, poses)
        summary[name] = {"t_rel_percent": t_rel, "r_rel_deg_per_100m": r_rel, "ate_m": ate, "ms_per_frame": ms}
        table.add_row(name, f"{t_rel:.2f}", f"{r_rel:.2f}", f"{ate:.3f}", f"{ms:.0f}" if ms else "-")
    plot = plot_trajectories(out / "trajectory.png", gt, {k: v[0] for k, v in results.items() if k != "constant velocity"},
                             title=f"snowlo demo: {frames} scans, '{snow}' snow (top view)")  # fmt: skip
    console.print(f"[bold]4/4[/bold] evaluated against the simulator's ground truth")
    console.print(table)
    console.print(f"plot: {plot}    demo wall time {time.perf_counter() - t_demo:.0f} s")
    return summary
