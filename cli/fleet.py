"""``snowlo fleet``: its options, progress and summary (evaluation/fleet.py does the work)."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from snowlo.runtime.files import json_text

from . import render
from .common import fail, need, progress


def fleet(
    model_dir: Path = typer.Argument(..., help="The model directory to run (written by 'snowlo export')."),
    data: list[str] = typer.Argument(..., help="Recordings or sequences: folders (of them), bags, globs, or a .txt file listing them."),
    out: Path = typer.Option(..., "--out", help="Where each log's run folders and results go; a rerun skips the logs finished there."),
    compare: Path = typer.Option(None, "--compare", help="A second model directory (the one replaced) to run on the same logs."),
    parity: Path = typer.Option(None, "--parity", help="The checkpoint MODEL_DIR was exported from: parity on each log's first frames."),
    parity_frames: int = typer.Option(3, "--parity-frames", min=2, help="Frames of each log for parity."),
    threads: int = typer.Option(1, "--threads", min=1, help="CPUs (and graph threads) per log's task."),
    retries: int = typer.Option(2, "--retries", min=0, help="Tries more for a log whose run raises or whose worker dies."),
    address: str = typer.Option(None, "--address", help="A Ray cluster to join (ray://host:port or host:port); default: a local Ray."),
    cpus: int = typer.Option(None, "--cpus", min=1, help="CPUs of the local Ray (default: the machine's)."),
    max_regression: float = typer.Option(0.25, "--max-regression", min=0.0, help="Exit 1 where MODEL_DIR's t_rel is worse than --compare's by more points."),
    platform: str = typer.Option("car", "--platform", help="car | robot | handheld (as snowlo run)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Run a model (and the one it replaces) over many recordings on Ray; one table, one exit code (0 / 1 / 2)."""
    need("fleet", "fleet", "ray")
    if parity is not None:
        need("fleet --parity", "export", "torch", "onnx")
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

    from snowlo.evaluation.fleet import FleetOptions, discover_logs, plot_t_rel, rollup, run_fleet, verdict
    from snowlo.runtime.files import writable_folder
    from snowlo.runtime.options import DeploymentOptions

    writable_folder(out)
    logs = discover_logs(data)
    options = FleetOptions(threads, retries, parity, parity_frames, DeploymentOptions(platform=platform), address, cpus)
    columns = (TextColumn("[bold]fleet"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[fps]} frames/s"), TimeElapsedColumn())
    with progress(*columns, disable=as_json) as bar:
        task, t0, frames = bar.add_task("fleet", total=len(logs) * (2 if compare else 1), fps="-"), time.perf_counter(), [0]

        def on_result(result) -> None:
            frames[0] += 0 if result.reused else result.frames
            bar.update(task, advance=1, fps=f"{frames[0] / max(time.perf_counter() - t0, 1e-9):.1f}")

        run = run_fleet(model_dir, logs, out, options, compare, on_result)
    judged, plot = verdict(run, max_regression, platform), plot_t_rel(run, out / "fleet_t_rel.png") if run.results else None
    summary = {"logs": len(logs), "frames": run.frames, "frames_run": run.frames_run, "wall_s": run.wall_s, "interrupted": run.interrupted}
    summary["frames_per_second"] = run.frames_run / run.wall_s if run.frames_run and run.wall_s > 0 else None  # of the frames run now
    summary.update(reused=sum(r.reused for r in run.results), exit=judged.code, reasons=judged.reasons, notes=run.notes)
    summary.update(rollup=rollup(run), results=[r.__dict__ for r in run.results], plot=str(plot) if plot else None)
    if as_json:
        print(json_text(summary), end="")
    else:
        render.fleet_summary(run, summary, compare is not None)
    if run.interrupted:
        raise fail(f"interrupted: {sum(r.status == 'interrupted' for r in run.results)} logs in flight marked; the finished ones are kept in {out}", 130)
    raise typer.Exit(judged.code)
