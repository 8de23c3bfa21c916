"""``snowlo bench stages | points | sources | realtime | fleet``: where a deployed frame's time goes, how it scales
with N0, how fast each source reads, whether a replayed recording is kept up with, and the fleet's throughput."""

from __future__ import annotations

import tempfile
from pathlib import Path

import typer

from snowlo.runtime.files import json_text

from . import render
from .common import THREADS_HELP, console, err_console, fail, installed, need, need_export_extra, status

bench_app = typer.Typer(help="Benchmarks: medians of repeated runs on the same scans, figures measured in the same run.", no_args_is_help=True)

REPEAT = typer.Option(10, "--repeat", min=1, help="Timed repeats per item (the median is printed).")
MODEL_DIR = typer.Option(None, "--model-dir", help="Time this model directory (default: the bundled checkpoint, exported to a temporary folder).")
DATA = typer.Option(None, "--data", help="Time on the first --scans scans of this folder instead of simulated ones.")
SCANS = typer.Option(6, "--scans", min=2, help="Consecutive scans to stream over.")
THREADS = typer.Option(None, "--threads", help=THREADS_HELP)
AS_JSON = typer.Option(False, "--json", help="Print the figures as JSON.")


def _scans(data: Path | None, scans: int, command: str) -> list:
    from snowlo.evaluation.bench import folder_scans, simulated_scans

    if data is None:
        need(f"{command} without --data (simulated scans)", "sim", "open3d")
    return folder_scans(data, scans) if data else simulated_scans(scans)


@bench_app.command()
def stages(
    repeat: int = REPEAT,
    model_dir: Path = MODEL_DIR,
    data: Path = DATA,
    scans: int = SCANS,
    torch_model: bool = typer.Option(True, "--torch/--no-torch", help="Also time the torch eager forward of the same checkpoint (needs snowlo[export])."),
    threads: int = THREADS,
    as_json: bool = AS_JSON,
    profile: bool = typer.Option(False, "--profile", help="Also: each graph's top ops (onnxruntime profiler) and its MACs against this machine's GEMM peak."),
) -> None:
    """Median time of every stage of a deployed frame, beside Open3D ICP-po2pl and torch on the same scans."""
    from snowlo.data import bundled_checkpoint
    from snowlo.evaluation.bench import export_in_child, run_bench

    has_torch, has_open3d = installed("torch", "onnx"), installed("open3d")
    if not has_open3d:
        err_console.print("[yellow]open3d not installed: no ICP-po2pl row (pip install 'snowlo[sim]')[/yellow]")
    checkpoint = bundled_checkpoint() if torch_model or model_dir is None else None
    with tempfile.TemporaryDirectory() as tmp, status("timing (medians)..."):
        chosen = _scans(data, scans, "bench stages")
        source = f"{len(chosen)} scans of {data}" if data else f"{len(chosen)} simulated hdl64 scans"
        if model_dir is None and checkpoint is not None and has_torch:
            model_dir = export_in_child(checkpoint, Path(tmp) / "model")
        report = run_bench(model_dir, chosen, source, repeat, threads, checkpoint if torch_model and has_torch else None, icp=has_open3d, profile=profile)
    if as_json:
        print(json_text(report.to_dict()), end="")
        return
    render.bench_stages(report, source, repeat)


def _model_config(model_dir: Path | None):
    """The configuration of the model a bench runs: the directory's, or the bundled checkpoint's."""
    if model_dir is not None:
        from snowlo.runtime.manifest import open_model_dir

        return open_model_dir(model_dir).config
    need_export_extra("bench points without --model-dir")
    from snowlo.data import bundled_checkpoint
    from snowlo.model.checkpoint import read_checkpoint
    from snowlo.runtime.config import ModelConfig

    return ModelConfig.from_saved(read_checkpoint(bundled_checkpoint())["config"])


@bench_app.command()
def points(
    counts: str = typer.Argument(..., help="N0 values separated by commas, e.g. 4096,8192,16384."),
    repeat: int = REPEAT,
    model_dir: Path = MODEL_DIR,
    data: Path = DATA,
    scans: int = SCANS,
    threads: int = THREADS,
    as_json: bool = AS_JSON,
) -> None:
    """The same graphs at other N0 (point counts are dynamic): ms per frame and peak RSS, each in a process of its own."""
    from snowlo.data import bundled_checkpoint
    from snowlo.evaluation.bench import export_in_child, point_scaling_rows

    try:
        chosen_counts = [int(p) for p in counts.split(",")]
    except ValueError:
        raise fail(f"points {counts!r}: expected point counts separated by commas, e.g. 4096,8192,16384") from None
    config = _model_config(model_dir)
    for count in chosen_counts:  # before any export or timing: a count the network cannot run at
        config.at_points(count)
    with tempfile.TemporaryDirectory() as tmp, status("timing each N0 in a process of its own (medians)..."):
        if model_dir is None:
            need_export_extra("bench points without --model-dir")
            model_dir = export_in_child(bundled_checkpoint(), Path(tmp) / "model")
        chosen = _scans(data, scans, "bench points")
        rows = point_scaling_rows(model_dir, chosen, chosen_counts, Path(tmp), repeat, threads)
    if as_json:
        print(json_text({str(n): figures for n, figures in rows}), end="")
        return
    render.bench_points(rows, len(chosen), repeat)


@bench_app.command()
def sources(repeat: int = REPEAT, data: Path = DATA, scans: int = SCANS, as_json: bool = AS_JSON) -> None:
    """Read throughput of the same scans as a KITTI folder, ROS 1 bag, ROS 2 bag and MCAP file."""
    from snowlo.evaluation.bench import source_read_rates

    need("bench sources", "bags", "rosbags")
    with tempfile.TemporaryDirectory() as tmp, status("writing the scans as each source, then timing reads (medians)..."):
        chosen = _scans(data, scans, "bench sources")
        rows = source_read_rates(chosen, Path(tmp), repeat)
    if as_json:
        print(json_text({name: {"open_ms": o, "scans_per_s": r, "mb_per_s": mb} for name, o, r, mb in rows}), end="")
        return
    render.bench_sources(rows, chosen, repeat)


@bench_app.command()
def realtime(
    data: Path = typer.Argument(..., help="A sequence or recording to replay at its own rate (its timestamps; 10 Hz without)."),
    model_dir: Path = MODEL_DIR,
    speed: float = typer.Option(1.0, "--speed", help="Replay at this multiple of the recording's rate."),
    max_frames: int = typer.Option(None, "--max-frames", min=2, help="At most this many scans."),
    threads: int = THREADS,
    as_json: bool = AS_JSON,
) -> None:
    """Real-time factor (frames processed against delivered) and per-frame latency of a replayed recording; with ground
    truth, its accuracy beside the same scans run frame by frame."""
    from snowlo.data import bundled_checkpoint
    from snowlo.evaluation.bench import export_in_child, realtime_replay

    with tempfile.TemporaryDirectory() as tmp, status(f"replaying {data} at {speed:g}x its rate..."):
        if model_dir is None:
            need_export_extra("bench realtime without --model-dir")
            model_dir = export_in_child(bundled_checkpoint(), Path(tmp) / "model")
        figures = realtime_replay(model_dir, data, Path(tmp), speed, max_frames, threads)
    if as_json:
        print(json_text(figures), end="")
        return
    render.bench_realtime(figures, data)


@bench_app.command("fleet")
def fleet_throughput(
    model_dir: Path = MODEL_DIR,
    drives: int = typer.Option(8, "--drives", min=2, help="Simulated drives."),
    frames: int = typer.Option(40, "--frames", min=5, help="Scans per drive (long enough that Ray's start-up does not dominate)."),
    workers: int = typer.Option(2, "--workers", min=1, help="Ray tasks at once (one CPU and one graph thread each)."),
    as_json: bool = AS_JSON,
) -> None:
    """snowlo fleet's frames per second over simulated drives, against the same runs one after another (a process per drive, and one warm process)."""
    need("bench fleet", "fleet", "ray")
    need("bench fleet", "sim", "open3d")
    from snowlo.data import bundled_checkpoint
    from snowlo.evaluation.bench import export_in_child, fleet_against_sequential

    with tempfile.TemporaryDirectory() as tmp, status(f"simulating {drives} drives, then running them one after another and on Ray..."):
        if model_dir is None:
            need_export_extra("bench fleet without --model-dir")
            model_dir = export_in_child(bundled_checkpoint(), Path(tmp) / "model")
        figures = fleet_against_sequential(model_dir, Path(tmp), drives, frames, workers)
    if as_json:
        print(json_text(figures), end="")
        return
    rows = [(k, f"{v:.3g}" if isinstance(v, float) else str(v)) for k, v in figures.items()]
    console.print(render.table(f"snowlo fleet: {drives} drives of {frames} scans, {workers} workers", ("", ""), rows, right=(1,)))
