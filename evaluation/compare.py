"""Odometry methods side by side on simulated sequences: the demo and the accuracy report."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
from rich.console import Console
from rich.table import Table

from ..runtime.errors import UsageError
from ..runtime.files import OutputExistsError
from ..runtime.refine import Refinement


class Variant(NamedTuple):
    """One snowlo row: which of the deployment's steps it runs (each on, as ``snowlo run`` does, unless off)."""

    mask: bool = True  # the intensity mask (paper eq. mask)
    ground: bool = True  # z, roll, pitch from the ground planes (runtime/ground.py)
    guard: bool = True  # the motion guard (runtime/motion_guard.py)
    prior: bool = True  # each step's estimate starts from the previous step used
    refine: Refinement | None = Refinement()  # point-to-plane iterations after the network (runtime/refine.py)
    # MotionLimits fields set instead of their defaults at the sequence's frame rate, e.g. (("confirmed_reference", "never"),)
    guard_settings: tuple[tuple[str, object], ...] = ()
    finest_level: int = 0  # the finest level the network runs (Odometry's finest_level; 0: all four)

    @property
    def streamed(self) -> bool:
        """With the prior the network's input depends on the previous step used, and the refinement needs
        the frames: such a row is its own streaming run, exactly as ``snowlo run`` does it. Otherwise
        the steps after the network only post-process its step, and rows that share the mask setting
        replay one network run."""
        return self.prior or self.refine is not None


SNOWLO_VARIANTS = {
    "snowlo (runtime)": Variant(),
    "snowlo, no refinement": Variant(refine=None),
    "snowlo, refinement from the prior": Variant(refine=Refinement(starts="prior")),
    "snowlo, mask off": Variant(mask=False),
    "snowlo, no prior": Variant(prior=False),
    "network + ground alignment": Variant(guard=False, prior=False, refine=None),
    "network only": Variant(ground=False, guard=False, prior=False, refine=None),
    "network only, mask off": Variant(mask=False, ground=False, guard=False, prior=False, refine=None),
}
BASELINES = ("ICP-po2pl (Open3D)", "ICP-po2pl + mask", "KISS-ICP", "constant velocity")  # KISS-ICP where installed
METHODS = ("snowlo (runtime)", "snowlo, no refinement", "snowlo, mask off", "network only", "ICP-po2pl (Open3D)", "constant velocity")
REPORT_METHODS = (*SNOWLO_VARIANTS, *BASELINES)
HELD_OUT_METHODS = ("snowlo (runtime)", "snowlo, no refinement", "snowlo, refinement from the prior", "snowlo, mask off", "network only", *BASELINES)


@dataclass(frozen=True)
class EvaluationSet:
    """One sequence of the accuracy report: a simulated drive (``step`` > 1 keeps every step-th scan:
    step x the inter-frame motion, at 10 / step Hz) and whether the shipped model's training saw its kind."""

    key: str
    label: str
    snow: str
    sensor: str = "hdl64"
    frames: int = 300
    step: int = 1
    held_out: bool = False
    scene: str = "city"  # the simulator's scene family (sim.simulator.SCENES)


EVALUATION_SETS = (
    EvaluationSet("none", "clear", "none"),
    EvaluationSet("heavy", "heavy snow", "heavy"),
    EvaluationSet("vlp32-none", "clear, vlp32 (held-out sensor)", "none", "vlp32", 150, held_out=True),
    EvaluationSet("vlp32-heavy", "heavy snow, vlp32 (held-out sensor)", "heavy", "vlp32", 150, held_out=True),
    EvaluationSet("heavy-step3", "heavy snow, every 3rd scan (3.3 Hz, 3x the motion; held out)", "heavy", frames=450, step=3, held_out=True),
    EvaluationSet("rural-none", "clear, rural road at 12-25 m/s (held-out scene family)", "none", scene="rural", frames=150, held_out=True),
    EvaluationSet("rural-heavy", "heavy snow, rural road at 12-25 m/s (held-out scene family)", "heavy", scene="rural", frames=150, held_out=True),
    EvaluationSet("parking-heavy", "heavy snow, parking lot (held-out scene family)", "heavy", scene="parking", frames=150, held_out=True),
)


@dataclass
class MethodResult:
    poses: np.ndarray
    ms_per_frame: float
    t_rel: float = float("nan")
    r_rel: float = float("nan")
    ate: float = float("nan")
    replaced: int | None = None  # steps the motion guard replaced (None: no guard)
    aligned: int | None = None  # steps whose z, roll, pitch came from the ground planes (None: off)


def bundled_checkpoint() -> Path | None:
    """The checkpoint shipped inside the package (snowlo/data/snowlo-sim.pt), if this install has it."""
    import snowlo

    path = Path(snowlo.__file__).resolve().parent / "data" / "snowlo-sim.pt"
    return path if path.is_file() else None


def checkpoint_or_untrained(out: Path, console: Console) -> Path:
    ckpt = bundled_checkpoint()
    if ckpt is not None:
        return ckpt
    import torch

    from snowlo.model import ModelConfig, SnowLO, save_checkpoint

    torch.manual_seed(0)
    console.print(
        "[bold yellow]note:[/bold yellow] no trained checkpoint is bundled with this install: using a freshly initialised "
        "model, whose poses are meaningless (near identity). The numbers below show the pipeline, not accuracy."
    )
    return save_checkpoint(SnowLO(ModelConfig()), out / "untrained.pt")


def compare_methods(model_dir: Path, seq_dir: Path, threads: int | None = None, methods=METHODS) -> tuple[np.ndarray, dict[str, MethodResult], tuple]:
    """Run each method over the sequence; evaluate against its ground truth. Returns (gt, results, the segments used)."""
    import importlib.util

    from snowlo.evaluation.baselines import IcpPointToPlane, KissIcp, constant_velocity
    from snowlo.runtime.ground import GroundAlignment
    from snowlo.runtime.metrics import evaluate_trajectory, fitting_lengths, segments_label
    from snowlo.runtime.motion_guard import MotionLimits
    from snowlo.runtime.odometry import Odometry, StepPostprocess
    from snowlo.runtime.poses import compose_steps
    from snowlo.runtime.sources import open_sequence

    seq = open_sequence(seq_dir)
    scans = [seq.read(i) for i in range(len(seq))]
    gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses
    results: dict[str, MethodResult] = {}
    network: dict[bool, tuple[list, float]] = {}  # use_mask -> (step records, ms per frame)
    for name in methods:
        if name == "constant velocity":
            results[name] = MethodResult(constant_velocity(gt), 0.0)
        elif name in BASELINES:
            if name == "KISS-ICP" and importlib.util.find_spec("kiss_icp") is None:
                continue  # an optional peer (pip install kiss-icp), not a dependency
            method = KissIcp() if name == "KISS-ICP" else IcpPointToPlane(mask_ratio=0.01 if name.endswith("mask") else None)
            t0 = time.perf_counter()
            poses = np.stack([method.register(s) for s in scans])
            results[name] = MethodResult(poses, (time.perf_counter() - t0) / len(scans) * 1e3)
        else:
            v = SNOWLO_VARIANTS[name]
            alignment = GroundAlignment.for_refinement(v.refine is not None) if v.ground else None
            limits = replace(MotionLimits.for_frame_rate(seq.frame_rate_hz), **dict(v.guard_settings)) if v.guard else None
            if v.streamed:  # a streaming run of its own, as snowlo run does it
                odometry = Odometry(
                    model_dir, threads=threads, use_mask=v.mask, motion_limits=limits, ground_alignment=alignment,
                    constant_velocity_prior=v.prior, refinement=v.refine, finest_level=v.finest_level,
                )  # fmt: skip
                steps, ms = _stream(odometry, scans)
            else:  # the network's steps from the identity, run once per mask and level setting; this row's post-processing replayed
                if (v.mask, v.finest_level) not in network:
                    odometry = Odometry(
                        model_dir, threads=threads, use_mask=v.mask, motion_limits=None, ground_alignment=None,
                        constant_velocity_prior=False, refinement=None, finest_level=v.finest_level,
                    )  # fmt: skip
                    network[v.mask, v.finest_level] = _stream(odometry, scans)
                records, ms = network[v.mask, v.finest_level]
                steps = _replayed(StepPostprocess(alignment, limits), records)
            results[name] = MethodResult(
                compose_steps([s.step for s in steps]), ms,
                replaced=sum(s.replaced is not None for s in steps) if v.guard else None,
                aligned=sum(s.ground_aligned for s in steps) if v.ground else None,
            )  # fmt: skip
    for r in results.values():
        m = evaluate_trajectory(gt, r.poses)
        r.t_rel, r.r_rel, r.ate = m.t_rel_percent, m.r_rel_deg_per_100m, m.ate_m
    return gt, results, segments_label(fitting_lengths(gt))


def _replayed(post, records: list) -> list:
    """``post`` (a StepPostprocess) applied to a network-only stream's records, as that row's own stream
    would have: a scan the stream coasted over takes this row's previous step (Odometry.coast)."""
    from snowlo.runtime.odometry import StepRecord

    steps, coasted = [], None
    for r in records:
        if r.skipped is None:
            steps.append(post(r.raw, *r.planes, coasted=coasted))
            coasted = None
        else:
            step = steps[-1].step if steps else np.eye(4)
            coasted = step if coasted is None else coasted @ step
            steps.append(StepRecord(step=step, skipped=r.skipped))
    return steps


def _stream(odometry, scans) -> tuple[list, float]:
    """The StepRecord of every pair of a streaming run over ``scans``, and its ms per frame."""
    t0, records = time.perf_counter(), []
    for scan in scans:
        odometry.register(scan)
        records.append(odometry.last)
    return records[1:], (time.perf_counter() - t0) / len(scans) * 1e3


def results_table(title: str, results: dict[str, MethodResult]) -> Table:
    caption = "aligned: steps whose z, roll, pitch came from the ground planes; replaced: steps the motion guard replaced"
    table = Table(title=title, caption=caption)
    for col in ("method", "t_rel %", "r_rel deg/100m", "ATE m", "ms/frame", "aligned", "replaced"):
        table.add_column(col, justify="left" if col == "method" else "right", no_wrap=col == "method")
    for name, r in results.items():
        table.add_row(*result_cells(name, r))
    return table


def plotted(results: dict[str, MethodResult]) -> dict[str, np.ndarray]:
    """Trajectories for the plot: the network-only rows are left out, one wild step would set its scale."""
    return {k: v.poses for k, v in results.items() if k != "constant velocity" and not k.startswith("network")}


def result_cells(name: str, r: MethodResult) -> tuple[str, ...]:
    ms = f"{r.ms_per_frame:.0f}" if r.ms_per_frame else "-"
    aligned = "-" if r.aligned is None else str(r.aligned)
    replaced = "-" if r.replaced is None else str(r.replaced)
    return name, f"{r.t_rel:.2f}", f"{r.r_rel:.2f}", f"{r.ate:.2f}", ms, aligned, replaced


def run_demo(out: Path, frames: int, seed: int, snow: str, console: Console, threads: int | None = None) -> dict[str, MethodResult]:
    from snowlo.evaluation.plot import plot_trajectories
    from snowlo.export import export_model
    from snowlo.sim.simulator import SimConfig, write_sequence

    t_demo = time.perf_counter()
    if out.exists() and any(out.iterdir()):
        raise OutputExistsError(f"{out}: already exists and is not empty; choose a new --out (earlier demos are kept)")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    seq_dir = write_sequence(out / "sequence", SimConfig(frames=frames, snow=snow, seed=seed))
    console.print(f"[bold]1/4[/bold] simulated {frames} scans, snow '{snow}', seed {seed} -> {seq_dir} ({time.perf_counter() - t0:.1f} s)")
    ckpt = checkpoint_or_untrained(out, console)
    t0 = time.perf_counter()
    model_dir = export_model(ckpt, out / "model")
    console.print(f"[bold]2/4[/bold] exported {ckpt.name} -> {model_dir} ({time.perf_counter() - t0:.1f} s)")
    gt, results, segments = compare_methods(model_dir, seq_dir, threads)
    console.print(f"[bold]3/4[/bold] ran the runtime (as deployed, no refinement, no mask, the network alone) and ICP on {frames} scans")
    plot = plot_trajectories(
        out / "trajectory.png", gt, plotted(results),
        title=f"snowlo demo: {frames} scans, '{snow}' snow (top view)",
    )  # fmt: skip
    console.print("[bold]4/4[/bold] evaluated against the simulator's ground truth")
    console.print(results_table(f"{frames} simulated scans in '{snow}' snow, segments {segments}", results))
    console.print(f"plot: {plot}    demo wall time {time.perf_counter() - t_demo:.0f} s")
    return results


REPORT_START, REPORT_END = "<!-- accuracy-results:start -->", "<!-- accuracy-results:end -->"


def evaluation_sequence(data_root: Path, chosen: EvaluationSet, seed: int, frames: int) -> Path:
    """The simulated drive of ``chosen`` under ``data_root`` (simulated once, then reused). ``frames``
    (the report's --frames) sets the length of the sets at the default 300; the others scale with it."""
    from snowlo.sim.simulator import SimConfig, write_sequence

    count = max(20, chosen.frames * frames // 300)
    seq_dir = data_root / f"eval-seed{seed}-{chosen.key}-{count}"
    if (seq_dir / "poses.txt").is_file():
        return seq_dir
    cfg = SimConfig(frames=count, snow=chosen.snow, seed=seed, sensor=chosen.sensor, scene=chosen.scene)
    if chosen.step == 1:
        return write_sequence(seq_dir, cfg)
    return every_nth(write_sequence(data_root / f"eval-seed{seed}-{chosen.key}-all-{count}", cfg), seq_dir, chosen.step)


def every_nth(source: Path, out: Path, step: int) -> Path:
    """A KITTI-layout copy of ``source`` with every ``step``-th scan (and its label, pose and time)."""
    import shutil

    from snowlo.runtime.files import atomic_directory

    with atomic_directory(out) as staging:
        for sub in ("velodyne", "labels"):
            files = sorted((source / sub).iterdir()) if (source / sub).is_dir() else []
            if files:
                (staging / sub).mkdir()
            for i, path in enumerate(files[::step]):
                shutil.copyfile(path, staging / sub / f"{i:06d}{path.suffix}")
        for name in ("poses.txt", "times.txt"):
            rows = (source / name).read_text().splitlines()
            (staging / name).write_text("".join(line + "\n" for line in rows[::step]))
        for name in ("calib.txt", "simulation.json"):
            if (source / name).is_file():
                shutil.copyfile(source / name, staging / name)
    return out


def run_accuracy_report(
    checkpoint: Path, report: Path, data_root: Path, frames: int, seed: int, console: Console, threads: int | None = None
) -> dict[str, dict[str, MethodResult]]:
    """The ``EVALUATION_SETS`` of one unseen seed: clear and heavy snow on the training sensor (the same
    city and drive, so the snow is the only difference), and held-out kinds: a sensor the shipped
    model never saw (vlp32), 3x the inter-frame motion, and scene families it never saw (a rural road,
    a parking lot); the results block of ``report`` rewritten."""
    import datetime
    import tempfile

    from snowlo.evaluation.plot import plot_trajectories
    from snowlo.export import export_model

    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = export_model(checkpoint, Path(tmp) / "model")
        all_results = {}
        lines = []
        for chosen in EVALUATION_SETS:
            seq_dir = evaluation_sequence(data_root, chosen, seed, frames)
            methods = HELD_OUT_METHODS if chosen.held_out else REPORT_METHODS
            gt, results, segments = compare_methods(model_dir, seq_dir, threads, methods)
            all_results[chosen.key] = results
            scans = len(gt)
            console.print(results_table(f"{chosen.label}: {scans} scans, seed {seed}, segments {segments}", results))
            plot = plot_trajectories(
                report.parent / f"accuracy-{chosen.key}.png", gt, plotted(results),
                title=f"{chosen.label}, {scans} simulated scans, seed {seed} (top view)",
            )  # fmt: skip
            lines += [f"### {chosen.label} ({scans} scans, seed {seed}, segments {segments})", ""]
            lines += [
                "| method | t_rel (%) | r_rel (deg/100 m) | ATE (m) | ms / frame | ground-aligned steps | guard-replaced steps |",
                "|---|---:|---:|---:|---:|---:|---:|",
            ]
            lines += ["| " + " | ".join(result_cells(name, r)) + " |" for name, r in results.items()]
            lines += ["", f"![{chosen.label}]({plot.name})", ""]
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines.append(f"_Generated {stamp} by `snowlo accuracy {checkpoint.name}` in {time.perf_counter() - t_start:.0f} s._")
    block = "\n".join([REPORT_START, *lines, REPORT_END])
    text = report.read_text() if report.is_file() else f"# Accuracy\n\n{REPORT_START}\n{REPORT_END}\n"
    if REPORT_START not in text or REPORT_END not in text:
        raise UsageError(f"{report}: has no {REPORT_START} ... {REPORT_END} block to fill in")
    head, rest = text.split(REPORT_START, 1)
    tail = rest.split(REPORT_END, 1)[1]
    from snowlo.runtime.files import atomic_write_text

    atomic_write_text(report, head + block + tail, overwrite=True)
    console.print(f"report: {report}")
    return all_results
