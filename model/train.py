"""Unsupervised training with the point-to-plane loss (paper III-D, IV-B; DESIGN sections 3, 4).

Pairs of consecutive frames (plus frame skips as augmentation) from KITTI-layout folders; host
indices are computed in data-loader workers by the same runtime geometry the deployment uses.
Adam (lr 1e-3, betas (0.9, 0.99), weight decay 1e-5) with a step decay every 20 epochs.
A checkpoint is written atomically after every epoch; ``resume`` continues exactly: the shuffling
of epoch e depends only on (seed, e), and the model, optimiser and scheduler states are restored.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from ..runtime.config import ModelConfig, config_from_dict
from ..runtime.dataset import ScanSequence, open_sequence
from ..runtime.errors import MissingFileError, UsageError
from ..runtime.files import OutputExistsError, atomic_write_text
from ..runtime.geometry import Frame
from ..runtime.ground import align_to_ground
from ..runtime.io import read_scan
from ..runtime.metrics import evaluate_trajectory
from ..runtime.poses import compose_steps
from ..runtime.preprocess import PreprocessConfig, frame_from_scan
from .checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from .inputs import FrameInputs
from .loss import point_to_plane_loss
from .network import SnowLO


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 40
    batch_size: int = 2
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.99)
    weight_decay: float = 1e-5
    lr_step_epochs: int = 20  # paper: step decay every 20 epochs
    lr_gamma: float = 0.5  # paper silent on the factor
    frame_skips: tuple[int, ...] = (1, 2)  # pair (t + s, t) for each s: skips augment motion size
    pairs_per_epoch: int | None = None  # a random subset per epoch (None: all pairs)
    seed: int = 0
    workers: int = 1
    grad_clip: float = 10.0  # max gradient norm: the SVD solve can give rare gradient spikes

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        return config_from_dict(cls, data)


class PairDataset(Dataset):
    """(source = newer frame t + s, target = older frame t) pairs from one or more sequences."""

    def __init__(
        self, sequences: Sequence[ScanSequence], model_config: ModelConfig, skips: Sequence[int] = (1,), preprocess_config: PreprocessConfig | None = None
    ):
        self.sequences = list(sequences)
        self.cfg = model_config
        self.pre = preprocess_config or PreprocessConfig.for_model(model_config)
        self.pairs = [(q, t + s, t) for q, seq in enumerate(self.sequences) for s in skips for t in range(len(seq.scans) - s)]
        if not self.pairs:
            raise UsageError("no frame pairs: every sequence needs at least 2 scans")

    def __len__(self) -> int:
        return len(self.pairs)

    def frame(self, seq: int, index: int) -> Frame:
        return frame_from_scan(read_scan(self.sequences[seq].scans[index]), self.cfg, self.pre)

    def __getitem__(self, i: int) -> tuple[Frame, Frame]:
        seq, src, tgt = self.pairs[i]
        return self.frame(seq, src), self.frame(seq, tgt)


def collate(batch: list[tuple[Frame, Frame]]) -> tuple[FrameInputs, FrameInputs]:
    return FrameInputs.from_frames([b[0] for b in batch]), FrameInputs.from_frames([b[1] for b in batch])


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
    step_losses: list[float] = field(default_factory=list)


@dataclass
class RunState:
    """What a run carries from epoch to epoch: the model, its optimiser and schedule, the epochs so far."""

    model: SnowLO
    config: TrainConfig
    optimiser: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.StepLR
    history: list[EpochLog]


def train(
    data: Sequence[str | Path],
    out_dir: str | Path,
    model_config: ModelConfig | None = None,
    train_config: TrainConfig | None = None,
    val_data: str | Path | None = None,
    resume: bool = False,
    epochs: int | None = None,
    init: str | Path | None = None,
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[EpochLog], None] | None = None,
) -> list[EpochLog]:
    """Train (or resume) into ``out_dir``: last.pt (every epoch), epoch_NNN.pt, train_log.csv.

    ``resume`` continues from ``out_dir/last.pt`` with the stored training config; ``epochs``
    (also when not resuming) sets the total number of epochs, e.g. to extend a finished run.
    ``init`` starts a new run from a checkpoint's weights and config (fine-tuning).
    """
    out_dir = Path(out_dir)
    sequences = [open_sequence(p) for p in data]
    val_seq = open_sequence(val_data) if val_data else None
    if resume:
        run = resume_run(out_dir / "last.pt", model_config, train_config, epochs)
    else:
        run = start_run(out_dir / "last.pt", model_config, train_config, epochs, init)
    loader = pair_loader(PairDataset(sequences, run.model.config, run.config.frame_skips), run.config)
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    for epoch in range(len(run.history), run.config.epochs):
        try:
            log = train_epoch(run, loader, epoch, on_step)
        except (ValueError, OSError) as exc:  # a bad scan: no empty run folder is left behind
            if created and not any(out_dir.iterdir()):
                out_dir.rmdir()
            raise _from_worker(exc) from None
        if val_seq is not None:
            network, aligned = validate(run.model, val_seq)
            log.val_t_rel, log.val_r_rel, log.val_ate = network
            log.val_aligned_t_rel, log.val_aligned_r_rel, log.val_aligned_ate = aligned
            run.model.train()
        run.history.append(log)
        save_epoch(run, out_dir, epoch, data, init)
        if on_epoch:
            on_epoch(log)
    return run.history


def _from_worker(exc: Exception) -> Exception:
    """The scan's own error, without the DataLoader worker's traceback that torch wraps it in
    ("Caught ScanError in DataLoader worker process 0. Original Traceback ...: <message>")."""
    text = str(exc).strip()
    if text.startswith("Caught ") and "Original Traceback" in text:
        last = text.splitlines()[-1]
        return type(exc)(last.split(": ", 1)[1] if ": " in last else last)
    return exc


def _optimiser(model: SnowLO, cfg: TrainConfig) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.StepLR]:
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    return optimiser, torch.optim.lr_scheduler.StepLR(optimiser, cfg.lr_step_epochs, cfg.lr_gamma)


def start_run(last: Path, model_config: ModelConfig | None, train_config: TrainConfig | None, epochs: int | None, init) -> RunState:
    """A new run: a fresh model (or ``init``'s weights and config), seeded by the training config."""
    if last.exists():
        raise OutputExistsError(f"{last}: a training run already lives in {last.parent}; pass --resume or choose a new --out")
    train_config = train_config or TrainConfig()
    if epochs is not None:
        train_config = dataclasses.replace(train_config, epochs=epochs)
    torch.manual_seed(train_config.seed)
    if init is not None:
        model = load_checkpoint(init)
        if model_config is not None and model_config != model.config:
            raise UsageError(f"{init}: its model config differs from the one given; fine-tuning keeps the checkpoint's")
    else:
        model = SnowLO(model_config or ModelConfig())
    model.train()
    return RunState(model, train_config, *_optimiser(model, train_config), history=[])


def resume_run(last: Path, model_config: ModelConfig | None, train_config: TrainConfig | None, epochs: int | None) -> RunState:
    """The run stored in ``last``, exactly where it stopped (weights, optimiser, schedule, history)."""
    if not last.is_file():
        raise MissingFileError(f"{last}: nothing to resume (no checkpoint from an earlier run)")
    model = load_checkpoint(last)
    state = read_checkpoint(last)["meta"].get("training")
    if not isinstance(state, dict) or not {"optimiser", "scheduler", "train_config", "history"} <= set(state):
        raise CheckpointError(f"{last}: not a resumable training checkpoint (no optimiser state); start a new run with --init {last}")
    if model_config is not None and model_config != model.config:
        raise UsageError(f"{last}: was trained with a different model config than the one given")
    stored = TrainConfig.from_dict(json.loads(state["train_config"]))
    if train_config is not None and dataclasses.replace(train_config, epochs=stored.epochs) != stored:
        raise UsageError(f"{last}: was trained with a different training config; resume it with its own (only --epochs may change)")
    if epochs is not None:
        stored = dataclasses.replace(stored, epochs=epochs)
    model.train()
    optimiser, scheduler = _optimiser(model, stored)
    optimiser.load_state_dict(state["optimiser"])
    scheduler.load_state_dict(state["scheduler"])
    return RunState(model, stored, optimiser, scheduler, [EpochLog(**row) for row in json.loads(state["history"])])


class EpochOrder(torch.utils.data.Sampler):
    """Each epoch's pairs: a permutation (and subset) seeded by (seed, epoch); ``epoch`` is set per pass."""

    def __init__(self, pairs: int, cfg: TrainConfig):
        self.pairs, self.cfg, self.epoch = pairs, cfg, 0

    def order(self) -> list[int]:
        order = np.random.default_rng([self.cfg.seed, self.epoch]).permutation(self.pairs)
        return order[: self.cfg.pairs_per_epoch].tolist() if self.cfg.pairs_per_epoch else order.tolist()

    def __iter__(self):
        return iter(self.order())

    def __len__(self) -> int:
        return min(self.pairs, self.cfg.pairs_per_epoch or self.pairs)


def pair_loader(dataset: PairDataset, cfg: TrainConfig) -> DataLoader:
    """One loader for the whole run. Its workers are started once, from a fresh forkserver process:
    workers forked from the training process itself deadlock in OpenMP (pykdtree's kd-tree, used by
    validation in the parent) on their first parallel query."""
    workers = cfg.workers > 0
    return DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        sampler=EpochOrder(len(dataset), cfg),
        num_workers=cfg.workers,
        collate_fn=collate,
        persistent_workers=workers,
        multiprocessing_context="forkserver" if workers else None,
    )


def train_epoch(run: RunState, loader: DataLoader, epoch: int, on_step: Callable[[int, int, float], None] | None) -> EpochLog:
    """One pass over this epoch's pairs (an order, and a subset, seeded by (seed, epoch))."""
    cfg, model = run.config, run.model
    t0 = time.perf_counter()
    loader.sampler.epoch = epoch
    torch.manual_seed(cfg.seed * 1000 + epoch)
    losses = []
    for step, (source, target) in enumerate(loader):
        run.optimiser.zero_grad(set_to_none=True)
        out = model(source, target)
        loss = point_to_plane_loss(out.level_poses, source.xyz, target.xyz, target.normals, model.neighbour_search)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        run.optimiser.step()
        losses.append(loss.item())
        if on_step:
            on_step(step + 1, len(loader), losses[-1])
    lr = run.optimiser.param_groups[0]["lr"]
    run.scheduler.step()
    return EpochLog(epoch + 1, float(np.mean(losses)), lr, time.perf_counter() - t0, step_losses=losses)


def save_epoch(run: RunState, out_dir: Path, epoch: int, data, init) -> None:
    """epoch_NNN.pt and last.pt (atomic, with everything resume needs) and the CSV log."""
    meta = {
        "training": {
            "optimiser": run.optimiser.state_dict(),
            "scheduler": run.scheduler.state_dict(),
            "train_config": json.dumps(dataclasses.asdict(run.config)),
            "history": json.dumps([dataclasses.asdict(h) for h in run.history]),
            "data": json.dumps([str(p) for p in data]),
            "init": str(init) if init is not None else "",
        }
    }
    save_checkpoint(run.model, out_dir / f"epoch_{epoch + 1:03d}.pt", extra_meta=meta)
    save_checkpoint(run.model, out_dir / "last.pt", extra_meta=meta)
    _write_log(out_dir / "train_log.csv", run.history)


@torch.no_grad()
def validate(model: SnowLO, sequence: ScanSequence, max_frames: int | None = None) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(t_rel %, r_rel deg/100 m, ATE m) of the torch model over a sequence with ground truth: the
    network's poses, and the same with the runtime's ground alignment of z, roll and pitch."""
    if sequence.gt_poses is None:
        raise UsageError(f"{sequence.folder}: validation needs ground truth (poses.txt)")
    model.eval()
    data = PairDataset([sequence], model.config)
    n = len(sequence.scans) if max_frames is None else min(max_frames, len(sequence.scans))
    frames = [data.frame(0, i) for i in range(n)]
    steps = []
    for older, newer in zip(frames, frames[1:]):
        steps.append(model(FrameInputs.from_frames([newer]), FrameInputs.from_frames([older])).pose[0].numpy())
    aligned = [align_to_ground(step, newer.ground_plane, older.ground_plane)[0] for step, older, newer in zip(steps, frames, frames[1:])]
    gt = sequence.gt_poses[:n]

    def errors(chosen: list[np.ndarray]) -> tuple[float, float, float]:
        m = evaluate_trajectory(gt, sequence.to_gt_frame(compose_steps(chosen)))
        return m.t_rel_percent, m.r_rel_deg_per_100m, m.ate_m

    return errors(steps), errors(aligned)


def _write_log(path: Path, history: list[EpochLog]) -> None:
    buf = StringIO()
    w = csv.writer(buf)
    val = ("val_t_rel", "val_r_rel", "val_ate", "val_aligned_t_rel", "val_aligned_r_rel", "val_aligned_ate")
    units = ("_percent", "_deg_per_100m", "_m") * 2
    w.writerow(["epoch", "train_loss", "lr", "seconds", *(v + u for v, u in zip(val, units))])
    for h in history:
        w.writerow([h.epoch, f"{h.train_loss:.6f}", f"{h.lr:.3g}", f"{h.seconds:.1f}", *(f"{getattr(h, v):.4f}" for v in val)])
    atomic_write_text(path, buf.getvalue(), overwrite=True)


__all__ = ["EpochLog", "PairDataset", "TrainConfig", "train", "validate"]
