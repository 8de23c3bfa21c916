"""``snowlo fleet``: one model (and the one it replaces) over many recordings at once, on Ray.

    logs (folders, bags, globs, list files) -> one Ray task per log and model: the verified model directory's bytes
    shipped once, re-verified by sha256 in the worker -> ``run_sequence`` into OUT/<log>/<model>/ -> a result file
    written atomically (a rerun skips the logs that have one) -> optional parity on the log's first frames

Without an address Ray starts on this machine; ``address`` joins a running cluster. A log whose run raises is retried
(``retries``; a worker that dies is retried by Ray), then reported failed with its error; it never stops the others.
"""

from __future__ import annotations

import glob
import hashlib
import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..runtime.errors import SnowloError, UsageError
from ..runtime.files import atomic_write_text, json_text
from ..runtime.io import SCAN_SUFFIXES
from ..runtime.manifest import MANIFEST_NAME, open_model_dir
from ..runtime.options import DeploymentOptions
from ..runtime.sources import recording


@dataclass(frozen=True)
class FleetOptions:
    threads: int = 1  # CPUs (and onnxruntime threads) per task
    retries: int = 2  # a run that raises (or whose worker dies) is tried this many more times
    parity_checkpoint: Path | None = None  # checked against the first model's directory on each log
    parity_frames: int = 3
    deployment: DeploymentOptions = DeploymentOptions()
    address: str | None = None  # a Ray cluster to join (None: start one on this machine)
    cpus: int | None = None  # CPUs of the local Ray (None: the machine's)


@dataclass
class LogResult:
    log: str  # as given (resolved path)
    key: str  # its folder name under OUT
    model: str  # "new" or "old"
    status: str  # done | failed | interrupted
    frames: int = 0
    t_rel: float | None = None
    r_rel: float | None = None
    ate: float | None = None
    fps: float | None = None
    replaced: int = 0
    skipped: int = 0
    run_dir: str | None = None
    parity: bool | None = None  # None: not checked
    error: str | None = None
    attempts: int = 1


def discover_logs(inputs: list[str]) -> list[Path]:
    """Every recording or sequence the inputs name: a recording or sequence itself, a folder of them, a glob, or a
    text file listing them (one per line, relative to the file; # comments). In the order given, each once. A log
    is taken by what it looks like, not opened: a damaged one is run, and reported failed, beside the others."""
    found: list[Path] = []

    def add(path: Path) -> None:
        if path.suffix.lower() == ".txt" and path.is_file():
            for line in path.read_text().splitlines():
                line = line.split("#", 1)[0].strip()
                if line:
                    add((path.parent / line) if not Path(line).is_absolute() else Path(line))
            return
        if not path.exists():
            raise UsageError(f"{path}: no such recording or sequence")
        if _looks_like_log(path):
            found.append(path.resolve())
            return
        children = sorted(p for p in path.iterdir() if _looks_like_log(p)) if path.is_dir() else []
        if not children:
            raise UsageError(f"{path}: neither a recording or sequence nor a folder of them")
        found.extend(p.resolve() for p in children)

    for item in inputs:
        matches = sorted(glob.glob(item)) if any(c in item for c in "*?[") else [item]
        if not matches:
            raise UsageError(f"{item}: matches nothing")
        for match in matches:
            add(Path(match))
    unique = list(dict.fromkeys(found))
    if not unique:
        raise UsageError("no recordings or sequences to run")
    return unique


def _looks_like_log(path: Path) -> bool:
    """A recording file, a ROS 2 bag folder, a KITTI sequence, or a folder of scan files."""
    if path.is_file():
        return recording.accepts(path)
    if not path.is_dir():
        return False
    return recording.accepts(path) or (path / "velodyne").is_dir() or any(p.suffix.lower() in SCAN_SUFFIXES for p in path.iterdir())


def log_keys(logs: list[Path]) -> dict[Path, str]:
    """A folder name under OUT for each log: its name, made unique with a short hash of its path where two share one."""
    names = [p.name.replace(".", "_") for p in logs]
    return {p: n if names.count(n) == 1 else f"{n}-{hashlib.sha256(str(p).encode()).hexdigest()[:8]}" for p, n in zip(logs, names)}


def packed_model(model_dir: Path) -> dict[str, bytes]:
    """The verified model directory's files, as bytes (open_model_dir checks every sha256 first)."""
    opened = open_model_dir(model_dir)
    return {MANIFEST_NAME: (Path(model_dir) / MANIFEST_NAME).read_bytes(), **{opened.graph_path(n).name: b for n, b in opened.graph_bytes.items()}}


def run_one(packed: dict[str, bytes], log: str, out_root: str, model: str, key: str, options: FleetOptions, checkpoint_bytes: bytes | None) -> dict:
    """One log with one model, in a worker: the model directory unpacked and verified again, the run, parity."""
    from ..runtime.pipeline import RunOptions, run_sequence

    with tempfile.TemporaryDirectory(prefix="snowlo-fleet-") as tmp:
        model_dir = Path(tmp) / "model"
        model_dir.mkdir()
        for name, blob in packed.items():
            (model_dir / name).write_bytes(blob)
        open_model_dir(model_dir)  # the worker's own sha256 check of what it received
        result = LogResult(log, key, model, "done")
        try:
            # a task of one CPU prepares the next scan on the same thread (overlap off): the other tasks have the other cores
            run_options = RunOptions(threads=options.threads, overlap=options.threads > 1)
            ran = run_sequence(model_dir, log, Path(out_root) / key / model, options.deployment, run_options)
        except SnowloError as exc:  # the log's own problem (a bad file): the same on every try
            return asdict(LogResult(log, key, model, "failed", error=str(exc)))
        metrics = ran.metrics or {}
        result.frames, result.fps, result.run_dir = len(ran.frames), ran.frames_per_second, str(ran.run_dir)
        result.t_rel, result.r_rel, result.ate = (metrics.get(k) for k in ("t_rel_percent", "r_rel_deg_per_100m", "ate_m"))
        result.replaced, result.skipped = len(ran.replaced_steps), len(ran.skipped_scans)
        if checkpoint_bytes is not None and model == "new":
            from ..export import check_parity

            checkpoint = Path(tmp) / "checkpoint.pt"
            checkpoint.write_bytes(checkpoint_bytes)
            result.parity = check_parity(checkpoint, model_dir, frames=options.parity_frames, threads=options.threads, data=log).ok
        return asdict(result)


@dataclass
class FleetRun:
    results: list[LogResult] = field(default_factory=list)
    wall_s: float = 0.0
    interrupted: bool = False

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.results if r.status == "done")


def run_fleet(
    model_dir: Path, logs: list[Path], out: Path, options: FleetOptions, compare: Path | None = None, on_result: Callable[[LogResult], None] | None = None
) -> FleetRun:
    """Every log with ``model_dir`` (and ``compare``) on Ray; results already in ``out`` are kept, not run again."""
    import ray

    out.mkdir(parents=True, exist_ok=True)
    models = {"new": packed_model(model_dir), **({"old": packed_model(compare)} if compare is not None else {})}
    checkpoint = Path(options.parity_checkpoint).read_bytes() if options.parity_checkpoint is not None else None
    keys, fleet, started = log_keys(logs), FleetRun(), time.perf_counter()
    todo = []
    for log in logs:
        for model in models:
            done = out / keys[log] / f"{model}.json"
            if done.is_file():  # finished by an earlier run of the same fleet
                fleet.results.append(LogResult(**json.loads(done.read_text())))
                if on_result:
                    on_result(fleet.results[-1])
            else:
                todo.append((log, model))
    if not todo:
        return fleet
    owned = not ray.is_initialized()
    if owned:
        ray.init(address=options.address, num_cpus=options.cpus if options.address is None else None, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=options.threads, max_retries=options.retries, retry_exceptions=True)(run_one)
        shared = {name: ray.put(blob) for name, blob in models.items()}
        pending = {
            task.remote(shared[model], str(log), str(out), model, keys[log], options, checkpoint): (log, model)  # fmt: skip
            for log, model in todo
        }
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                log, model = pending.pop(ready[0])
                try:
                    result = LogResult(**ray.get(ready[0]))
                except Exception as exc:  # retried as often as allowed (a crash, a killed worker): reported, not raised
                    last = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
                    result = LogResult(str(log), keys[log], model, "failed", error=last, attempts=options.retries + 1)
                if result.status == "done":
                    atomic_write_text(out / keys[log] / f"{model}.json", json_text(asdict(result)), overwrite=True)
                fleet.results.append(result)
                if on_result:
                    on_result(result)
        except KeyboardInterrupt:  # finished logs are kept; the ones in flight are marked and cancelled
            fleet.interrupted = True
            for ref, (log, model) in pending.items():
                ray.cancel(ref, force=True)
                fleet.results.append(LogResult(str(log), keys[log], model, "interrupted"))
    finally:
        if owned:
            ray.shutdown()
    fleet.wall_s = time.perf_counter() - started
    return fleet


@dataclass(frozen=True)
class Verdict:
    code: int  # 0 every log ran and parity held, 1 parity failed or a regression, 2 a log could not be run
    reasons: list[str]


def verdict(fleet: FleetRun, max_regression: float) -> Verdict:
    """The fleet's exit code: 2 where a log failed (its input unusable), else 1 where parity failed on a log or the new
    model's t_rel is worse than the old one's by more than ``max_regression`` percentage points, else 0."""
    reasons = [f"{r.key} ({r.model}): {r.error}" for r in fleet.results if r.status == "failed"]
    if reasons:
        return Verdict(2, reasons)
    reasons = [f"{r.key}: parity failed" for r in fleet.results if r.parity is False]
    by_log = {}
    for r in fleet.results:
        by_log.setdefault(r.key, {})[r.model] = r
    for key, pair in by_log.items():
        new, old = pair.get("new"), pair.get("old")
        if new and old and new.t_rel is not None and old.t_rel is not None and new.t_rel - old.t_rel > max_regression:
            reasons.append(f"{key}: t_rel {new.t_rel:.2f} % against {old.t_rel:.2f} % (more than {max_regression:g} points worse)")
    return Verdict(1 if reasons else 0, reasons)


def rollup(fleet: FleetRun) -> dict[str, dict]:
    """Per parent folder and model: logs, frames, and the mean t_rel of the logs with ground truth."""
    groups: dict[tuple[str, str], list[LogResult]] = {}
    for r in fleet.results:
        groups.setdefault((Path(r.log).parent.name, r.model), []).append(r)
    out = {}
    for (folder, model), rows in sorted(groups.items()):
        rated = [r.t_rel for r in rows if r.t_rel is not None]
        out[f"{folder} ({model})"] = {
            "logs": len(rows),
            "frames": sum(r.frames for r in rows),
            "mean_t_rel": sum(rated) / len(rated) if rated else None,
            "failed": sum(r.status == "failed" for r in rows),
        }
    return out


def plot_t_rel(fleet: FleetRun, path: Path) -> Path | None:
    """t_rel per log for both models (a bar each), where any has ground truth; None when none does."""
    rows = sorted({r.key for r in fleet.results if r.t_rel is not None})
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = sorted({r.model for r in fleet.results})
    value = {(r.key, r.model): r.t_rel for r in fleet.results if r.t_rel is not None}
    fig, ax = plt.subplots(figsize=(max(6, len(rows) * 0.6), 4))
    width = 0.8 / len(models)
    for i, model in enumerate(models):
        ax.bar([k + i * width for k in range(len(rows))], [value.get((key, model), 0.0) for key in rows], width, label=model)
    ax.set_xticks([k + 0.4 - width / 2 for k in range(len(rows))], rows, rotation=45, ha="right")
    ax.set_ylabel("t_rel (%)")
    ax.legend()
    fig.tight_layout()
    with tempfile.NamedTemporaryFile(suffix=".png", dir=path.parent, delete=False) as tmp:
        fig.savefig(tmp.name, dpi=100)
    plt.close(fig)
    Path(tmp.name).replace(path)
    return path


__all__ = ["FleetOptions", "FleetRun", "LogResult", "Verdict", "discover_logs", "plot_t_rel", "rollup", "run_fleet", "verdict"]
