"""``snowlo fleet``: one model (and the one it replaces) over many recordings at once, on Ray.

    logs (folders, bags, globs, list files) -> checks before any work (parity checkpoint, CPUs, address) -> one Ray
    task per log and model: the verified model's bytes shipped once, re-verified in the worker -> ``run_sequence``
    into OUT/<log>/<model>/ -> a result file, written atomically with what made it -> optional parity

A rerun into the same OUT reuses a result only where the model's manifest, the options, the parity checkpoint,
snowlo's version and the log itself (its files' sizes and times) are all the same; any other is run again, said so.
A log whose run raises is retried (``retries``), then reported failed with its error; it never stops the others.
"""

from __future__ import annotations

import glob
import hashlib
import importlib.util
import json
import os
import socket
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import snowlo

from ..runtime.errors import SnowloError, UsageError
from ..runtime.files import atomic_write_text, json_text
from ..runtime.io import SCAN_SUFFIXES
from ..runtime.manifest import MANIFEST_NAME, open_model_dir
from ..runtime.options import DeploymentOptions
from ..runtime.run_folder import mostly_replaced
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
    reused: bool = False  # from an earlier run of the same fleet (the same model, options and log), not run now


def discover_logs(inputs: list[str]) -> list[Path]:
    """Every recording or sequence the inputs name: a recording or sequence itself, a folder of them, a glob, or a
    text file listing them (one per line, relative to the file; # comments). In the order given, each once. A log
    is taken by what it looks like, not opened: a damaged one is run, and reported failed, beside the others.

    A ``.txt`` file is a list only where it is named (an argument, a line of a list, or a glob that asks for
    ``.txt``); a glob over a folder takes the logs in it and passes over its other files (notes, READMEs)."""
    found: list[Path] = []
    for item in inputs:
        if not any(c in item for c in "*?["):
            found += _logs_at(Path(item))
            continue
        lists = item.lower().endswith(".txt")
        matches = [Path(m) for m in sorted(glob.glob(item))]
        taken = [m for m in matches if (lists and m.suffix.lower() == ".txt" and m.is_file()) or _looks_like_log(m) or _holds_logs(m)]
        if not taken:
            raise UsageError(f"{item}: matches nothing" if not matches else f"{item}: matches no recording or sequence ({len(matches)} other paths)")
        for match in taken:
            found += _logs_at(match)
    unique = list(dict.fromkeys(found))
    if not unique:
        raise UsageError("no recordings or sequences to run")
    return unique


def _logs_at(path: Path, reading: tuple[Path, ...] = (), where: str = "") -> list[Path]:
    """The logs ``path`` names (``reading``: the list files that led here; ``where``: the list line, for errors)."""
    if path.suffix.lower() == ".txt" and path.is_file():
        here = (*reading, path.resolve())
        return [log for entry, line in _list_entries(path, reading) for log in _logs_at(entry, here, f"{path}:{line}: ")]
    if not path.exists():
        raise UsageError(f"{where}{path}: no such recording or sequence")
    if _looks_like_log(path):
        return [path.resolve()]
    if not _holds_logs(path):
        raise UsageError(f"{where}{path}: neither a recording or sequence nor a folder of them")
    return [p.resolve() for p in sorted(path.iterdir()) if _looks_like_log(p)]


def _list_entries(path: Path, reading: tuple[Path, ...]) -> list[tuple[Path, int]]:
    """(path, line number) of each entry of a list file, resolved against its folder. A list that names itself, or a
    list that led to it, is a loop; a list must be UTF-8 text."""
    if path.resolve() in reading:
        chain = " -> ".join(p.name for p in (*reading, path.resolve()))
        raise UsageError(f"{reading[-1]}: names {path}, a list that leads back to it ({chain}): a loop of lists")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise UsageError(f"{path}: not a UTF-8 text list of recordings (byte {exc.start} is 0x{exc.object[exc.start]:02x})") from None
    if "\0" in text:
        raise UsageError(f"{path}: not a text list of recordings (it holds NUL bytes)")
    entries = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            entries.append((Path(line) if Path(line).is_absolute() else path.parent / line, number))
    return entries


def _holds_logs(path: Path) -> bool:
    return path.is_dir() and any(_looks_like_log(p) for p in path.iterdir())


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


def log_identity(log: Path) -> dict:
    """What makes a log the same recording on a rerun: its path, and the size and modification time of each of its
    files (every file in a folder), hashed. Reading the bytes would cost as much as the run on a large bag."""
    files = [log] if log.is_file() else sorted(p for p in log.rglob("*") if p.is_file())
    digest = hashlib.sha256()
    for f in files:
        stat = f.stat()
        digest.update(f"{f.relative_to(log) if f != log else f.name}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    return {"path": str(log), "files": len(files), "sha256": digest.hexdigest()}


def result_fingerprint(packed: dict[str, bytes], log: Path, options: FleetOptions, checkpoint_sha256: str | None, model: str) -> dict:
    """Everything that made a log's result: a stored result is reused only where all of it is the same."""
    deployment = json.loads(json.dumps(asdict(options.deployment), default=str))
    return {
        "snowlo": snowlo.__version__,
        "model_sha256": hashlib.sha256(packed[MANIFEST_NAME]).hexdigest(),  # the manifest holds every graph's sha256
        "log": log_identity(log),
        "options": {"deployment": deployment},  # threads and the overlap change no pose (pipeline.prepared_frames)
        "parity": {"checkpoint_sha256": checkpoint_sha256, "frames": options.parity_frames} if checkpoint_sha256 and model == "new" else None,
    }


_WHAT_DIFFERS = {"model_sha256": "another model", "log": "another recording, or this one changed", "options": "other options",
                 "parity": "another --parity checkpoint or frame count", "snowlo": "another snowlo version"}  # fmt: skip


def stored_result(path: Path, fingerprint: dict) -> tuple[LogResult | None, str | None]:
    """(the stored result, None) where ``path`` holds one that ``fingerprint`` made; (None, why it is run again)
    where it holds another or a damaged one; (None, None) where there is none."""
    if not path.is_file():
        return None, None
    try:
        stored = json.loads(path.read_text(encoding="utf-8"))
        made_by, result = stored["fingerprint"], LogResult(**stored["result"])
        if result.status != "done":
            raise ValueError(f"status {result.status!r}")
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:  # truncated, edited, another format
        return None, f"{path}: a damaged result ({type(exc).__name__}); run again"
    if not isinstance(made_by, dict) or set(made_by) != set(fingerprint):
        return None, f"{path}: made by another fleet's format; run again"
    # a result with parity checked serves a fleet that asks for none; every other part must be the same
    differ = [why for key, why in _WHAT_DIFFERS.items() if made_by[key] != fingerprint[key] and not (key == "parity" and fingerprint[key] is None)]
    if differ:
        return None, f"{path}: made by {', '.join(differ)}; run again"
    return LogResult(**{**asdict(result), "reused": True}), None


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
            try:  # the checkpoint was checked against the manifest before any log ran: what fails here is the log's
                result.parity = check_parity(checkpoint, model_dir, frames=options.parity_frames, threads=options.threads, data=log).ok
            except SnowloError as exc:
                result.parity, result.error = False, f"parity: {str(exc).replace(str(checkpoint), 'the --parity checkpoint')}"
        return asdict(result)


@dataclass
class FleetRun:
    results: list[LogResult] = field(default_factory=list)
    wall_s: float = 0.0
    interrupted: bool = False
    notes: list[str] = field(default_factory=list)  # stored results not reused, and why

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.results if r.status == "done")

    @property
    def frames_run(self) -> int:
        """The frames run by this invocation (not reused from an earlier one): what its throughput is of."""
        return sum(r.frames for r in self.results if r.status == "done" and not r.reused)


CONNECT_TIMEOUT_S = 5.0  # a cluster's address that does not answer within this is refused (Ray itself retries without end)


def check_before_work(model_dir: Path, options: FleetOptions) -> None:
    """What can be checked before any log runs: the parity checkpoint against the model directory's manifest, the
    task size against this machine's CPUs (a local Ray), the cluster's address."""
    if options.parity_checkpoint is not None:
        from ..export.parity import checkpoint_for

        checkpoint_for(options.parity_checkpoint, model_dir)
    if options.address is None:
        cpus = options.cpus or os.cpu_count() or 1
        if options.threads > cpus:
            raise UsageError(f"--threads {options.threads}: a log's task needs that many CPUs, and the local Ray has {cpus} (--cpus); no task could start")
    else:
        reachable(options.address)


def reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse, in one line, an address where nothing answers within ``timeout_s``, and the ray:// form where Ray's
    client is not installed. ``auto`` (the cluster Ray finds on this machine) is left to Ray."""
    if address == "auto":
        return
    client = address.startswith("ray://")
    if client and importlib.util.find_spec("grpc") is None:
        raise UsageError(f"--address {address}: the ray:// form needs Ray's client: pip install 'ray[client]' (or give the head's host:port)")
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        host, port = address.removeprefix("ray://"), "10001" if client else "6379"
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        why = "no answer" if isinstance(exc, TimeoutError) else (exc.strerror or type(exc).__name__)
        raise UsageError(f"--address {address}: nothing answers at {host}:{port} within {timeout_s:g} s ({why}); is the Ray head running?") from None


def _check_cluster_cpus(ray, threads: int) -> None:
    """Refuse a task size no alive node of the cluster has (Ray would queue it forever)."""
    largest = max((n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n.get("Alive")), default=0.0)
    if threads > largest:
        raise UsageError(f"--threads {threads}: a log's task needs that many CPUs, and the largest node of the cluster has {largest:g}; no task could start")


def run_fleet(
    model_dir: Path, logs: list[Path], out: Path, options: FleetOptions, compare: Path | None = None, on_result: Callable[[LogResult], None] | None = None
) -> FleetRun:
    """Every log with ``model_dir`` (and ``compare``) on Ray; results already in ``out`` that the same model, options
    and log made are kept, not run again (``stored_result``)."""
    import ray

    check_before_work(model_dir, options)
    out.mkdir(parents=True, exist_ok=True)
    models = {"new": packed_model(model_dir), **({"old": packed_model(compare)} if compare is not None else {})}
    checkpoint = Path(options.parity_checkpoint).read_bytes() if options.parity_checkpoint is not None else None
    checkpoint_sha = hashlib.sha256(checkpoint).hexdigest() if checkpoint is not None else None
    keys, fleet, started = log_keys(logs), FleetRun(), time.perf_counter()
    todo, fingerprints = [], {}
    for log in logs:
        for model in models:
            fingerprints[log, model] = result_fingerprint(models[model], log, options, checkpoint_sha, model)
            stored, why = stored_result(out / keys[log] / f"{model}.json", fingerprints[log, model])
            if why:
                fleet.notes.append(why)
            if stored is not None:  # finished by an earlier run of the same fleet
                fleet.results.append(stored)
                if on_result:
                    on_result(stored)
            else:
                todo.append((log, model))
    if todo:
        _run_on_ray(ray, models, todo, keys, fingerprints, out, options, checkpoint, fleet, on_result)
    fleet.wall_s = time.perf_counter() - started
    return fleet


def _run_on_ray(ray, models, todo, keys, fingerprints, out: Path, options: FleetOptions, checkpoint, fleet: FleetRun, on_result) -> None:
    owned = not ray.is_initialized()
    if owned:
        ray.init(address=options.address, num_cpus=options.cpus if options.address is None else None, include_dashboard=False, log_to_driver=False)
    try:
        _check_cluster_cpus(ray, options.threads)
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
                if result.status == "done":  # with what made it: a later fleet reuses it only where that is the same
                    record = {"fingerprint": fingerprints[log, model], "result": asdict(result)}
                    atomic_write_text(out / keys[log] / f"{model}.json", json_text(record), overwrite=True)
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


@dataclass(frozen=True)
class Verdict:
    code: int  # 0 every log ran and parity held, 1 parity failed or a regression, 2 a log could not be run
    reasons: list[str]


def verdict(fleet: FleetRun, max_regression: float, platform: str = "car") -> Verdict:
    """The fleet's exit code: 2 where a log failed (its input unusable), else 1 where parity failed on a log, the motion
    guard replaced most of a log's steps (``platform`` the wrong one?) or the new model's t_rel is worse than the old
    one's by more than ``max_regression`` percentage points, else 0."""
    reasons = [f"{r.key} ({r.model}): {r.error}" for r in fleet.results if r.status == "failed"]
    if reasons:
        return Verdict(2, reasons)
    reasons = [f"{r.key}: parity failed" + (f" ({r.error})" if r.error else "") for r in fleet.results if r.parity is False]
    reasons += [f"{r.key} ({r.model}): {why}" for r in fleet.results if r.status == "done" and (why := mostly_replaced(r.replaced, r.frames - 1, platform))]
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


__all__ = [
    "FleetOptions", "FleetRun", "LogResult", "Verdict", "check_before_work", "discover_logs", "plot_t_rel", "rollup", "run_fleet", "stored_result",
    "verdict",
]  # fmt: skip
