"""``snowlo demo``: simulate a snowy drive, export the bundled model, run it beside ICP, evaluate, plot."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..data import bundled_checkpoint
from ..runtime.files import OutputExistsError
from .methods import MethodResult, compare_methods, plotted


@dataclass
class DemoResult:
    title: str
    results: dict[str, MethodResult]
    plot: Path
    wall_s: float


def checkpoint_or_untrained(out: Path, say: Callable[[str], None]) -> Path:
    ckpt = bundled_checkpoint()
    if ckpt is not None:
        return ckpt
    import torch

    from snowlo.model import ModelConfig, SnowLO, save_checkpoint

    torch.manual_seed(0)
    say(
        "note: no trained checkpoint is bundled with this install: using a freshly initialised "
        "model, whose poses are meaningless (near identity). The numbers below show the pipeline, not accuracy."
    )
    return save_checkpoint(SnowLO(ModelConfig()), out / "untrained.pt")


def run_demo(out: Path, frames: int, seed: int, snow: str, say: Callable[[str], None], threads: int | None = None) -> DemoResult:
    from snowlo.evaluation.plot import plot_trajectories
    from snowlo.export import export_model
    from snowlo.sim.simulator import SimConfig, write_sequence

    t_demo = time.perf_counter()
    if out.exists() and any(out.iterdir()):
        raise OutputExistsError(f"{out}: already exists and is not empty; choose a new --out (earlier demos are kept)")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    seq_dir = write_sequence(out / "sequence", SimConfig(frames=frames, snow=snow, seed=seed))
    say(f"1/4 simulated {frames} scans, snow '{snow}', seed {seed} -> {seq_dir} ({time.perf_counter() - t0:.1f} s)")
    ckpt = checkpoint_or_untrained(out, say)
    t0 = time.perf_counter()
    model_dir = export_model(ckpt, out / "model")
    say(f"2/4 exported {ckpt.name} -> {model_dir} ({time.perf_counter() - t0:.1f} s)")
    gt, results, segments = compare_methods(model_dir, seq_dir, threads)
    say(f"3/4 ran the runtime (as deployed, no refinement, no mask, the network alone) and ICP on {frames} scans")
    plot = plot_trajectories(
        out / "trajectory.png", gt, plotted(results),
        title=f"snowlo demo: {frames} scans, '{snow}' snow (top view)",
    )  # fmt: skip
    say("4/4 evaluated against the simulator's ground truth")
    return DemoResult(f"{frames} simulated scans in '{snow}' snow, segments {segments}", results, plot, time.perf_counter() - t_demo)
