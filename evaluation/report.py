"""``snowlo accuracy``: the report's evaluation sets of one unseen seed, each through every method, written into
docs/accuracy.md's results block."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..runtime.errors import UsageError
from .methods import HELD_OUT_METHODS, PLATFORM_METHODS, REPORT_METHODS, SKEW_METHODS, UNSKEWED_METHODS, MethodResult, compare_methods, plotted, result_cells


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
    motion: str = "vehicle"  # how the sensor moves (sim.config.MOTIONS); "handheld": run as snowlo run --platform handheld
    skew: bool = False  # scans as the sensor takes them (per-point time)
    speed: tuple[float, float] | None = None  # m/s (None: the scene's)
    lateral: float | None = None  # m/s^2 in corners (SimConfig.max_lateral_accel)
    methods: tuple[str, ...] = ()  # the rows of its table (empty: chosen by its kind, methods_for)


EVALUATION_SETS = (
    EvaluationSet("none", "clear", "none"),
    EvaluationSet("heavy", "heavy snow", "heavy"),
    EvaluationSet("vlp32-none", "clear, vlp32 (held-out sensor)", "none", "vlp32", 150, held_out=True),
    EvaluationSet("vlp32-heavy", "heavy snow, vlp32 (held-out sensor)", "heavy", "vlp32", 150, held_out=True),
    EvaluationSet("heavy-step3", "heavy snow, every 3rd scan (3.3 Hz, 3x the motion; held out)", "heavy", frames=450, step=3, held_out=True),
    EvaluationSet("heavy-step5", "heavy snow, every 5th scan (2 Hz, 5x the motion; held out)", "heavy", frames=450, step=5, held_out=True),
    EvaluationSet("rural-none", "clear, rural road at 12-25 m/s (held-out scene family)", "none", scene="rural", frames=150, held_out=True),
    EvaluationSet("rural-heavy", "heavy snow, rural road at 12-25 m/s (held-out scene family)", "heavy", scene="rural", frames=150, held_out=True),
    EvaluationSet("parking-heavy", "heavy snow, parking lot (held-out scene family)", "heavy", scene="parking", frames=150, held_out=True),
    EvaluationSet("handheld-street", "light snow, a handheld vlp16 walked along the street grid", "light", "vlp16", 150, held_out=True, motion="handheld"),
    EvaluationSet("indoor", "a handheld os1-128 walked through a building's floor", "none", "os1-128", 150, held_out=True, scene="indoor", motion="handheld"),
    EvaluationSet(
        "skewed",
        "skewed scans at up to 15-25 m/s on the street grid, slowing for its corners",
        "none",
        frames=150,
        held_out=True,
        skew=True,
        speed=(15.0, 25.0),
        lateral=4.0,
    ),
    # the skewed set's drive with instantaneous scans: what deskewing should recover (the same seed, the same path)
    EvaluationSet(
        "unskewed",
        "the skewed set's drive, its scans instantaneous (deskewing's oracle)",
        "none",
        frames=150,
        held_out=True,
        speed=(15.0, 25.0),
        lateral=4.0,
        methods=UNSKEWED_METHODS,
    ),
)


REPORT_START, REPORT_END = "<!-- accuracy-results:start -->", "<!-- accuracy-results:end -->"


def methods_for(chosen: EvaluationSet) -> tuple[str, ...]:
    if chosen.methods:
        return chosen.methods
    if chosen.skew:
        return SKEW_METHODS
    if chosen.motion == "handheld":
        return PLATFORM_METHODS
    return HELD_OUT_METHODS if chosen.held_out else REPORT_METHODS


def evaluation_sequence(data_root: Path, chosen: EvaluationSet, seed: int, frames: int) -> Path:
    """The simulated drive of ``chosen`` under ``data_root`` (simulated once, then reused). ``frames``
    (the report's --frames) sets the length of the sets at the default 300; the others scale with it."""
    from snowlo.sim.simulator import SimConfig, write_sequence

    count = max(20, chosen.frames * frames // 300)
    seq_dir = data_root / f"eval-seed{seed}-{chosen.key}-{count}"
    if (seq_dir / "poses.txt").is_file():
        return seq_dir
    cfg = SimConfig(
        frames=count,
        snow=chosen.snow,
        seed=seed,
        sensor=chosen.sensor,
        scene=chosen.scene,
        motion=chosen.motion,
        skew=chosen.skew,
        speed_range=chosen.speed,
        max_lateral_accel=chosen.lateral,
    )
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


def _report_text(report: Path) -> str:
    """The report's text, which must hold one results block to rewrite (a new file gets one); checked writable."""
    from snowlo.runtime.files import writable_folder

    writable_folder(report.parent, "--report folder")
    if report.exists() and not report.is_file():
        raise UsageError(f"{report}: is not a file; --report names a Markdown file")
    text = report.read_text(encoding="utf-8") if report.is_file() else f"# Accuracy\n\n{REPORT_START}\n{REPORT_END}\n"
    if text.count(REPORT_START) != 1 or text.count(REPORT_END) != 1 or text.index(REPORT_START) > text.index(REPORT_END):
        raise UsageError(f"{report}: has no {REPORT_START} ... {REPORT_END} block (once, in that order) to fill in")
    return text


def run_accuracy_report(
    checkpoint: Path,
    report: Path,
    data_root: Path,
    frames: int,
    seed: int,
    on_set: Callable[[str, dict[str, MethodResult]], None],
    threads: int | None = None,
    only: tuple[str, ...] = (),
) -> dict[str, dict[str, MethodResult]]:
    """The ``EVALUATION_SETS`` of one unseen seed: clear and heavy snow on the training sensor (the same
    city and drive, so the snow is the only difference), and held-out kinds: a sensor the shipped
    model never saw (vlp32), 3x the inter-frame motion, and scene families it never saw (a rural road,
    a parking lot, a handheld sensor outdoors and indoors, skewed scans); the results block of ``report`` rewritten.
    ``on_set(title, results)`` after each set. ``only``: these sets' keys alone, and the report left as it is."""
    unknown = sorted(set(only) - {s.key for s in EVALUATION_SETS})
    if unknown:
        raise UsageError(f"--sets {', '.join(unknown)}: no such evaluation set (sets: {', '.join(s.key for s in EVALUATION_SETS)})")
    if not only:  # before any set is computed: a report with nowhere to put the results is refused now, not in an hour
        _report_text(report)
    import datetime
    import tempfile

    from snowlo.evaluation.plot import plot_trajectories
    from snowlo.export import export_model

    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = export_model(checkpoint, Path(tmp) / "model")
        all_results = {}
        lines = []
        for chosen in (s for s in EVALUATION_SETS if not only or s.key in only):
            seq_dir = evaluation_sequence(data_root, chosen, seed, frames)
            gt, results, segments = compare_methods(model_dir, seq_dir, threads, methods_for(chosen), "handheld" if chosen.motion == "handheld" else "car")
            all_results[chosen.key] = results
            scans = len(gt)
            on_set(f"{chosen.label}: {scans} scans, seed {seed}, segments {segments}", results)
            if only:
                continue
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
    if only:
        return all_results
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines.append(f"_Generated {stamp} by `snowlo accuracy {checkpoint.name}` in {time.perf_counter() - t_start:.0f} s._")
    block = "\n".join([REPORT_START, *lines, REPORT_END])
    head, rest = _report_text(report).split(REPORT_START, 1)
    tail = rest.split(REPORT_END, 1)[1]
    from snowlo.runtime.files import atomic_write_text

    atomic_write_text(report, head + block + tail, overwrite=True)
    return all_results
