"""``snowlo``: export, parity, run, eval, simulate, train, bench, demo, accuracy, snow, info, compile.

Options and rendering only: every command calls a library function and prints what it returns (render.py).
Commands that need torch import it inside the command, so ``snowlo run`` works without torch. Errors the
user can fix print one line and exit 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer
from typer.core import TyperGroup

from snowlo.runtime.errors import SnowloError
from snowlo.runtime.files import json_text

from . import render
from .bench import bench_app
from .common import THREADS_HELP, TOPIC_HELP, console, fail, need, need_export_extra, print_error, progress, refuse_existing, say, status
from .fleet import fleet


class _UserErrors(TyperGroup):
    """Errors the user can fix (a missing file, a tampered graph, a bad scan) become one red line and exit 2,
    as the console script or in-process (typer's CliRunner); with --debug the traceback is shown instead."""

    def invoke(self, ctx: typer.Context):
        try:
            return super().invoke(ctx)
        except BrokenPipeError:  # the reader went away (snowlo ... | head): click's main exits 1 quietly
            raise
        except (SnowloError, OSError) as exc:  # domain errors, and the system's (no such file, no permission, disk full)
            if ctx.params.get("debug"):
                raise
            print_error(str(exc))
            raise typer.Exit(2) from None


app = typer.Typer(
    cls=_UserErrors,
    name="snowlo",
    help="Snowy-weather LiDAR odometry: export a checkpoint to ONNX, run it on CPU, prove parity.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(bench_app, name="bench")
app.command("fleet")(fleet)
THREADS = typer.Option(None, "--threads", help=THREADS_HELP)
TOPIC = typer.Option(None, "--topic", help=TOPIC_HELP)


@app.callback()
def _root(debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors.")) -> None:
    """(--debug is read by _UserErrors, which turns user errors into one line unless it is given.)"""


@app.command()
def info() -> None:
    """Print versions of snowlo and its libraries, and the default model configuration."""
    import importlib.metadata as md

    import snowlo
    from snowlo.runtime.config import config_field_table

    extras = {"torch": "export", "onnx": "export", "onnxscript": "export", "open3d": "sim", "matplotlib": "plot"}
    versions = []
    for name in ("numpy", "scipy", "numba", "pykdtree", "threadpoolctl", "onnxruntime", *extras):
        try:
            versions.append((name, md.version(name)))
        except md.PackageNotFoundError:
            versions.append((name, f"[dim]not installed (pip install 'snowlo[{extras.get(name, '')}]')[/dim]"))
    from snowlo.runtime.process import active_allocator

    versions.append(("malloc", active_allocator()))  # the launcher's choice (SNOWLO_ALLOCATOR=system: glibc's)
    console.print(render.table("snowlo " + snowlo.__version__, ("package", "version"), versions))
    console.print(render.table("default ModelConfig", ("field", "default"), ((name, str(value)) for name, value in config_field_table())))


@app.command("compile")
def compile_kernels() -> None:
    """Compile the host's numba kernels into their on-disk cache now, so that the first run does not wait."""
    from snowlo.runtime.warmup import compile_kernels as compile_all

    t0 = time.perf_counter()
    names = compile_all()
    console.print(f"compiled {', '.join(names)} in {time.perf_counter() - t0:.1f} s (cached: later runs load them)")


@app.command()
def export(
    checkpoint: Path = typer.Argument(..., help="A snowlo checkpoint (.pt) written by save_checkpoint / snowlo train."),
    out_dir: Path = typer.Argument(..., help="New model directory to write (graphs + manifest.json)."),
    force: bool = typer.Option(False, "--force", help="Replace OUT_DIR if it exists (swapped in only when complete)."),
    attention: str = typer.Option("fused", "--attention", help="fused (onnxruntime's flash MultiHeadAttention) | portable (default ONNX ops only)."),
) -> None:
    """Export CHECKPOINT to ONNX graphs in OUT_DIR and validate them against torch."""
    need_export_extra("export")
    from snowlo.export import export_model

    t0 = time.perf_counter()
    with status(f"exporting {checkpoint} (tracing, checking, validating each graph)..."):
        out = export_model(checkpoint, out_dir, overwrite=force, attention=attention)
    manifest = json.loads((out / "manifest.json").read_text())
    rows = [(name, g["file"], g["sha256"][:16], str(len(g["inputs"])), ", ".join(o["name"] for o in g["outputs"])) for name, g in manifest["graphs"].items()]
    title = f"{out} (opset {manifest['opset']}, config {manifest['config_hash'][:12]})"
    console.print(render.table(title, ("graph", "file", "sha256", "inputs", "outputs"), rows))
    console.print(f"exported in {time.perf_counter() - t0:.1f} s; validated against torch on the example pair")


@app.command()
def parity(
    checkpoint: Path = typer.Argument(..., help="The checkpoint the model directory claims to be."),
    model_dir: Path = typer.Argument(..., help="A model directory written by 'snowlo export'."),
    frames: int = typer.Option(3, "--frames", min=2, help="Test frames (consecutive pairs are compared)."),
    data: Path = typer.Option(None, "--data", help="The first --frames scans of this folder, KITTI sequence or recording, not synthetic frames."),
    topic: str = TOPIC,
    json_file: Path = typer.Option(None, "--json", help="Also write the full report as JSON to this new file."),
    force: bool = typer.Option(False, "--force", help="Replace an existing --json file."),
    threads: int = THREADS,
) -> None:
    """Compare the torch model with the exported runtime; exit 0 within tolerance, 1 if not, 2 on bad input."""
    need_export_extra("parity")
    from snowlo.export import check_parity
    from snowlo.runtime.files import atomic_write_text

    refuse_existing(json_file, force)
    with status("running torch and the runtime on the same frames..."):
        report = check_parity(checkpoint, model_dir, frames=frames, threads=threads, data=data, topic=topic)
    render.parity_report(report)
    if json_file is not None:
        atomic_write_text(json_file, json_text(report.to_dict()), overwrite=force)
    raise typer.Exit(0 if report.ok else 1)


@app.command()
def run(
    model_dir: Path = typer.Argument(..., help="A model directory written by 'snowlo export'."),
    data: Path = typer.Argument(..., help="A folder of scans, a KITTI sequence folder, or a recording (.bag, .mcap, .db3, ROS 2 bag folder)."),
    topic: str = TOPIC,
    out: Path = typer.Option(Path("runs"), "--out", help="Where new run folders are created (never overwritten)."),
    threads: int = THREADS,
    start: int = typer.Option(0, "--start", min=0, help="First scan index."),
    max_frames: int = typer.Option(None, "--max-frames", min=2, help="At most this many scans."),
    refine: bool = typer.Option(True, "--refine/--no-refine", help="Point-to-plane refinement of each step on the scans' own clouds."),
    ground_alignment: bool = typer.Option(True, "--ground-alignment/--no-ground-alignment", help="z, roll, pitch from the two ground planes."),
    guard: bool = typer.Option(True, "--guard/--no-guard", help="Replace implausible steps by the previous one and flag them."),
    prior: bool = typer.Option(True, "--prior/--no-prior", help="Start each step from the previous step (constant velocity), not the identity."),
    mask: bool = typer.Option(True, "--mask/--no-mask", help="The intensity mask (I >= 0.01 max I); off for an intensity field it misjudges."),
    finest_level: int = typer.Option(
        None, "--finest-level", min=0, max=3, help="The finest level the network runs (0: all four flow heads; default: the deployment's)."
    ),
    points: int = typer.Option(None, "--points", min=128, help="The network's N0, the levels below scaled alike (default: the deployment's)."),
    platform: str = typer.Option("car", "--platform", help="What carries the sensor: car | robot | handheld (the guard's limits, the ground alignment)."),
    deskew: bool = typer.Option(True, "--deskew/--no-deskew", help="Move each point of a scan with per-point time to the scan's reference instant."),
    stamp: str = typer.Option("middle", "--stamp", help="That instant, each pose's: middle | start | end of the sweep | auto (the stamp's; else the start)."),
    rate: float = typer.Option(None, "--rate", help="Frame rate (Hz) of data without timestamps (default 10)."),
    overlap: bool = typer.Option(True, "--overlap/--no-overlap", help="Prepare the next scan while this one's graphs run (same poses)."),
    realtime: bool = typer.Option(False, "--realtime", help="Replay DATA at its own rate; take the newest scan when the previous is done (never behind)."),
    realtime_speed: float = typer.Option(None, "--realtime-speed", help="With --realtime: replay at this multiple of the recording's rate (default 1)."),
    mcap: Path = typer.Option(None, "--mcap", help="Also write the run as this new .mcap file: /odom, /tf, the deskewed scans (Foxglove, RViz)."),
    world_map: Path = typer.Option(None, "--map", help="Also write the registered scans, voxelised, with intensity, as this new .ply or .pcd file."),
    map_voxel: float = typer.Option(0.2, "--map-voxel", help="The map's voxel size, m."),
    map_points: int = typer.Option(2_000_000, "--map-points", help="At most this many map points (~75 bytes each: memory stays bounded)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON instead of tables."),
    keep_going: bool = typer.Option(False, "--keep-going", help="Exit 0 even where the motion guard replaced most steps (a wrong --platform?)."),
) -> None:
    """Run odometry over DATA: writes poses (KITTI, TUM), timings and metrics into a new run folder."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn

    from snowlo.runtime.options import DeploymentOptions
    from snowlo.runtime.pipeline import RunOptions, run_sequence
    from snowlo.runtime.refine import Refinement

    network = {k: v for k, v in (("finest_level", finest_level), ("points_l0", points)) if v is not None}  # else the deployment's defaults
    deployment = DeploymentOptions(
        Refinement() if refine else None, ground_alignment, guard, mask=mask, prior=prior, platform=platform, deskew=deskew, stamp=stamp, **network,
    )  # fmt: skip
    if realtime_speed is not None and not realtime:
        raise fail("--realtime-speed: only with --realtime (the replay's rate)")
    options = RunOptions(threads=threads, start=start, max_frames=max_frames, topic=topic, rate_hz=rate, overlap=overlap, mcap=mcap,
                         map=world_map, map_voxel_m=map_voxel, map_points=map_points, realtime=realtime,
                         realtime_speed=1.0 if realtime_speed is None else realtime_speed)  # fmt: skip
    columns = (TextColumn("[bold]odometry"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[fps]} frames/s"), TimeRemainingColumn())
    with progress(*columns, disable=as_json) as bar:
        task, t0 = bar.add_task("run", total=None, fps="-"), time.perf_counter()

        def on_frame(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total, fps=f"{done / (time.perf_counter() - t0):.1f}")

        result = run_sequence(model_dir, data, out, deployment, options, on_frame=on_frame)
    if result.sequence.times is None:
        say("note:", "yellow", f"{data} has no timestamps: TUM stamps and the motion guard's limits assume 10 Hz (--rate HZ for another)")
    if as_json:
        print(json_text(result.summary()), end="")
    else:
        render.run_summary(result, result.summary())
    raise typer.Exit(render.run_ending(result, keep_going))


@app.command("eval")
def evaluate(
    gt: Path = typer.Argument(..., help="Ground-truth poses (KITTI 12 columns or TUM 8 columns)."),
    est: Path = typer.Argument(..., help="Estimated poses, same format family, same number of poses."),
    plot: Path = typer.Option(None, "--plot", help="Write a top-view trajectory plot (PNG) to this new file."),
    force: bool = typer.Option(False, "--force", help="Replace an existing --plot file."),
    as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON."),
) -> None:
    """KITTI t_rel (%), r_rel (deg/100 m) and ATE (m, SE(3)-aligned RMSE) of EST against GT."""
    from snowlo.runtime.metrics import evaluate_trajectory
    from snowlo.runtime.poses import read_poses

    gt_poses, est_poses = read_poses(gt), read_poses(est)
    if len(gt_poses) != len(est_poses):
        raise fail(f"{est}: {len(est_poses)} poses, but the ground truth {gt} has {len(gt_poses)}")
    refuse_existing(plot, force, "--plot")
    metrics = {**evaluate_trajectory(gt_poses, est_poses).to_dict(), "frames": len(gt_poses)}
    if plot is not None:
        from snowlo.evaluation.plot import plot_top_view

        plot_top_view(plot, gt_poses, {est.name: est_poses}, title=f"{est.name}: t_rel {metrics['t_rel_percent']:.2f} %, ATE {metrics['ate_m']:.2f} m")
    if as_json:
        print(json_text(metrics), end="")
        return
    console.print(render.metrics_table(metrics, f"{est} vs {gt}"))
    if plot is not None:
        console.print(f"plot: {plot}")


@app.command()
def simulate(
    out: Path = typer.Argument(..., help="New folder for the sequence (KITTI layout + SemanticKITTI labels)."),
    frames: int = typer.Option(100, "--frames", min=1, help="Scans to simulate (10 Hz)."),
    snow: str = typer.Option(None, "--snow", help="none | light | heavy (default: heavy outdoors, none indoors)."),
    seed: int = typer.Option(0, "--seed", help="Scene, trajectory and noise seed; same seed -> identical bytes."),
    sensor: str = typer.Option("hdl64", "--sensor", help="hdl64 | vlp32 | vlp16 | os1-128"),
    scene: str = typer.Option("city", "--scene", help="city (street grid) | rural (road over rolling terrain) | parking (a lot) | indoor (a floor)"),
    motion: str = typer.Option("vehicle", "--motion", help="vehicle | handheld (walked: yaw sweeps up to ~180 deg/s, sway, bob)."),
    skew: bool = typer.Option(None, "--skew/--no-skew", help="Each azimuth column at its own time as the sensor moves (default: on for --recording)."),
    recording: str = typer.Option(None, "--recording", help="Also write the scans as a recording in OUT: ros1 | ros2 | mcap (PointCloud2, per-point time)."),
    layout: str = typer.Option(
        "ouster", "--layout", help="The recording's field layout: ouster (t, uint32 ns) | velodyne (time, float32 s) | float64 | no-intensity."
    ),
    speed: str = typer.Option(None, "--speed", help="MIN,MAX m/s of the drive (default: the scene's: city 4,11; rural 12,25; parking 2,5)."),
    frame_step: int = typer.Option(1, "--frame-step", min=1, help="Keep every k-th scan of the 10 Hz drive (k x the motion, at 10 / k Hz)."),
    height: float = typer.Option(None, "--height", help="Sensor height above the ground, m (default: the sensor's usual mounting)."),
    tilt: float = typer.Option(0.0, "--tilt", help="Mounting pitch, degrees, positive nose down."),
    intensity_scale: float = typer.Option(255.0, "--intensity-scale", help="Full scale of the intensity field: 255 (Velodyne) or 1 (KITTI .bin)."),
    force: bool = typer.Option(False, "--force", help="Replace OUT if it exists."),
) -> None:
    """Simulate a LiDAR sequence (a city, a rural road, a parking lot, a building's floor) with snow, exact poses and labels."""
    need("simulate", "sim", "open3d")
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn

    from snowlo.sim.simulator import SimConfig, write_sequence

    try:
        speeds = tuple(float(v) for v in speed.split(",")) if speed is not None else None
    except ValueError:
        speeds = ()
    if speeds is not None and (len(speeds) != 2 or not 0 <= speeds[0] <= speeds[1]):
        raise fail(f"--speed {speed!r}: expected MIN,MAX in m/s with 0 <= MIN <= MAX, e.g. 15,30")
    snow = snow or ("none" if scene == "indoor" else "heavy")
    skew = recording is not None if skew is None else skew
    cfg = SimConfig(
        frames=frames, snow=snow, seed=seed, sensor=sensor, scene=scene, speed_range=speeds, frame_step=frame_step,
        sensor_height=height, sensor_tilt_deg=tilt, intensity_scale=intensity_scale, motion=motion, skew=skew,
    )  # fmt: skip
    t0 = time.perf_counter()
    with progress(TextColumn("[bold]simulate"), BarColumn(), MofNCompleteColumn()) as bar:
        task = bar.add_task("sim", total=frames)
        write_sequence(out, cfg, overwrite=force, on_frame=lambda done, total: bar.update(task, completed=done), recording=recording, layout=layout)
    wall = time.perf_counter() - t0
    console.print(f"{out}: {frames} scans ({scene}, {sensor}, snow {snow}, seed {seed}) in {wall:.1f} s = {frames / wall:.1f} frames/s")


@app.command()
def train(
    data: list[Path] = typer.Argument(..., help="Sequences to train on: folders of scans, KITTI sequences, recordings (.bag, .mcap, .db3)."),
    topic: str = TOPIC,
    out: Path = typer.Option(Path("training"), "--out", help="Folder for last.pt, train_log.csv (and epoch_NNN.pt unless --epoch-dir)."),
    config: Path = typer.Option(None, "--config", help="JSON/TOML with optional 'model' and 'train' tables (ModelConfig / TrainConfig fields)."),
    epochs: int = typer.Option(None, "--epochs", min=1, help="Total epochs (overrides the config)."),
    val: list[Path] = typer.Option(None, "--val", help="Held-out sequence (repeatable): its unsupervised loss each epoch; with ground truth, t_rel / r_rel."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
    init: Path = typer.Option(None, "--init", help="Start from this checkpoint's weights (fine-tuning), e.g. the bundled one."),
    cache: Path = typer.Option(None, "--cache", help="Folder for prepared frames (host indices), reused across epochs and runs."),
    epoch_dir: Path = typer.Option(None, "--epoch-dir", help="Where epoch_NNN.pt go (default --out)."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available) | cpu | cuda | cuda:N; under torchrun, each rank's GPU."),
    amp: str = typer.Option("off", "--amp", help="Mixed precision for the networks: off | bf16 | fp16 (CUDA)."),
    profile_steps: int = typer.Option(None, "--profile-steps", min=1, help="Only measure: pairs per second over N steps (after one warm-up)."),
) -> None:
    """Train the network unsupervised (point-to-plane loss) on scans; a checkpoint each epoch.
    Data-parallel: torchrun --nproc_per_node K -m snowlo train ... (rank 0 writes)."""
    need_export_extra("train")
    import os

    from snowlo.model.distributed import check as check_placement
    from snowlo.model.train import config_tables, measure_throughput
    from snowlo.model.train import train as run_training

    from .training import progress_callbacks

    model_cfg, train_cfg = config_tables(config) if config is not None else (None, None)
    check_placement(device, amp)  # before anything is shown or opened
    main_rank = os.environ.get("RANK", "0") == "0"
    if profile_steps is not None:
        figures = measure_throughput(data, profile_steps, model_cfg, train_cfg, topic=topic, device=device, amp=amp)
        rows = [(k, f"{v:.3g}" if isinstance(v, float) else str(v)) for k, v in figures.items()]
        return console.print(render.table("training throughput", ("", ""), rows, right=(1,))) if main_rank else None
    with progress_callbacks(bool(val), main_rank) as (on_step, on_epoch):
        options = dict(val_data=val, cache_dir=cache, epoch_dir=epoch_dir, resume=resume, epochs=epochs, init=init, topic=topic, device=device, amp=amp)
        history = run_training(data, out, model_cfg, train_cfg, on_step=on_step, on_epoch=on_epoch, **options)
    if main_rank:
        console.print(f"{len(history)} epochs; checkpoints in {out} (last.pt), log {out / 'train_log.csv'}")


@app.command()
def demo(
    out: Path = typer.Option(None, "--out", help="New folder for the demo's sequence, model, plot (default: demo-<time>)."),
    frames: int = typer.Option(60, "--frames", min=5, help="Scans to simulate."),
    snow: str = typer.Option("heavy", "--snow", help="none | light | heavy"),
    seed: int = typer.Option(7, "--seed", help="Simulation seed (the shipped model never saw seed 7)."),
    threads: int = THREADS,
) -> None:
    """Simulate a snowy sequence, export the bundled model, run it on CPU and compare with ICP."""
    need_export_extra("demo")
    import datetime

    from snowlo.evaluation.demo import run_demo

    out = out or Path(f"demo-{datetime.datetime.now():%Y%m%d-%H%M%S}")
    shown = run_demo(out, frames, seed, snow, lambda line: console.print(line, highlight=False), threads)
    console.print(render.results_table(shown.title, shown.results))
    console.print(f"plot: {shown.plot}    demo wall time {shown.wall_s:.0f} s")


@app.command()
def snow(
    data: Path = typer.Argument(..., help="A simulated sequence (velodyne/ + labels/ in SemanticKITTI format)."),
    frames: int = typer.Option(10, "--frames", min=1, help="Scans to evaluate."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
    stats: bool = typer.Option(False, "--stats", help="Instead: what the snow looks like (shares, ranges, intensities), e.g. simulated vs WADS."),
) -> None:
    """Snow filters against the labels: the intensity mask (and its threshold), DROR and DSOR."""
    need("snow", "sim", "open3d")
    import dataclasses

    from snowlo.evaluation.snow_filters import score_snow_filters, snow_statistics
    from snowlo.sim.simulator import FALLING_SNOW

    if stats:
        figures = snow_statistics(data, frames)
        if as_json:
            return print(json_text(dataclasses.asdict(figures)), end="")
        rows = [(name, ", ".join(f"{v:.3g}" for v in value) if isinstance(value, tuple) else f"{value:.3g}") for name, value in vars(figures).items()]
        return console.print(render.table(f"snow in {data}", ("", ""), rows, right=(1,)))
    name, used, scores = score_snow_filters(data, frames)
    if as_json:
        return print(json_text({k: vars(v) for k, v in scores.items()}), end="")
    rows = [(method, f"{r.ms_per_frame:.2f}", f"{r.precision:.3f}", f"{r.recall:.3f}") for method, r in scores.items()]
    title = f"falling-snow removal on {used} scans of {name} (label {FALLING_SNOW})"
    console.print(render.table(title, ("method", "ms / frame", "precision", "recall"), rows, right=(1, 2, 3)))


@app.command()
def accuracy(
    checkpoint: Path = typer.Argument(None, help="Checkpoint to evaluate (default: the bundled one)."),
    report: Path = typer.Option(Path("docs/accuracy.md"), "--report", help="Markdown file whose results block is rewritten."),
    data_root: Path = typer.Option(Path("accuracy-data"), "--data", help="Where the evaluation sequences are simulated (reused)."),
    frames: int = typer.Option(300, "--frames", min=20, help="Scans per sequence."),
    seed: int = typer.Option(909, "--seed", help="Simulation seed (never used in training or to choose a setting)."),
    threads: int = THREADS,
    sets: str = typer.Option(None, "--sets", help="Only these sets (keys, comma-separated): their tables printed, the report left as it is."),
) -> None:
    """Regenerate the accuracy report: every evaluation set through snowlo's deployments and the baselines."""
    need_export_extra("accuracy")
    from snowlo.data import bundled_checkpoint
    from snowlo.evaluation.report import run_accuracy_report

    checkpoint = checkpoint or bundled_checkpoint()
    if checkpoint is None:
        raise fail("no checkpoint given and none is bundled with this install")
    only = tuple(k.strip() for k in sets.split(",") if k.strip()) if sets else ()
    show = lambda title, results: console.print(render.results_table(title, results))  # noqa: E731
    run_accuracy_report(checkpoint, report, data_root, frames, seed, show, threads, only)
    console.print(f"report: {report}" if not only else f"sets {', '.join(only)} (the report is left as it is)")


def main() -> None:
    """Console entry point (``snowlo``). Warnings (a scan without intensity, a recording cut short) are one line each."""
    import warnings

    warnings.showwarning = lambda message, category, *_, **__: say("warning:", "yellow", message)
    app(prog_name="snowlo")  # also when started as python -m snowlo (the launcher's restart)


if __name__ == "__main__":
    main()
