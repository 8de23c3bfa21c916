"""``snowlo``: export, run, parity, eval, simulate, train, bench, demo, info.

Commands that need torch import it inside the command, so ``snowlo run`` works without torch.
Errors the user can fix print one line and exit 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table
from typer.core import TyperGroup

from snowlo.runtime.errors import SnowloError


class _UserErrors(TyperGroup):
    """Errors the user can fix (a missing file, a tampered graph, a bad scan) become one red line and
    exit 2, whether the app runs as the console script or in-process (typer's CliRunner); with
    --debug the traceback is shown instead."""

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
console = Console()
if not console.is_terminal and "COLUMNS" not in os.environ:
    console = Console(width=120)  # piped into a log or a CI job: wide tables rather than wrapped cells
err_console = Console(stderr=True, soft_wrap=True)
TOPIC_HELP = "The sensor_msgs/PointCloud2 topic of a recording (needed only when it has several)."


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
    console.print(_table("snowlo " + snowlo.__version__, ("package", "version"), versions))
    console.print(_table("default ModelConfig", ("field", "default"), ((name, str(value)) for name, value in config_field_table())))


@app.command("compile")
def compile_kernels() -> None:
    """Compile the host's numba kernels into their on-disk cache now, so that the first run does not wait
    (scripts/setup.sh does this; run it once when building a vehicle image from pip)."""
    from snowlo.runtime.geometry import compile_kernels as compile_all

    t0 = time.perf_counter()
    names = compile_all()
    console.print(f"compiled {', '.join(names)} in {time.perf_counter() - t0:.1f} s (cached: later runs load them)")


@app.command()
def bench(
    repeat: int = typer.Option(10, "--repeat", min=1, help="Timed repeats per item (the median is printed)."),
    model_dir: Path = typer.Option(None, "--model-dir", help="Time this model directory (default: the bundled checkpoint, exported to a temporary folder)."),
    data: Path = typer.Option(None, "--data", help="Time on the first --scans scans of this folder instead of simulated ones."),
    scans: int = typer.Option(6, "--scans", min=2, help="Consecutive scans to stream over."),
    torch_model: bool = typer.Option(True, "--torch/--no-torch", help="Also time the torch eager forward of the same checkpoint (needs snowlo[export])."),
    threads: int = typer.Option(None, "--threads", help="onnxruntime intra-op threads (default: all cores)."),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
    sources: bool = typer.Option(False, "--sources", help="Instead: read throughput of the scans as a KITTI folder, ROS 1 / ROS 2 bag and MCAP file."),
    points: str = typer.Option(None, "--points", help="Instead: the deployed frame at these N0 (e.g. 4096,8192,16384): ms per frame and peak RSS each."),
    profile: bool = typer.Option(False, "--profile", help="Also: each graph's top ops (onnxruntime profiler) and its MACs against this machine's GEMM peak."),
) -> None:
    """Median time of every stage of a deployed frame, beside Open3D ICP-po2pl and torch on the same scans."""
    import json
    import tempfile

    if sources:
        return _bench_sources(data, scans, repeat, as_json)
    if points:
        return _bench_points(points, model_dir, data, scans, repeat, threads, as_json)

    from snowlo.evaluation.bench import export_in_child, folder_scans, run_bench, simulated_scans
    from snowlo.evaluation.compare import bundled_checkpoint

    if data is None:
        _need("bench without --data (simulated scans)", "sim", "open3d")
    has_torch, has_open3d = _installed("torch", "onnx"), _installed("open3d")
    if not has_open3d:
        err_console.print("[yellow]open3d not installed: no ICP-po2pl row (pip install 'snowlo[sim]')[/yellow]")
    checkpoint = bundled_checkpoint() if torch_model or model_dir is None else None
    with tempfile.TemporaryDirectory() as tmp, console.status("timing (medians)..."):
        chosen = folder_scans(data, scans) if data else simulated_scans(scans)
        source = f"{len(chosen)} scans of {data}" if data else f"{len(chosen)} simulated hdl64 scans"
        if model_dir is None and checkpoint is not None and has_torch:
            model_dir = export_in_child(checkpoint, Path(tmp) / "model")
        report = run_bench(model_dir, chosen, source, repeat, threads, checkpoint if torch_model and has_torch else None, icp=has_open3d, profile=profile)
    if as_json:
        print(json.dumps(report.to_dict(), indent=2))
        return
    rows = [(name, f"{ms:.1f}") for name, ms in report.rows] + [(f"[bold]{name}[/bold]", f"{ratio:.2f}x") for name, ratio in report.ratios]
    rows.append(("peak RSS of this process (MB)", f"{report.peak_rss_mb:.0f}"))
    title = f"snowlo bench: {source} ({report.points // 1000}k points), median of {repeat}, {os.cpu_count()} cores"
    console.print(_table(title, ("item", "ms"), rows, right=(1,)))
    if report.graphs:
        console.print(_graph_cost_table(report))


def _graph_cost_table(report):
    """Per graph: ms, GMACs, the rate reached and its fraction of the GEMM peak, and where the time goes."""
    from snowlo.evaluation.graph_cost import gflops

    peak = report.gemm_peak_gflops
    per_frame = {"graph": "[bold]per frame[/bold]", "ms": sum(g["ms"] for g in report.graphs), "macs": sum(g["macs"] for g in report.graphs), "top_ops": []}
    rows = []
    for g in (*report.graphs, per_frame):
        rate = gflops(g["macs"], g["ms"])
        ops = ", ".join(f"{o['op']} {100 * o['share']:.0f}%" for o in g["top_ops"][:4])
        rows.append((g["graph"], f"{g['ms']:.1f}", f"{g['macs'] / 1e9:.3f}", f"{rate:.0f}", f"{100 * rate / peak:.0f}%", ops))
    title = f"graph cost (onnxruntime profiler, one run each) against a measured SGEMM peak of {peak:.0f} GFLOP/s"
    return _table(title, ("graph", "ms", "GMACs", "GFLOP/s", "of peak", "top op types (share of kernel time)"), rows, right=(1, 2, 3, 4))


def _bench_points(points: str, model_dir: Path | None, data: Path | None, scans: int, repeat: int, threads: int | None, as_json: bool) -> None:
    import json
    import tempfile

    from snowlo.evaluation.bench import export_in_child, folder_scans, point_scaling_rows, simulated_scans
    from snowlo.evaluation.compare import bundled_checkpoint

    try:
        counts = [int(p) for p in points.split(",")]
    except ValueError:
        raise fail(f"--points {points!r}: expected point counts separated by commas, e.g. 4096,8192,16384") from None
    if data is None:
        _need("bench --points without --data (simulated scans)", "sim", "open3d")
    with tempfile.TemporaryDirectory() as tmp, console.status("timing each N0 in a process of its own (medians)..."):
        if model_dir is None:
            _need_export_extra("bench --points without --model-dir")
            model_dir = export_in_child(bundled_checkpoint(), Path(tmp) / "model")
        chosen = folder_scans(data, scans) if data else simulated_scans(scans)
        rows = point_scaling_rows(model_dir, chosen, counts, Path(tmp), repeat, threads)
    if as_json:
        print(json.dumps({str(n): figures for n, figures in rows}, indent=2))
        return
    table = ((str(n), f"{f['overlapped_ms']:.0f}", f"{f['register_ms']:.0f}", f"{f['peak_rss_mb']:.0f}") for n, f in rows)
    title = f"the same graphs at other N0: {len(chosen)} scans, median of {repeat}, {os.cpu_count()} cores"
    console.print(_table(title, ("N0", "snowlo run loop ms / frame", "register() ms / frame", "peak RSS MB"), table, right=(1, 2, 3)))


def _bench_sources(data: Path | None, scans: int, repeat: int, as_json: bool) -> None:
    import json
    import tempfile

    from snowlo.evaluation.bench import folder_scans, simulated_scans, source_read_rates

    _need("bench --sources", "bags", "rosbags")
    if data is None:
        _need("bench --sources without --data (simulated scans)", "sim", "open3d")
    with tempfile.TemporaryDirectory() as tmp, console.status("writing the scans as each source, then timing reads (medians)..."):
        chosen = folder_scans(data, scans) if data else simulated_scans(scans)
        rows = source_read_rates(chosen, Path(tmp), repeat)
    if as_json:
        print(json.dumps({name: {"open_ms": o, "scans_per_s": r, "mb_per_s": mb} for name, o, r, mb in rows}, indent=2))
        return
    title = f"reading {len(chosen)} scans ({len(chosen[0].xyz) // 1000}k points each) in order, median of {repeat}"
    table = ((name, f"{o:.1f}", f"{r:.0f}", f"{mb:.0f}") for name, o, r, mb in rows)
    console.print(_table(title, ("source", "open (index) ms", "scans / s", "MB / s"), table, right=(1, 2, 3)))


def _installed(*modules: str) -> bool:
    import importlib.util

    return all(importlib.util.find_spec(name) is not None for name in modules)


def _need(command: str, extra: str, *modules: str) -> None:
    """A one-line error naming the extra to install when a command's optional modules are missing."""
    missing = [name for name in modules if not _installed(name)]
    if missing:
        raise fail(f"'snowlo {command}' needs {' and '.join(missing)}: pip install 'snowlo[{extra}]'")


def _need_export_extra(command: str) -> None:
    _need(command, "export", "torch", "onnx")


@app.command()
def export(
    checkpoint: Path = typer.Argument(..., help="A snowlo checkpoint (.pt) written by save_checkpoint / snowlo train."),
    out_dir: Path = typer.Argument(..., help="New model directory to write (graphs + manifest.json)."),
    force: bool = typer.Option(False, "--force", help="Replace OUT_DIR if it exists (swapped in only when complete)."),
    attention: str = typer.Option(
        "fused", "--attention", help="fused: the l0 attention as onnxruntime's flash MultiHeadAttention; portable: default ONNX ops only (other runtimes)."
    ),
) -> None:
    """Export CHECKPOINT to ONNX graphs in OUT_DIR and validate them against torch."""
    _need_export_extra("export")
    import json

    from snowlo.export import export_model

    t0 = time.perf_counter()
    with console.status(f"exporting {checkpoint} (tracing, checking, validating each graph)..."):
        out = export_model(checkpoint, out_dir, overwrite=force, attention=attention)
    manifest = json.loads((out / "manifest.json").read_text())
    rows = [(name, g["file"], g["sha256"][:16], str(len(g["inputs"])), ", ".join(o["name"] for o in g["outputs"])) for name, g in manifest["graphs"].items()]
    console.print(_table(f"{out} (opset {manifest['opset']}, config {manifest['config_hash'][:12]})", ("graph", "file", "sha256", "inputs", "outputs"), rows))
    console.print(f"exported in {time.perf_counter() - t0:.1f} s; validated against torch on the example pair")


@app.command()
def parity(
    checkpoint: Path = typer.Argument(..., help="The checkpoint the model directory claims to be."),
    model_dir: Path = typer.Argument(..., help="A model directory written by 'snowlo export'."),
    frames: int = typer.Option(3, "--frames", min=2, help="Test frames (consecutive pairs are compared)."),
    data: Path = typer.Option(None, "--data", help="Use the first --frames scans of this folder, KITTI sequence or recording instead of synthetic frames."),
    topic: str = typer.Option(None, "--topic", help=TOPIC_HELP),
    json_file: Path = typer.Option(None, "--json", help="Also write the full report as JSON to this new file."),
    force: bool = typer.Option(False, "--force", help="Replace an existing --json file."),
    threads: int = typer.Option(None, "--threads", help="onnxruntime intra-op threads (default: all cores)."),
) -> None:
    """Compare the torch model with the exported runtime; exit 0 within tolerance, 1 if not, 2 on bad input."""
    _need_export_extra("parity")
    import json

    from snowlo.export import check_parity
    from snowlo.runtime.files import atomic_write_text

    if json_file is not None and json_file.exists() and not force:
        raise fail(f"{json_file}: already exists; not overwriting it (pass --force)")
    with console.status("running torch and the runtime on the same frames..."):
        report = check_parity(checkpoint, model_dir, frames=frames, threads=threads, data=data, topic=topic)
    tol = report.tolerances
    for note in report.notes:
        console.print(f"[yellow]note:[/yellow] {note}")
    for problem in report.problems:
        console.print(f"[bold red]FAIL:[/bold red] {problem}")
    if report.outputs:
        outputs = [
            (d.name, str(d.shape), d.dtype, f"{d.max_abs:.2e}", f"{d.max_rel:.2e}", f"[red]{d.problem}" if d.problem else _mark(d.ok)) for d in report.outputs
        ]
        title = f"graph outputs over {report.pairs} pairs (atol {tol['graph_atol']:g}, rtol {tol['graph_rtol']:g})"
        console.print(_table(title, ("output", "shape", "dtype", "max abs", "max rel", ""), outputs, right=(3, 4)))
        poses = [(p.name, f"{p.rotation_rad:.2e}", f"{p.translation_m:.2e}", _mark(p.ok)) for p in report.poses]
        title = f"poses (<= {tol['rotation_rad']:g} rad, <= {tol['translation_m']:g} m)"
        console.print(_table(title, ("pose", "rotation err (rad)", "translation err (m)", ""), poses, right=(1, 2)))
        neighbours = [(str(n.level), str(n.queries), str(n.differing), str(n.tied), _mark(n.ok)) for n in report.neighbours]
        console.print(_table("cost-volume neighbour sets: torch search vs runtime kNN", ("level", "query points", "differing", "tied at k-th", ""), neighbours))
    if json_file is not None:
        atomic_write_text(json_file, json.dumps(report.to_dict(), indent=2) + "\n", overwrite=force)
    console.print("[bold green]PARITY OK[/bold green]" if report.ok else "[bold red]PARITY FAILED[/bold red]")
    raise typer.Exit(0 if report.ok else 1)


@app.command()
def run(
    model_dir: Path = typer.Argument(..., help="A model directory written by 'snowlo export'."),
    data: Path = typer.Argument(
        ...,
        help="A folder of scans, a KITTI sequence folder (velodyne/, poses.txt, times.txt, calib.txt), or a recording (.bag, .mcap, .db3, ROS 2 bag folder).",
    ),
    topic: str = typer.Option(None, "--topic", help=TOPIC_HELP),
    out: Path = typer.Option(Path("runs"), "--out", help="Where new run folders are created (never overwritten)."),
    threads: int = typer.Option(None, "--threads", help="onnxruntime intra-op threads (default: all cores)."),
    start: int = typer.Option(0, "--start", min=0, help="First scan index."),
    max_frames: int = typer.Option(None, "--max-frames", min=2, help="At most this many scans."),
    guard: bool = typer.Option(True, "--guard/--no-guard", help="Replace implausible steps by the previous one and flag them (runtime/motion_guard.py)."),
    ground_alignment: bool = typer.Option(
        True, "--ground-alignment/--no-ground-alignment", help="Take each step's z, roll and pitch from the two scans' ground planes (runtime/ground.py)."
    ),
    overlap: bool = typer.Option(True, "--overlap/--no-overlap", help="Prepare the next scan while the graphs of this one run (same poses)."),
    prior: bool = typer.Option(True, "--prior/--no-prior", help="Start each step's estimate from the previous step (constant velocity), not the identity."),
    rate: float = typer.Option(
        None, "--rate", help="Frame rate (Hz) of data without timestamps (default 10, KITTI's): the motion guard's limits and the TUM stamps."
    ),
    mask: bool = typer.Option(
        True, "--mask/--no-mask", help="The intensity mask (paper eq. mask: I >= 0.01 max I); off for an intensity field with outliers or without meaning."
    ),
    refine: bool = typer.Option(
        True, "--refine/--no-refine", help="Refine the network's step by point-to-plane iterations on the two scans' own clouds (runtime/refine.py)."
    ),
    finest_level: int = typer.Option(
        0,
        "--finest-level",
        min=0,
        max=3,
        help="The finest level the network runs: 0, all four flow heads (default); 1 skips the largest graph: faster, other poses (docs/accuracy.md).",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON instead of tables."),
) -> None:
    """Run odometry over DATA: writes poses (KITTI, TUM), timings and metrics into a new run folder."""
    import json

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from snowlo.runtime.pipeline import run_sequence

    columns = (TextColumn("[bold]odometry"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[fps]} frames/s"), TimeRemainingColumn())
    with Progress(*columns, console=err_console, transient=True, disable=as_json) as progress:
        task = progress.add_task("run", total=None, fps="-")
        t0 = time.perf_counter()

        def on_frame(done: int, total: int) -> None:
            progress.update(task, completed=done, total=total, fps=f"{done / (time.perf_counter() - t0):.1f}")

        options = dict(threads=threads, start=start, max_frames=max_frames, guard=guard, ground_alignment=ground_alignment, overlap=overlap)
        options.update(topic=topic, prior=prior, refine=refine, finest_level=finest_level, mask=mask, rate_hz=rate)
        result = run_sequence(model_dir, data, out, on_frame=on_frame, **options)
    summary = result.summary()
    if result.sequence.times is None:
        err_console.print(
            f"[yellow]note:[/yellow] {data} has no timestamps: TUM stamps are frame index / 10 Hz, and the motion guard's limits assume 10 Hz "
            "(--rate HZ for another rate)"
        )
    if as_json:
        print(json.dumps(summary, indent=2))
        raise typer.Exit(2 if result.stopped_by not in (None, "signal") else 130 if result.interrupted else 0)
    title = f"{result.sequence.name}: {len(result.frames)} frames, {result.frames_per_second:.1f} frames/s"
    console.print(_table(title, ("stage", "median ms / frame"), ((name, f"{ms:.1f}") for name, ms in summary["median_ms"].items()), right=(1,)))
    replaced = result.replaced_steps
    if replaced:
        shown = _first_five([f"{k} ({v})" for k, v in replaced.items()])
        console.print(
            f"[yellow]motion guard:[/yellow] replaced {len(replaced)} implausible steps by the previous one: frames {shown} (metadata.json lists all)"
        )
    skipped = result.skipped_scans
    if skipped:
        shown = _first_five([str(k) for k in skipped])
        console.print(
            f"[yellow]unusable scans:[/yellow] {len(skipped)} had too little to register ({next(iter(skipped.values()))}); "
            f"their steps are the previous one: frames {shown} (metadata.json lists all)"
        )
    missing = result.missing_scans
    if missing:
        shown = _first_five([f"{k} ({v} missing)" for k, v in missing.items()])
        console.print(
            f"[yellow]gaps in the timestamps:[/yellow] {sum(missing.values())} scans missing before {len(missing)} frames, "
            f"coasted over at constant velocity: frames {shown} (metadata.json lists all)"
        )
    if result.metrics:
        console.print(_metrics_table(result.metrics, f"vs {result.sequence.gt_file}"))
    console.print(f"results: {result.run_dir}  (poses_kitti.txt, poses_tum.txt, timings.csv, metadata.json)")
    if result.stopped_by not in (None, "signal"):  # a scan that cannot be read: what came before it is kept
        err_console.print(f"[bold red]error:[/bold red] {result.stopped_by}")
        err_console.print(f"the {len(result.frames)} frames before it are in {result.run_dir} (latest not moved)")
        raise typer.Exit(2)
    if result.interrupted:
        err_console.print(f"[yellow]interrupted:[/yellow] stopped after {len(result.frames)} frames; their results are in {result.run_dir} (latest not moved)")
        raise typer.Exit(130)


def _first_five(items: list[str]) -> str:
    """A run's flagged frames for its summary line: the first five, and how many more (metadata.json lists all)."""
    return ", ".join(items[:5]) + (f" and {len(items) - 5} more" if len(items) > 5 else "")


@app.command("eval")
def evaluate(
    gt: Path = typer.Argument(..., help="Ground-truth poses (KITTI 12 columns or TUM 8 columns)."),
    est: Path = typer.Argument(..., help="Estimated poses, same format family, same number of poses."),
    plot: Path = typer.Option(None, "--plot", help="Write a top-view trajectory plot (PNG) to this new file."),
    force: bool = typer.Option(False, "--force", help="Replace an existing --plot file."),
    as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON."),
) -> None:
    """KITTI t_rel (%), r_rel (deg/100 m) and ATE (m, SE(3)-aligned RMSE) of EST against GT."""
    import json

    from snowlo.runtime.metrics import evaluate_trajectory
    from snowlo.runtime.poses import read_poses

    gt_poses, est_poses = read_poses(gt), read_poses(est)
    if len(gt_poses) != len(est_poses):
        raise fail(f"{est}: {len(est_poses)} poses, but the ground truth {gt} has {len(gt_poses)}")
    if plot is not None and plot.exists() and not force:
        raise fail(f"{plot}: already exists; not overwriting it (pass --force)")
    metrics = {**evaluate_trajectory(gt_poses, est_poses).to_dict(), "frames": len(gt_poses)}
    if plot is not None:
        from snowlo.evaluation.plot import plot_top_view

        plot_top_view(plot, gt_poses, {est.name: est_poses}, title=f"{est.name}: t_rel {metrics['t_rel_percent']:.2f} %, ATE {metrics['ate_m']:.2f} m")
    if as_json:
        print(json.dumps(metrics, indent=2))
        return
    console.print(_metrics_table(metrics, f"{est} vs {gt}"))
    if plot is not None:
        console.print(f"plot: {plot}")


@app.command()
def simulate(
    out: Path = typer.Argument(..., help="New folder for the sequence (KITTI layout + SemanticKITTI labels)."),
    frames: int = typer.Option(100, "--frames", min=1, help="Scans to simulate (10 Hz)."),
    snow: str = typer.Option("heavy", "--snow", help="none | light | heavy"),
    seed: int = typer.Option(0, "--seed", help="Scene, trajectory and noise seed; same seed -> identical bytes."),
    sensor: str = typer.Option("hdl64", "--sensor", help="hdl64 | vlp32 | vlp16 | os1-128"),
    scene: str = typer.Option("city", "--scene", help="city (street grid) | rural (winding road, rolling terrain, fields, trees) | parking (a lot)"),
    speed: str = typer.Option(None, "--speed", help="MIN,MAX m/s of the drive (default: the scene's: city 4,11; rural 12,25; parking 2,5)."),
    frame_step: int = typer.Option(1, "--frame-step", min=1, help="Keep every k-th scan of the 10 Hz drive (k x the motion, at 10 / k Hz)."),
    height: float = typer.Option(None, "--height", help="Sensor height above the ground, m (default: the sensor's usual mounting)."),
    tilt: float = typer.Option(0.0, "--tilt", help="Mounting pitch, degrees, positive nose down."),
    intensity_scale: float = typer.Option(255.0, "--intensity-scale", help="Full scale of the intensity field: 255 (Velodyne) or 1 (KITTI .bin)."),
    force: bool = typer.Option(False, "--force", help="Replace OUT if it exists."),
) -> None:
    """Simulate a LiDAR sequence (a city, a rural road or a parking lot) with snow, exact poses and per-point labels."""
    _need("simulate", "sim", "open3d")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from snowlo.sim.simulator import SimConfig, write_sequence

    speeds = None
    if speed is not None:
        try:
            speeds = tuple(float(v) for v in speed.split(","))
        except ValueError:
            speeds = ()
        if len(speeds) != 2 or not 0 <= speeds[0] <= speeds[1]:
            raise fail(f"--speed {speed!r}: expected MIN,MAX in m/s with 0 <= MIN <= MAX, e.g. 15,30")
    cfg = SimConfig(
        frames=frames, snow=snow, seed=seed, sensor=sensor, scene=scene, speed_range=speeds, frame_step=frame_step,
        sensor_height=height, sensor_tilt_deg=tilt, intensity_scale=intensity_scale,
    )  # fmt: skip
    t0 = time.perf_counter()
    with Progress(TextColumn("[bold]simulate"), BarColumn(), MofNCompleteColumn(), console=err_console, transient=True) as progress:
        task = progress.add_task("sim", total=frames)
        write_sequence(out, cfg, overwrite=force, on_frame=lambda done, total: progress.update(task, completed=done))
    wall = time.perf_counter() - t0
    console.print(f"{out}: {frames} scans ({scene}, {sensor}, snow {snow}, seed {seed}) in {wall:.1f} s = {frames / wall:.1f} frames/s")


@app.command()
def train(
    data: list[Path] = typer.Argument(..., help="Sequences to train on: folders of scans, KITTI sequences, recordings (.bag, .mcap, .db3)."),
    topic: str = typer.Option(None, "--topic", help=TOPIC_HELP),
    out: Path = typer.Option(Path("training"), "--out", help="Folder for checkpoints (last.pt, epoch_NNN.pt) and train_log.csv."),
    config: Path = typer.Option(None, "--config", help="JSON/TOML with optional 'model' and 'train' tables (ModelConfig / TrainConfig fields)."),
    epochs: int = typer.Option(None, "--epochs", min=1, help="Total epochs (overrides the config)."),
    val: Path = typer.Option(None, "--val", help="Held-out sequence with ground truth: t_rel / r_rel each epoch."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out exactly where it stopped."),
    init: Path = typer.Option(None, "--init", help="Start from this checkpoint's weights (fine-tuning), e.g. the bundled one."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available) | cpu | cuda | cuda:N; under torchrun, each process its local rank's GPU."),
    amp: str = typer.Option("off", "--amp", help="Mixed precision for the networks: off | bf16 | fp16 (CUDA); geometry and the solve stay float32/64."),
    profile_steps: int = typer.Option(None, "--profile-steps", min=1, help="Only measure: pairs per second over N steps (after one warm-up); writes nothing."),
) -> None:
    """Train the network unsupervised (point-to-plane loss) on scans; a checkpoint each epoch.
    Data-parallel: torchrun --nproc_per_node K -m snowlo train ... (rank 0 writes)."""
    _need_export_extra("train")
    import os

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from snowlo.model.distributed import check as check_placement
    from snowlo.model.train import TrainConfig, measure_throughput
    from snowlo.model.train import train as run_training
    from snowlo.runtime.config import ModelConfig, read_config_file

    model_cfg, train_cfg = None, None
    if config is not None:
        tables = read_config_file(config)
        model_cfg = ModelConfig.from_dict(tables["model"]) if "model" in tables else None
        train_cfg = TrainConfig.from_dict(tables.get("train", {}))
    check_placement(device, amp)  # before anything is shown or opened
    main_rank = os.environ.get("RANK", "0") == "0"
    if profile_steps is not None:
        figures = measure_throughput(data, profile_steps, model_cfg, train_cfg, topic=topic, device=device, amp=amp)
        if main_rank:
            rows = [(k, f"{v:.3g}" if isinstance(v, float) else str(v)) for k, v in figures.items()]
            console.print(_table("training throughput", ("", ""), rows, right=(1,)))
        return
    columns = (TextColumn("[bold]epoch {task.fields[epoch]}"), BarColumn(), MofNCompleteColumn(), TextColumn("loss {task.fields[loss]}"), TimeElapsedColumn())
    with Progress(*columns, console=err_console, disable=not main_rank) as progress:
        task = progress.add_task("train", total=None, epoch=1, loss="-")
        state = {"epoch": 1}

        def on_step(step: int, total: int, loss: float) -> None:
            progress.update(task, completed=step, total=total, loss=f"{loss:.4f}", epoch=state["epoch"])

        def on_epoch(log) -> None:
            state["epoch"] = log.epoch + 1
            val_text = (
                f", val t_rel {log.val_t_rel:.2f} % r_rel {log.val_r_rel:.2f} deg/100m ATE {log.val_ate:.2f} m"
                f" (ground-aligned: {log.val_aligned_t_rel:.2f} % {log.val_aligned_r_rel:.2f} deg/100m {log.val_aligned_ate:.2f} m)"
                if val
                else ""
            )
            progress.console.print(f"epoch {log.epoch}: loss {log.train_loss:.4f}, lr {log.lr:.2g}, {log.seconds:.0f} s{val_text}")

        options = dict(val_data=val, resume=resume, epochs=epochs, init=init, on_step=on_step, on_epoch=on_epoch, topic=topic, device=device, amp=amp)
        history = run_training(data, out, model_cfg, train_cfg, **options)
    if main_rank:
        console.print(f"{len(history)} epochs; checkpoints in {out} (last.pt), log {out / 'train_log.csv'}")


@app.command()
def demo(
    out: Path = typer.Option(None, "--out", help="New folder for the demo's sequence, model, plot (default: demo-<time>)."),
    frames: int = typer.Option(60, "--frames", min=5, help="Scans to simulate."),
    snow: str = typer.Option("heavy", "--snow", help="none | light | heavy"),
    seed: int = typer.Option(7, "--seed", help="Simulation seed (the shipped model never saw seed 7)."),
    threads: int = typer.Option(None, "--threads", help="onnxruntime intra-op threads."),
) -> None:
    """Simulate a snowy sequence, export the bundled model, run it on CPU and compare with ICP."""
    _need_export_extra("demo")
    import datetime

    from snowlo.evaluation.compare import run_demo

    out = out or Path(f"demo-{datetime.datetime.now():%Y%m%d-%H%M%S}")
    run_demo(out, frames, seed, snow, console, threads)


@app.command()
def snow(
    data: Path = typer.Argument(..., help="A simulated sequence (velodyne/ + labels/ in SemanticKITTI format)."),
    frames: int = typer.Option(10, "--frames", min=1, help="Scans to evaluate."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
    stats: bool = typer.Option(False, "--stats", help="Instead: what the snow looks like (shares, ranges, intensities), e.g. simulated vs WADS."),
) -> None:
    """Snow filters against the labels: the intensity mask (and its threshold), DROR and DSOR."""
    _need("snow", "sim", "open3d")
    import dataclasses
    import json

    from snowlo.evaluation.snow_filters import score_snow_filters, snow_statistics
    from snowlo.sim.simulator import FALLING_SNOW

    if stats:
        figures = snow_statistics(data, frames)
        if as_json:
            print(json.dumps(dataclasses.asdict(figures), indent=2))
            return
        rows = [(name, ", ".join(f"{v:.3g}" for v in value) if isinstance(value, tuple) else f"{value:.3g}") for name, value in vars(figures).items()]
        console.print(_table(f"snow in {data}", ("", ""), rows, right=(1,)))
        return

    name, used, scores = score_snow_filters(data, frames)
    if as_json:
        print(json.dumps({k: vars(v) for k, v in scores.items()}, indent=2))
        return
    rows = [(method, f"{r.ms_per_frame:.2f}", f"{r.precision:.3f}", f"{r.recall:.3f}") for method, r in scores.items()]
    console.print(
        _table(f"falling-snow removal on {used} scans of {name} (label {FALLING_SNOW})", ("method", "ms / frame", "precision", "recall"), rows, right=(1, 2, 3))
    )


@app.command()
def accuracy(
    checkpoint: Path = typer.Argument(None, help="Checkpoint to evaluate (default: the bundled one)."),
    report: Path = typer.Option(Path("docs/accuracy.md"), "--report", help="Markdown file whose results block is rewritten."),
    data_root: Path = typer.Option(Path("accuracy-data"), "--data", help="Where the evaluation sequences are simulated (reused)."),
    frames: int = typer.Option(300, "--frames", min=20, help="Scans per sequence."),
    seed: int = typer.Option(909, "--seed", help="Simulation seed (never used in training or to choose a setting: 900, 902-908 chose the refinement's)."),
    threads: int = typer.Option(None, "--threads", help="onnxruntime intra-op threads."),
) -> None:
    """Regenerate the accuracy report: clear and heavy snow, snowlo (with/without mask) vs ICP and constant velocity."""
    _need_export_extra("accuracy")
    from snowlo.evaluation.compare import bundled_checkpoint, run_accuracy_report

    checkpoint = checkpoint or bundled_checkpoint()
    if checkpoint is None:
        raise fail("no checkpoint given and none is bundled with this install")
    run_accuracy_report(checkpoint, report, data_root, frames, seed, console, threads)


def _metrics_table(metrics: dict, title: str) -> Table:
    row = (f"{metrics['t_rel_percent']:.3f}", f"{metrics['r_rel_deg_per_100m']:.3f}", f"{metrics['ate_m']:.3f}")
    return _table(title, ("t_rel (%)", "r_rel (deg/100 m)", "ATE (m)"), [row], right=(0, 1, 2), caption=f"segments: {metrics['segments']}")


def _table(title: str, columns: tuple[str, ...], rows, right: tuple[int, ...] = (), caption: str | None = None) -> Table:
    """A rich table; the columns whose index is in ``right`` are right-aligned (numbers)."""
    table = Table(title=title, caption=caption)
    for i, col in enumerate(columns):
        table.add_column(col, justify="right" if i in right else "left")
    for row in rows:
        table.add_row(*row)
    return table


def _mark(ok: bool) -> str:
    return "[green]ok[/green]" if ok else "[bold red]FAIL[/bold red]"


def print_error(message: str) -> None:
    """One red 'error:' and the message verbatim (no markup: paths may contain brackets; no wrapping)."""
    err_console.print("[bold red]error:[/bold red] ", end="")
    err_console.print(message, markup=False, highlight=False)


def fail(message: str, code: int = 2) -> typer.Exit:
    print_error(message)
    return typer.Exit(code)


def main() -> None:
    """Console entry point (``snowlo``). Warnings (a scan without intensity, a recording cut short) are one line each."""
    import warnings

    warnings.showwarning = lambda message, category, *_, **__: err_console.print(f"[yellow]warning:[/yellow] {message}", highlight=False)
    app()


if __name__ == "__main__":
    main()
