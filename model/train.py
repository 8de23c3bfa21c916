"""Training (paper III-D, IV-B; docs/design.md): the point-to-plane loss, plus the supervised pose loss where
weighted, on pairs that start as deployed (model/pairs.py), from any source (folders, KITTI, recordings).

AdamW with a step decay; decoupled weight decay, because Adam's coupled L2 decay drives a weight whose loss
gradient is tiny to denormals (what killed MPWP's attention in the first checkpoint; ``optimiser = "adam"``
keeps it for older runs). A checkpoint is written atomically after every epoch, and ``resume`` continues
exactly: each epoch's order and each pair's start depend only on (seed, epoch), and the model, optimiser and
scheduler states are restored. Under ``torchrun`` the run is data-parallel (model/distributed.py).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from ..runtime.config import ModelConfig, check_ranges, check_types, config_from_dict, read_config_file
from ..runtime.errors import MissingFileError, SnowloError, UsageError
from ..runtime.files import OutputExistsError, atomic_write_text, writable_folder
from ..runtime.ground import align_to_ground
from ..runtime.metrics import evaluate_trajectory
from ..runtime.poses import compose_steps
from ..runtime.sources import ScanSequence, open_sequences
from . import distributed
from .checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from .distributed import Placement
from .inputs import FrameInputs
from .loss import point_to_plane_loss, pose_loss
from .neighbours import HostKnn, TorchKnn
from .network import SnowLO
from .pairs import PairBatch, PairDataset, StartPolicy, collate


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 40
    batch_size: int = 2
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.99)
    weight_decay: float = 1e-5
    optimiser: str = "adamw"  # adamw (decoupled weight decay) | adam (L2 added to the gradient, as the paper's Adam)
    lr_step_epochs: int = 20  # paper: step decay every 20 epochs
    lr_gamma: float = 0.5  # paper silent on the factor
    frame_skips: tuple[int, ...] = (1, 2)  # pair (t + s, t) for each s: skips augment motion size
    # pairs whose ground-truth poses lie farther apart are left out: from the identity start the cost
    # volume cannot reach them, and their unbounded loss diverged a run (docs/accuracy.md); None: keep all.
    # Sequences without poses.txt keep every pair.
    max_pair_motion_m: float | None = 4.0
    pairs_per_epoch: int | None = None  # a random subset per epoch (None: all pairs)
    seed: int = 0
    workers: int | None = None  # data-loader processes per training process; None: from the core count
    grad_clip: float = 10.0  # max gradient norm: the SVD solve can give rare gradient spikes
    # a step whose loss or gradient is not finite is skipped (no update); this many in a row stop the run
    # with TrainingDiverged, the last epoch's checkpoint intact
    max_skipped_steps: int = 10
    # where a pair's estimate starts (model/pairs.py): this share from the previous step at the same skip,
    # perturbed per axis by these standard deviations, the rest from the identity; 0 trains from the identity only
    prior_share: float = 0.75
    prior_noise_m: float = 0.05
    prior_noise_deg: float = 0.5
    # weight of the supervised pose loss (model/loss.pose_loss) on pairs with ground truth; 0: the paper's loss alone
    supervised_weight: float = 0.0

    def __post_init__(self) -> None:
        check_types(self)
        positive = ("epochs", "batch_size", "lr_step_epochs", "frame_skips", "pairs_per_epoch", "max_skipped_steps")
        check_ranges(self, {name: (1, None) for name in positive})
        check_ranges(self, {"lr": (0.0, 10.0), "betas": (0.0, 0.999999), "weight_decay": (0.0, 1.0), "lr_gamma": (1e-6, 1.0), "max_pair_motion_m": (0.0, None)})
        check_ranges(self, {"workers": (0, 64), "grad_clip": (1e-9, None), "prior_share": (0.0, 1.0), "prior_noise_m": (0.0, 10.0)})
        check_ranges(self, {"prior_noise_deg": (0.0, 90.0), "supervised_weight": (0.0, 1e6), "seed": (0, None)})
        if self.optimiser not in ("adamw", "adam"):
            raise UsageError(f"TrainConfig.optimiser = {self.optimiser!r}: expected 'adamw' or 'adam'")

    def start_policy(self) -> StartPolicy:
        return StartPolicy(self.prior_share, self.prior_noise_m, self.prior_noise_deg, self.max_pair_motion_m)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        return config_from_dict(cls, data)


def training_pairs(sequences: Sequence[ScanSequence], run: RunState, cache_dir: Path | None = None) -> PairDataset:
    cfg = run.config
    pairs = PairDataset(sequences, run.model.config, cfg.frame_skips, starts=cfg.start_policy(), seed=cfg.seed, cache_dir=cache_dir)
    if pairs.left_out and run.place.is_main:
        total = pairs.left_out + len(pairs)
        warnings.warn(
            f"{pairs.left_out} of {total} pairs left out: their scans are over max_pair_motion_m = {cfg.max_pair_motion_m} m apart, "
            "with no prior to start from",
            stacklevel=2,
        )
    return pairs


@dataclass
class EpochLog:
    epoch: int
    train_loss: float
    lr: float
    seconds: float
    val_t_rel: float = float("nan")
    val_r_rel: float = float("nan")
    val_ate: float = float("nan")
    # the same with the runtime's ground alignment (runtime/ground.py), as deployed
    val_aligned_t_rel: float = float("nan")
    val_aligned_r_rel: float = float("nan")
    val_aligned_ate: float = float("nan")
    # from the constant-velocity prior (each step from the one before), as deployed without the refinement
    val_prior_t_rel: float = float("nan")
    val_prior_r_rel: float = float("nan")
    val_prior_ate: float = float("nan")
    # over every validation sequence (real scans without ground truth too): the unsupervised loss at l0 of the
    # steps from the prior, and their mean translation error against the sequences' (estimated) poses
    val_loss: float = float("nan")
    val_step_m: float = float("nan")
    step_losses: list[float] = field(default_factory=list)
    skipped_steps: int = 0  # steps with a non-finite loss or gradient, left without an update


@dataclass
class RunState:
    """What a run carries from epoch to epoch: the model, its optimiser and schedule, the epochs so
    far, and where it runs (``network`` is the model, or DDP around it, for the forward)."""

    model: SnowLO
    config: TrainConfig
    optimiser: torch.optim.Optimizer | None
    scheduler: torch.optim.lr_scheduler.StepLR | None
    history: list[EpochLog]
    place: Placement = distributed.CPU
    network: torch.nn.Module | None = None
    scaler: torch.amp.GradScaler | None = None


def config_tables(path: str | Path) -> tuple[ModelConfig | None, TrainConfig | None]:
    """The 'model' and 'train' tables of a JSON / TOML config file (``--config``); a table left out is None."""
    tables = read_config_file(path)
    model = ModelConfig.from_dict(tables["model"]) if "model" in tables else None
    return model, TrainConfig.from_dict(tables.get("train", {}))


def train(
    data: Sequence[str | Path],
    out_dir: str | Path,
    model_config: ModelConfig | None = None,
    train_config: TrainConfig | None = None,
    val_data: str | Path | Sequence[str | Path] | None = None,
    resume: bool = False,
    epochs: int | None = None,
    init: str | Path | None = None,
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[EpochLog], None] | None = None,
    topic: str | None = None,
    device: str = "auto",
    amp: str = "off",
    cache_dir: str | Path | None = None,
    epoch_dir: str | Path | None = None,
) -> list[EpochLog]:
    """Train (or resume) into ``out_dir``: last.pt (every epoch), train_log.csv, and epoch_NNN.pt (into
    ``epoch_dir``, default ``out_dir``: a run kept in a tracked folder keeps only last.pt and the log there).

    ``resume`` continues from ``out_dir/last.pt`` with the stored training config; ``epochs``
    (also when not resuming) sets the total number of epochs, e.g. to extend a finished run.
    ``init`` starts a new run from a checkpoint's weights and config (fine-tuning). ``topic``: the
    PointCloud2 topic of the recordings among ``data`` (needed only where one has several).
    ``device``: auto | cpu | cuda | cuda:N; ``amp``: off | bf16 | fp16 (autocast of the networks).
    Started by torchrun, every process calls this; rank 0 writes and validates.
    """
    out_dir = Path(out_dir)
    for folder in (out_dir, epoch_dir):
        if folder is not None:
            writable_folder(folder, "--out" if folder is out_dir else "--epoch-dir")  # before any work: no epoch is lost to it
    place = distributed.start(device, amp)
    try:
        sequences = open_sequences(data, topic)
        val_paths = [val_data] if isinstance(val_data, (str, Path)) else list(val_data or [])
        val_seqs = open_sequences(val_paths, topic)
        for path, seq in zip(val_paths, val_seqs):  # before the first epoch, not after it
            if len(seq) < 2:
                raise UsageError(f"--val {path}: {len(seq)} scan{'s' * (len(seq) != 1)}; a validation sequence needs at least 2 (one pair)")
        if resume:
            run = resume_run(out_dir / "last.pt", model_config, train_config, epochs, place)
        else:
            run = start_run(out_dir / "last.pt", model_config, train_config, epochs, init, place)
        loader = pair_loader(training_pairs(sequences, run, Path(cache_dir) if cache_dir else None), run.config, place)
        created = not out_dir.exists()
        if place.is_main:
            out_dir.mkdir(parents=True, exist_ok=True)
        for epoch in range(len(run.history), run.config.epochs):
            try:
                log = train_epoch(run, loader, epoch, on_step if place.is_main else None)
            except (ValueError, OSError) as exc:  # a bad scan: no empty run folder is left behind
                if place.is_main and created and not any(out_dir.iterdir()):
                    out_dir.rmdir()
                raise _from_worker(exc) from None
            if place.is_main:
                if val_seqs:
                    record_validation(log, [validate(run.model, seq, cache_dir=Path(cache_dir) if cache_dir else None) for seq in val_seqs])
                    run.model.train()
            run.history.append(log)
            if place.is_main:
                save_epoch(run, out_dir, epoch, data, init, Path(epoch_dir) if epoch_dir else out_dir)
                if on_epoch:
                    on_epoch(log)
            place.barrier()  # the others wait while rank 0 validates and writes
        return run.history
    finally:
        distributed.stop(place)


def measure_throughput(
    data: Sequence[str | Path],
    steps: int,
    model_config: ModelConfig | None = None,
    train_config: TrainConfig | None = None,
    topic: str | None = None,
    device: str = "auto",
    amp: str = "off",
) -> dict:
    """Training pairs per second over ``steps`` optimisation steps after one warm-up step (all
    processes together under torchrun), and the share of that time spent waiting for data. Writes nothing."""
    place = distributed.start(device, amp)
    try:
        run = start_run(None, model_config, train_config, None, None, place)
        loader = pair_loader(training_pairs(open_sequences(data, topic), run), run.config, place)
        timing = {"wait": 0.0, "steps": 0}
        batches = iter(loader)
        for step in range(steps + 1):
            t0 = time.perf_counter()
            try:
                batch = next(batches)
            except StopIteration:
                loader.sampler.epoch += 1
                batches = iter(loader)
                batch = next(batches)
            waited = time.perf_counter() - t0
            if step == 1:  # the clock starts after the warm-up step
                started = time.perf_counter()
            if step >= 1:
                timing["wait"] += waited
            _optimisation_step(run, batch)
        _synchronise(place)
        seconds = time.perf_counter() - started
        pairs = steps * run.config.batch_size * place.world
        return {
            "device": str(place.device),
            "processes": place.world,
            "amp": amp,
            "batch_size_per_process": run.config.batch_size,
            "workers_per_process": loader.num_workers,
            "steps": steps,
            "seconds": seconds,
            "pairs_per_second": pairs / seconds,
            "data_wait_share": place.mean(timing["wait"]) / seconds,
        }
    finally:
        distributed.stop(place)


def _synchronise(place: Placement) -> None:
    if place.device.type == "cuda":
        torch.cuda.synchronize(place.device)
    place.barrier()


def _from_worker(exc: Exception) -> Exception:
    """The scan's own error, without the DataLoader worker's traceback that torch wraps it in
    ("Caught ScanError in DataLoader worker process 0. Original Traceback ...: <message>")."""
    text = str(exc).strip()
    if text.startswith("Caught ") and "Original Traceback" in text:
        last = text.splitlines()[-1]
        return type(exc)(last.split(": ", 1)[1] if ": " in last else last)
    return exc


def _optimiser(model: SnowLO, cfg: TrainConfig) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.StepLR]:
    kinds = {"adamw": torch.optim.AdamW, "adam": torch.optim.Adam}
    if cfg.optimiser not in kinds:
        raise UsageError(f"optimiser {cfg.optimiser!r}: expected adamw or adam")
    optimiser = kinds[cfg.optimiser](model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    return optimiser, torch.optim.lr_scheduler.StepLR(optimiser, cfg.lr_step_epochs, cfg.lr_gamma)


def start_run(
    last: Path | None, model_config: ModelConfig | None, train_config: TrainConfig | None, epochs: int | None, init, place: Placement = distributed.CPU
) -> RunState:
    """A new run: a fresh model (or ``init``'s weights and config), seeded by the training config."""
    if last is not None and last.exists():
        raise OutputExistsError(f"{last}: a training run already lives in {last.parent}; pass --resume or choose a new --out")
    train_config = train_config or TrainConfig()
    if epochs is not None:
        train_config = dataclasses.replace(train_config, epochs=epochs)
    torch.manual_seed(train_config.seed)
    if init is not None:
        model = load_checkpoint(init)
        if model_config is not None and model_config != model.config:
            # no weight depends on the point counts, so a run may fine-tune at another N0 (4096 -> 8192)
            if dataclasses.replace(model_config, points_per_level=model.config.points_per_level) != model.config:
                raise UsageError(f"{init}: its model config differs from the one given; fine-tuning keeps the checkpoint's but for points_per_level")
            model.config = model_config
    else:
        model = SnowLO(model_config or ModelConfig())
    return _placed(RunState(model, train_config, None, None, history=[]), place)


def resume_run(
    last: Path, model_config: ModelConfig | None, train_config: TrainConfig | None, epochs: int | None, place: Placement = distributed.CPU
) -> RunState:
    """The run stored in ``last``, exactly where it stopped (weights, optimiser, schedule, history)."""
    if not last.is_file():
        raise MissingFileError(f"{last}: nothing to resume (no checkpoint from an earlier run)")
    model = load_checkpoint(last)
    state = read_checkpoint(last)["meta"].get("training")
    if not isinstance(state, dict) or not {"optimiser", "scheduler", "train_config", "history"} <= set(state):
        raise CheckpointError(f"{last}: not a resumable training checkpoint (no optimiser state); start a new run with --init {last}")
    if model_config is not None and model_config != model.config:
        raise UsageError(f"{last}: was trained with a different model config than the one given")
    # runs from before a field existed resume as they ran: Adam before AdamW, every pair before max_pair_motion_m,
    # identity starts before prior_share
    stored = TrainConfig.from_dict({"optimiser": "adam", "max_pair_motion_m": None, "prior_share": 0.0, **json.loads(state["train_config"])})
    if train_config is not None and dataclasses.replace(train_config, epochs=stored.epochs) != stored:
        raise UsageError(f"{last}: was trained with a different training config; resume it with its own (only --epochs may change)")
    if epochs is not None:
        stored = dataclasses.replace(stored, epochs=epochs)
    run = _placed(RunState(model, stored, None, None, [EpochLog(**row) for row in json.loads(state["history"])]), place)
    run.optimiser.load_state_dict(state["optimiser"])  # its tensors follow the parameters to the device
    run.scheduler.load_state_dict(state["scheduler"])
    return run


def _placed(run: RunState, place: Placement) -> RunState:
    """The model on the device (in train mode, autocast set), the optimiser on its parameters, DDP around it."""
    run.model.to(place.device).train()
    run.model.autocast_dtype = place.amp
    # the warp-dependent kNN (cost volumes, loss): brute force on a GPU, the runtime's kd-tree on a CPU, where
    # cdist + topk over 8192 x 8192 were three quarters of a step (10.9 s a batch of 2; model/neighbours.py)
    run.model.neighbour_search = HostKnn() if place.device.type == "cpu" else TorchKnn()
    run.optimiser, run.scheduler = _optimiser(run.model, run.config)
    run.place, run.network = place, place.wrap(run.model)
    run.scaler = torch.amp.GradScaler(place.device.type, enabled=place.amp == torch.float16)
    return run


class EpochOrder(torch.utils.data.Sampler):
    """Each epoch's pairs: a permutation (and subset) seeded by (seed, epoch); ``epoch`` is set per
    pass. Of ``world`` processes, rank r takes every world-th pair from the r-th: one process with
    batch K x b sees, step for step, the union of what K processes with batch b see."""

    def __init__(self, pairs: int, cfg: TrainConfig, rank: int = 0, world: int = 1):
        self.pairs, self.cfg, self.epoch, self.rank, self.world = pairs, cfg, 0, rank, world

    def order(self) -> list[int]:
        order = np.random.default_rng([self.cfg.seed, self.epoch]).permutation(self.pairs)
        order = order[: self.cfg.pairs_per_epoch] if self.cfg.pairs_per_epoch else order
        return order[: len(order) // self.world * self.world][self.rank :: self.world].tolist()  # equal shards: DDP steps in lockstep

    def __iter__(self):
        return iter([(self.epoch, i) for i in self.order()])  # the epoch seeds each pair's start (PairDataset)

    def __len__(self) -> int:
        return min(self.pairs, self.cfg.pairs_per_epoch or self.pairs) // self.world


def default_workers(world: int = 1) -> int:
    """Data-loader processes per training process: the cores left after the training processes, at most 8 each."""
    return max(1, min(8, (os.cpu_count() or 2) // world - 1))


def pair_loader(dataset: PairDataset, cfg: TrainConfig, place: Placement = distributed.CPU) -> DataLoader:
    """One loader for the whole run. Its workers are started once, from a fresh forkserver process:
    workers forked from the training process itself deadlock in OpenMP (pykdtree's kd-tree, used by
    validation in the parent) on their first parallel query. On CUDA batches come in pinned memory."""
    workers = default_workers(place.world) if cfg.workers is None else cfg.workers
    return DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        sampler=EpochOrder(len(dataset), cfg, place.rank, place.world),
        num_workers=workers,
        collate_fn=collate,
        pin_memory=place.device.type == "cuda",
        persistent_workers=workers > 0,
        multiprocessing_context="forkserver" if workers > 0 else None,
    )


def train_epoch(run: RunState, loader: DataLoader, epoch: int, on_step: Callable[[int, int, float], None] | None) -> EpochLog:
    """One pass over this epoch's pairs (an order, and a subset, seeded by (seed, epoch))."""
    cfg = run.config
    t0 = time.perf_counter()
    loader.sampler.epoch = epoch
    torch.manual_seed(cfg.seed * 1000 + epoch)
    losses, in_a_row = [], 0
    for step, batch in enumerate(loader):
        losses.append(_optimisation_step(run, batch))
        in_a_row = 0 if np.isfinite(losses[-1]) else in_a_row + 1
        if in_a_row >= cfg.max_skipped_steps:
            raise TrainingDiverged(
                f"epoch {epoch + 1}, step {step + 1}: {in_a_row} steps in a row gave a non-finite loss or gradient and were skipped; "
                f"the run has diverged (losses before: {', '.join(f'{v:.4g}' for v in losses[-in_a_row - 3 : -in_a_row])}). "
                "The last epoch's checkpoint is intact: start again from it with a lower lr (--init), or change the data"
            )
        if on_step:
            on_step(step + 1, len(loader), losses[-1])
    lr = run.optimiser.param_groups[0]["lr"]
    run.scheduler.step()
    finite = [v for v in losses if np.isfinite(v)]
    mean = float(np.mean(finite)) if finite else float("nan")
    return EpochLog(epoch + 1, mean, lr, time.perf_counter() - t0, step_losses=losses, skipped_steps=len(losses) - len(finite))


def _optimisation_step(run: RunState, batch: PairBatch) -> float:
    """Forward from each pair's start (through DDP when distributed), the point-to-plane loss (plus the
    supervised pose loss where weighted), backward, clip, step; the loss."""
    device, model = run.place.device, run.model
    batch = batch.to(device, non_blocking=True)
    source, target = batch.source, batch.target
    run.optimiser.zero_grad(set_to_none=True)
    try:
        out = run.network(source, target, batch.initial)
    except torch.linalg.LinAlgError:  # the solve's SVD on non-finite input: a diverged forward
        if run.place.world > 1:  # the other processes wait in the backward's all-reduce: stop them all
            raise TrainingDiverged("a forward gave a non-finite solve (the run has diverged); under torchrun no step can be skipped alone") from None
        return float("nan")
    loss = point_to_plane_loss(out.level_poses, source.xyz, target.xyz, target.normals, model.neighbour_search)
    if run.config.supervised_weight:
        loss = loss + run.config.supervised_weight * pose_loss(out.level_poses, batch.truth, source.xyz)
    run.scaler.scale(loss).backward()
    run.scaler.unscale_(run.optimiser)
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), run.config.grad_clip)  # after the all-reduce: alike in every process
    if not (torch.isfinite(norm) and torch.isfinite(loss.detach())) and not run.scaler.is_enabled():
        return float("nan")  # no update from it (with fp16 the scaler skips such a step itself)
    run.scaler.step(run.optimiser)
    run.scaler.update()
    return run.place.mean(loss.item())  # of all processes' pairs: the loss the equivalent single process sees


def save_epoch(run: RunState, out_dir: Path, epoch: int, data, init, epoch_dir: Path) -> None:
    """epoch_NNN.pt and last.pt (atomic, with everything resume needs) and the CSV log."""
    meta = {
        "training": {
            "optimiser": run.optimiser.state_dict(),
            "scheduler": run.scheduler.state_dict(),
            "train_config": json.dumps(dataclasses.asdict(run.config)),
            "history": json.dumps([dataclasses.asdict(h) for h in run.history]),
            "data": json.dumps([str(p) for p in data]),
            "init": str(init) if init is not None else "",
            "placement": json.dumps({"device": str(run.place.device), "processes": run.place.world, "amp": str(run.place.amp)}),
        }
    }
    epoch_dir.mkdir(parents=True, exist_ok=True)
    save_checkpoint(run.model, epoch_dir / f"epoch_{epoch + 1:03d}.pt", extra_meta=meta)
    save_checkpoint(run.model, out_dir / "last.pt", extra_meta=meta)
    _write_log(out_dir / "train_log.csv", run.history)


@torch.no_grad()
def validate(model: SnowLO, sequence: ScanSequence, max_frames: int | None = None, cache_dir: Path | None = None) -> dict[str, float]:
    """The torch model's network alone over a sequence, as deployed without the refinement:

    - ``loss``: the mean point-to-plane loss at l0 (the paper's, unsupervised) of the steps started from the
      previous step (constant velocity), and ``step_m``: their mean translation error against the sequence's
      poses (ground truth, or estimated_poses.txt), where it has any: both work on real scans without truth;
    - with ground truth, (t_rel %, r_rel deg/100 m, ATE m) of the poses from the identity start (``identity_*``),
      the same with the runtime's ground alignment (``aligned_*``), and from the prior (``prior_*``)."""
    model.eval()
    device = next(model.parameters()).device
    data = PairDataset([sequence], model.config, cache_dir=cache_dir)
    n = len(sequence) if max_frames is None else min(max_frames, len(sequence))
    frames = [data.frame(0, i) for i in range(n)]
    inputs = [FrameInputs.from_frames([f]).to(device) for f in frames]
    identity, prior_steps, losses = [], [], []
    for target, source in zip(inputs, inputs[1:]):
        identity.append(model(source, target).pose[0].cpu().numpy())
        start = torch.from_numpy(prior_steps[-1] if prior_steps else np.eye(4))[None]
        estimate = model(source, target, start)
        prior_steps.append(estimate.pose[0].cpu().numpy())
        losses.append(point_to_plane_loss([estimate.pose], source.xyz, target.xyz, target.normals, model.neighbour_search).item())
    results = {"loss": float(np.mean(losses))}
    poses, is_truth = data.poses[0]
    if poses is not None:
        true_steps = [np.linalg.inv(a) @ b for a, b in zip(poses[: n - 1], poses[1:n])]
        results["step_m"] = float(np.mean([np.linalg.norm((np.linalg.inv(t) @ e)[:3, 3]) for t, e in zip(true_steps, prior_steps)]))
    if is_truth:
        aligned = [align_to_ground(step, newer.ground_plane, older.ground_plane)[0] for step, older, newer in zip(identity, frames, frames[1:])]
        gt = sequence.gt_poses[:n]
        for name, steps in (("identity", identity), ("aligned", aligned), ("prior", prior_steps)):
            m = evaluate_trajectory(gt, sequence.to_gt_frame(compose_steps(steps)))
            results.update({f"{name}_t_rel": m.t_rel_percent, f"{name}_r_rel": m.r_rel_deg_per_100m, f"{name}_ate": m.ate_m})
    return results


def record_validation(log: EpochLog, results: list[dict[str, float]]) -> None:
    """The first sequence with ground truth gives the trajectory figures; loss and step error are means over all."""
    with_truth = [r for r in results if "identity_t_rel" in r]
    if with_truth:
        r = with_truth[0]
        log.val_t_rel, log.val_r_rel, log.val_ate = r["identity_t_rel"], r["identity_r_rel"], r["identity_ate"]
        log.val_aligned_t_rel, log.val_aligned_r_rel, log.val_aligned_ate = r["aligned_t_rel"], r["aligned_r_rel"], r["aligned_ate"]
        log.val_prior_t_rel, log.val_prior_r_rel, log.val_prior_ate = r["prior_t_rel"], r["prior_r_rel"], r["prior_ate"]
    log.val_loss = float(np.mean([r["loss"] for r in results]))
    steps = [r["step_m"] for r in results if "step_m" in r]
    log.val_step_m = float(np.mean(steps)) if steps else float("nan")


class TrainingDiverged(SnowloError, RuntimeError):
    """Steps in a row gave non-finite losses or gradients (TrainConfig.max_skipped_steps)."""


def _write_log(path: Path, history: list[EpochLog]) -> None:
    buf = StringIO()
    w = csv.writer(buf)
    val = tuple(f"val_{kind}{v}" for kind in ("", "aligned_", "prior_") for v in ("t_rel", "r_rel", "ate")) + ("val_loss", "val_step_m")
    units = ("_percent", "_deg_per_100m", "_m") * 3 + ("", "")
    w.writerow(["epoch", "train_loss", "lr", "seconds", *(v + u for v, u in zip(val, units)), "skipped_steps"])
    for h in history:
        w.writerow([h.epoch, f"{h.train_loss:.6f}", f"{h.lr:.3g}", f"{h.seconds:.1f}", *(f"{getattr(h, v):.4f}" for v in val), h.skipped_steps])
    atomic_write_text(path, buf.getvalue(), overwrite=True)


__all__ = ["EpochLog", "PairDataset", "TrainConfig", "TrainingDiverged", "measure_throughput", "train", "validate"]
