"""Rich tables and summary lines of the commands' results (the libraries return data; this prints it)."""

from __future__ import annotations

import math
import os

from rich.markup import escape
from rich.table import Table
from rich.text import Text

from .common import console, err_console, say


def table(title: str, columns: tuple[str, ...], rows, right: tuple[int, ...] = (), caption: str | None = None) -> Table:
    """A rich table; the columns whose index is in ``right`` are right-aligned (numbers)."""
    out = Table(title=Text(title, style="table.title"), caption=caption)  # titles name user files: never markup
    for i, col in enumerate(columns):
        out.add_column(col, justify="right" if i in right else "left")
    for row in rows:
        out.add_row(*row)
    return out


def mark(ok: bool) -> str:
    return "[green]ok[/green]" if ok else "[bold red]FAIL[/bold red]"


def metrics_table(metrics: dict, title: str) -> Table:
    """t_rel, r_rel, ATE; a figure that cannot be computed is '-' (null in --json), and the caption says why."""
    keys = ("t_rel_percent", "r_rel_deg_per_100m", "ate_m")
    cells = tuple("-" if not math.isfinite(metrics[k]) else f"{metrics[k]:.3f}" for k in keys)
    caption = f"segments: {metrics['segments']}"
    if "-" in cells:
        caption += "; '-': too short a trajectory for it (t_rel and r_rel need a path along which a segment fits, ATE two poses)"
    return table(title, ("t_rel (%)", "r_rel (deg/100 m)", "ATE (m)"), [cells], right=(0, 1, 2), caption=caption)


def results_table(title: str, results: dict) -> Table:
    """Methods side by side (evaluation/methods.py)."""
    from snowlo.evaluation.methods import result_cells

    caption = "aligned: steps whose z, roll, pitch came from the ground planes; replaced: steps the motion guard replaced"
    columns = ("method", "t_rel %", "r_rel deg/100m", "ATE m", "ms/frame", "aligned", "replaced")
    out = table(title, columns, (result_cells(name, r) for name, r in results.items()), right=(1, 2, 3, 4, 5, 6), caption=caption)
    out.columns[0].no_wrap = True
    return out


def bench_stages(report, source: str, repeat: int) -> None:
    rows = [(name, f"{ms:.1f}") for name, ms in report.rows] + [(f"[bold]{name}[/bold]", f"{ratio:.2f}x") for name, ratio in report.ratios]
    rows.append(("peak RSS of this process (MB)", f"{report.peak_rss_mb:.0f}"))
    title = f"snowlo bench: {source} ({report.points // 1000}k points), median of {repeat}, {os.cpu_count()} cores"
    console.print(table(title, ("item", "ms"), rows, right=(1,)))
    if report.graphs:
        console.print(graph_cost_table(report))


def graph_cost_table(report) -> Table:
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
    return table(title, ("graph", "ms", "GMACs", "GFLOP/s", "of peak", "top op types (share of kernel time)"), rows, right=(1, 2, 3, 4))


def bench_points(rows, scans: int, repeat: int) -> None:
    cells = ((str(n), f"{f['overlapped_ms']:.0f}", f"{f['register_ms']:.0f}", f"{f['peak_rss_mb']:.0f}") for n, f in rows)
    title = f"the same graphs at other N0: {scans} scans, median of {repeat}, {os.cpu_count()} cores"
    console.print(table(title, ("N0", "snowlo run loop ms / frame", "register() ms / frame", "peak RSS MB"), cells, right=(1, 2, 3)))


def bench_realtime(figures: dict, data) -> None:
    latency = figures["latency_ms"]
    rows = [
        ("scans delivered (at the recording's rate)", str(figures["delivered"])),
        ("scans processed", str(figures["processed"])),
        ("real-time factor (processed / delivered)", f"{figures['realtime_factor']:.2f}"),
        *((f"latency {k}, ms (delivery to pose)", f"{v:.1f}") for k, v in latency.items()),
    ]
    for label, key in (("realtime", "metrics"), ("every frame", "metrics_every_frame")):
        if figures.get(key):
            m = figures[key]
            rows.append((f"{label}: t_rel % / r_rel deg/100 m / ATE m", f"{m['t_rel_percent']:.2f} / {m['r_rel_deg_per_100m']:.2f} / {m['ate_m']:.2f}"))
    title = f"snowlo bench realtime: {data} at {figures['speed']:g}x its {figures['frame_rate_hz']:.3g} Hz"
    console.print(table(title, ("", ""), rows, right=(1,)))


def bench_sources(rows, scans: list, repeat: int) -> None:
    title = f"reading {len(scans)} scans ({len(scans[0].xyz) // 1000}k points each) in order, median of {repeat}"
    cells = ((name, f"{o:.1f}", f"{r:.0f}", f"{mb:.0f}") for name, o, r, mb in rows)
    console.print(table(title, ("source", "open (index) ms", "scans / s", "MB / s"), cells, right=(1, 2, 3)))


def parity_report(report) -> None:
    tol = report.tolerances
    for note in report.notes:
        say("note:", "yellow", note, console)
    for problem in report.problems:
        say("FAIL:", "bold red", problem, console)
    if report.outputs:
        outputs = [
            (d.name, str(d.shape), d.dtype, f"{d.max_abs:.2e}", f"{d.max_rel:.2e}", f"[red]{d.problem}" if d.problem else mark(d.ok)) for d in report.outputs
        ]
        title = f"graph outputs over {report.pairs} pairs (atol {tol['graph_atol']:g}, rtol {tol['graph_rtol']:g})"
        console.print(table(title, ("output", "shape", "dtype", "max abs", "max rel", ""), outputs, right=(3, 4)))
        poses = [(p.name, f"{p.rotation_rad:.2e}", f"{p.translation_m:.2e}", mark(p.ok)) for p in report.poses]
        title = f"poses (<= {tol['rotation_rad']:g} rad, <= {tol['translation_m']:g} m)"
        console.print(table(title, ("pose", "rotation err (rad)", "translation err (m)", ""), poses, right=(1, 2)))
        neighbours = [(str(n.level), str(n.queries), str(n.differing), str(n.tied), mark(n.ok)) for n in report.neighbours]
        console.print(table("cost-volume neighbour sets: torch search vs runtime kNN", ("level", "query points", "differing", "tied at k-th", ""), neighbours))
    console.print("[bold green]PARITY OK[/bold green]" if report.ok else "[bold red]PARITY FAILED[/bold red]")


def first_five(items: list[str]) -> str:
    """A run's flagged frames for its summary line: the first five, and how many more (metadata.json lists all)."""
    return ", ".join(items[:5]) + (f" and {len(items) - 5} more" if len(items) > 5 else "")


def run_summary(result, summary: dict) -> None:
    """``snowlo run``'s tables and lines: stage times, flagged frames, metrics, where the results are."""
    title = f"{result.sequence.name}: {len(result.frames)} frames, {result.frames_per_second:.1f} frames/s"
    console.print(table(title, ("stage", "median ms / frame"), ((name, f"{ms:.1f}") for name, ms in summary["median_ms"].items()), right=(1,)))
    flagged = {
        "motion guard": (result.replaced_steps, lambda k, v: f"{k} ({v})", "replaced {n} implausible steps by the previous one"),
        "motion guard overruled": (
            result.overruled_steps,
            lambda k, v: f"{k} ({v})",
            "kept {n} steps over the translation change limit: they fit the scans far better than the previous step",
        ),
        "unusable scans": (result.skipped_scans, lambda k, v: str(k), "{n} had too little to register ({first}); their steps are the previous one"),
        "ground alignment": (
            result.ground_skipped,
            lambda k, v: f"{k} ({v})",
            "{n} steps kept their own z, roll and pitch (their scans had no ground plane that fits)",
        ),
        "gaps in the timestamps": (
            result.missing_scans,
            lambda k, v: f"{k} ({v} missing)",
            "{total} scans missing before {n} frames, coasted over at constant velocity",
        ),
    }
    for label, (frames, show, text) in flagged.items():
        if frames:
            values = list(frames.values())
            what = text.format(n=len(frames), first=values[0], total=sum(v for v in values if isinstance(v, int)))
            say(f"{label}:", "yellow", f"{what}: frames {first_five([show(k, v) for k, v in frames.items()])} (metadata.json lists all)", console)
    if won := summary.get("refinement_starts_won"):
        counts = ", ".join(f"{start} {n}" for start, n in sorted(won.items(), key=lambda item: -item[1]))
        acted = f"; the motion guard replaced {len(result.replaced_steps)} and kept {len(result.overruled_steps)} by their fit"
        console.print(Text(f"refinement: steps kept from each start: {counts}{acted}"))
    if (live := summary.get("realtime")) is not None:
        latency = live["latency_ms"]
        keeping = f"{live['processed']} of {live['delivered']} scans processed (real-time factor {live['realtime_factor']:.2f})"
        delays = f"; latency p50 {latency['p50']:.0f} ms, p95 {latency['p95']:.0f}, max {latency['max']:.0f}" if latency else ""
        console.print(Text(f"realtime: {keeping}{delays}"))
        if live["passed_scans"]:
            passed = first_five([str(f) for f in live["passed_scans"]])
            say(
                "passed over:",
                "yellow",
                f"{len(live['passed_scans'])} scans to keep up, their poses interpolated: frames {passed} (metadata.json lists all)",
                console,
            )
    if result.metrics:
        console.print(metrics_table(result.metrics, f"vs {result.sequence.gt_file}"))
    console.print(Text(f"results: {result.run_dir}  (poses_kitti.txt, poses_tum.txt, timings.csv, metadata.json)"))
    if result.map:
        limit = "; it reached --map-points and passed over later voxels" if result.map_full else ""
        console.print(Text(f"map: {result.map}  ({result.map_points} points, the first scan's frame{limit})"))
    if result.mcap:
        console.print(Text(f"mcap: {result.mcap}  (/odom, /tf, /points: open it in Foxglove or RViz)"))


def run_ending(result, keep_going: bool = False) -> int:
    """The exit code of a run (0 done, 1 a trajectory mostly the motion guard's, 2 a scan that cannot be read, 130
    interrupted), said on stderr; ``keep_going``: 0 for a mostly replaced one too (still said)."""
    if result.stopped_by not in (None, "signal"):  # a scan that cannot be read: what came before it is kept
        say("error:", "bold red", result.stopped_by)
        err_console.print(Text(f"the {len(result.frames)} frames before it are in {result.run_dir} (latest not moved)"))
        return 2
    if result.interrupted:
        say("interrupted:", "yellow", f"stopped after {len(result.frames)} frames; their results are in {result.run_dir} (latest not moved)")
        return 130
    if result.mostly_replaced:
        say("warning:" if keep_going else "error:", "yellow" if keep_going else "bold red", result.mostly_replaced)
        if not keep_going:
            err_console.print(Text(f"the run folder {result.run_dir} is written; --keep-going exits 0 for such a run"))
            return 1
    return 0


def fleet_summary(run, summary: dict, compared: bool) -> None:
    """Per log: frames, t_rel / r_rel / ATE, fps, replaced and skipped steps, parity; with --compare both models and
    the difference; then the roll-up per folder and the reasons for a non-zero exit."""
    by_log: dict[str, dict] = {}
    for r in run.results:
        by_log.setdefault(r.key, {})[r.model] = r

    def figures(r) -> tuple[str, ...]:
        if r is None:
            return ("-",) * 7
        if r.status != "done":
            return (r.status, *("-",) * 6)
        f = lambda v, d=2: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
        parity = "-" if r.parity is None else mark(r.parity)
        fps = f(r.fps, 1) + (" (earlier run)" if r.reused else "")
        return str(r.frames), f(r.t_rel), f(r.r_rel), f(r.ate), fps, f"{r.replaced}/{r.skipped}", parity

    columns = ["log", "frames", "t_rel %", "r_rel", "ATE m", "fps", "replaced/skipped", "parity"]
    if compared:
        columns += ["old t_rel %", "difference"]
    rows = []
    for key, pair in sorted(by_log.items()):
        new, old = pair.get("new"), pair.get("old")
        row = [escape(key), *figures(new)]  # a folder's name, never markup
        if compared:
            diff = new.t_rel - old.t_rel if new and old and new.t_rel is not None and old.t_rel is not None else None
            row += ["-" if not old or old.t_rel is None else f"{old.t_rel:.2f}", "-" if diff is None else f"{diff:+.2f}"]
        rows.append(row)
    title = f"fleet: {summary['logs']} logs, {summary['frames']} frames"
    if summary["frames_run"]:  # the rate of what ran now; reused results took no time of this run
        title += f", {summary['frames_run']} run in {summary['wall_s']:.0f} s ({summary['frames_per_second']:.1f} frames/s)"
    if summary["reused"]:
        title += f"; {summary['reused']} results reused from an earlier run (the same model, options and logs)"
    console.print(table(title, tuple(columns), rows, right=tuple(range(1, len(columns)))))
    roll = [
        (name, str(v["logs"]), str(v["frames"]), "-" if v["mean_t_rel"] is None else f"{v['mean_t_rel']:.2f}", str(v["failed"]))
        for name, v in summary["rollup"].items()
    ]
    console.print(table("per folder", ("folder (model)", "logs", "frames", "mean t_rel %", "failed"), roll, right=(1, 2, 3, 4)))
    for note in summary["notes"]:
        say("note:", "yellow", note)
    for reason in summary["reasons"]:
        say("", "yellow", reason)
    if summary["plot"]:
        console.print(Text(f"plot: {summary['plot']}"))
