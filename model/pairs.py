"""Training pairs: two frames of one sequence, the pose the estimate starts from, and the true step.

A pair is (source = frame t + s, target = frame t) for each frame skip s. As deployed, most pairs start
from a constant-velocity prior: the sequence's previous step at the same skip (t - s -> t), perturbed by
the errors an estimated prior has; the rest start from the identity (a stream's first pair, ``--no-prior``).
The steps come from the ground truth, or for real scans without it from ``estimated_poses.txt`` beside the
scans (written by tools/training_data.py; used for the start only, never as a target).
Frames are prepared by the runtime's own preprocessing and pyramid, optionally cached on disk.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch.utils.data import Dataset

from ..runtime.config import ModelConfig
from ..runtime.errors import UsageError
from ..runtime.geometry import Frame, Pyramid
from ..runtime.poses import read_poses
from ..runtime.preprocess import PreprocessConfig, frame_from_scan
from ..runtime.sources import ScanSequence
from .inputs import FrameInputs

ESTIMATED_POSES = "estimated_poses.txt"  # LiDAR-frame poses of real scans, for the prior start only


@dataclass(frozen=True)
class StartPolicy:
    """How a pair's estimate starts (TrainConfig's prior_* fields)."""

    prior_share: float = 0.75  # pairs started from the perturbed previous step; the rest from the identity
    noise_m: float = 0.05  # std of the prior's translation error, per axis
    noise_deg: float = 0.5  # std of the prior's rotation error, per axis
    max_identity_motion_m: float | None = 4.0  # farther pairs always start from the prior (or are left out)


def lidar_poses(sequence: ScanSequence) -> tuple[np.ndarray | None, bool]:
    """(N, 4, 4) LiDAR-frame poses of the sequence's scans and whether they are ground truth: the ground
    truth where it has one, else ``estimated_poses.txt`` beside the scans, else (None, False)."""
    if sequence.gt_poses is not None:
        tr = sequence.calib_tr if sequence.calib_tr is not None else np.eye(4)
        return np.linalg.inv(tr) @ sequence.gt_poses @ tr, True
    estimated = sequence.folder / ESTIMATED_POSES
    if sequence.folder.is_dir() and estimated.is_file():
        poses = read_poses(estimated)
        if len(poses) != len(sequence):
            raise UsageError(f"{estimated}: {len(poses)} poses for {len(sequence)} scans in {sequence.folder}")
        return poses, False
    return None, False


@dataclass
class TrainingPair:
    source: Frame
    target: Frame
    initial: np.ndarray  # (4, 4) where the estimate starts
    truth: np.ndarray | None  # (4, 4) the true step (source into target), None without ground truth


class PairDataset(Dataset):
    """(source = newer frame t + s, target = older frame t) pairs from one or more sequences.

    Items are looked up by ``(epoch, i)`` (the sampler's keys, so that a pair's start is the same in any
    worker and after a resume) or by ``i`` alone (epoch 0)."""

    def __init__(
        self,
        sequences: Sequence[ScanSequence],
        model_config: ModelConfig,
        skips: Sequence[int] = (1,),
        preprocess_config: PreprocessConfig | None = None,
        starts: StartPolicy = StartPolicy(prior_share=0.0),
        seed: int = 0,
        cache_dir: Path | None = None,
    ):
        self.sequences = list(sequences)
        self.cfg = model_config
        self.pre = preprocess_config or PreprocessConfig.for_model(model_config)
        self.starts, self.seed = starts, seed
        self.cache = FrameCache(cache_dir, model_config, self.pre) if cache_dir is not None else None
        self.poses = [lidar_poses(seq) for seq in self.sequences]
        candidates = [(q, t + s, t) for q, seq in enumerate(self.sequences) for s in skips for t in range(len(seq) - s)]
        self.pairs = [pair for pair in candidates if self.reachable(pair)]
        self.left_out = len(candidates) - len(self.pairs)
        if not self.pairs:
            limit = f" within max_pair_motion_m = {starts.max_identity_motion_m} m of their start" if candidates else ""
            raise UsageError(f"no frame pairs{limit}: every sequence needs at least 2 scans")

    def step(self, seq: int, src: int, tgt: int) -> np.ndarray | None:
        poses = self.poses[seq][0]
        return None if poses is None else np.linalg.inv(poses[tgt]) @ poses[src]

    def has_prior(self, pair: tuple[int, int, int]) -> bool:
        seq, src, tgt = pair
        return self.starts.prior_share > 0 and self.poses[seq][0] is not None and tgt - (src - tgt) >= 0

    def needs_prior(self, pair: tuple[int, int, int]) -> bool:
        """Too far for the cost volume to reach from the identity (max_identity_motion_m)."""
        step, limit = self.step(*pair), self.starts.max_identity_motion_m
        return step is not None and limit is not None and float(np.linalg.norm(step[:3, 3])) > limit

    def reachable(self, pair: tuple[int, int, int]) -> bool:
        return not self.needs_prior(pair) or self.has_prior(pair)

    def initial(self, pair: tuple[int, int, int], rng: np.random.Generator) -> np.ndarray:
        """The identity, or the previous step at the same skip with a random error (StartPolicy)."""
        seq, src, tgt = pair
        if not self.has_prior(pair) or (not self.needs_prior(pair) and rng.random() >= self.starts.prior_share):
            return np.eye(4)
        prior = self.step(seq, tgt, tgt - (src - tgt))
        error = np.eye(4)
        error[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, np.radians(self.starts.noise_deg), 3)).as_matrix()
        error[:3, 3] = rng.normal(0.0, self.starts.noise_m, 3)
        return prior @ error

    def __len__(self) -> int:
        return len(self.pairs)

    def frame(self, seq: int, index: int) -> Frame:
        sequence = self.sequences[seq]
        if self.cache is not None:
            return self.cache.get(sequence, index, lambda: frame_from_scan(sequence.read(index), self.cfg, self.pre))
        return frame_from_scan(sequence.read(index), self.cfg, self.pre)

    def __getitem__(self, key: int | tuple[int, int]) -> TrainingPair:
        epoch, i = key if isinstance(key, tuple) else (0, key)
        pair = self.pairs[i]
        seq, src, tgt = pair
        rng = np.random.default_rng([self.seed, epoch, i])
        truth = self.step(*pair) if self.poses[seq][1] else None
        return TrainingPair(self.frame(seq, src), self.frame(seq, tgt), self.initial(pair, rng), truth)


@dataclass
class PairBatch:
    source: FrameInputs
    target: FrameInputs
    initial: torch.Tensor  # (B, 4, 4) float64
    truth: torch.Tensor  # (B, 4, 4) float64, NaN where a pair has no ground truth

    def to(self, device: torch.device, non_blocking: bool = False) -> PairBatch:
        move = dict(non_blocking=non_blocking)
        return PairBatch(self.source.to(device, **move), self.target.to(device, **move), self.initial.to(device, **move), self.truth.to(device, **move))

    def pin_memory(self) -> PairBatch:
        return PairBatch(self.source.pin_memory(), self.target.pin_memory(), self.initial.pin_memory(), self.truth.pin_memory())


def collate(batch: list[TrainingPair]) -> PairBatch:
    unknown = np.full((4, 4), np.nan)
    return PairBatch(
        FrameInputs.from_frames([b.source for b in batch]),
        FrameInputs.from_frames([b.target for b in batch]),
        torch.from_numpy(np.stack([b.initial for b in batch])),
        torch.from_numpy(np.stack([b.truth if b.truth is not None else unknown for b in batch])),
    )


class FrameCache:
    """Prepared frames on disk (one .npz per scan), keyed by the scan's file, the model's config and the
    preprocessing: the host-side work of a scan is done once per run, not once per epoch."""

    def __init__(self, folder: Path, config: ModelConfig, pre: PreprocessConfig):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.settings = f"{config.config_hash()}|{pre!r}"

    def key(self, sequence: ScanSequence, index: int) -> str:
        paths = getattr(sequence.frames, "paths", None)
        if paths is not None:  # a folder of scan files: the file's identity
            stat = Path(paths[index]).stat()
            where = f"{Path(paths[index]).resolve()}|{stat.st_size}|{stat.st_mtime_ns}"
        else:
            where = f"{Path(sequence.folder).resolve()}|{index}|{len(sequence)}"
        return hashlib.sha256(f"{where}|{self.settings}".encode()).hexdigest()[:32]

    def get(self, sequence: ScanSequence, index: int, make) -> Frame:
        path = self.folder / f"{self.key(sequence, index)}.npz"
        if path.is_file():
            with np.load(path) as stored:
                return _frame_from_arrays(dict(stored))
        frame = make()
        buf = io.BytesIO()
        np.savez(buf, **frame.arrays(), ground_plane=frame.ground_plane if frame.ground_plane is not None else np.full(4, np.nan))
        tmp = path.with_suffix(f".{np.random.default_rng().integers(1 << 62)}.tmp")
        tmp.write_bytes(buf.getvalue())
        tmp.replace(path)  # atomic: concurrent workers write the same bytes
        return frame


def _frame_from_arrays(a: dict[str, np.ndarray]) -> Frame:
    fps = tuple(a[f"fps_idx{i}"] for i in (1, 2, 3))
    levels = [np.arange(len(a["xyz"]), dtype=np.int64)]
    for idx in fps:
        levels.append(levels[-1][idx])
    pyramid = Pyramid(
        fps,
        tuple(a[f"group_idx{i}"] for i in (1, 2, 3)),
        a["patch_idx"],
        tuple(a[f"up_idx{i}"] for i in (0, 1, 2)),
        tuple(a[f"flow_idx{i}"] for i in range(4)),
        tuple(levels),
    )
    plane = a["ground_plane"]
    return Frame(a["xyz"], a["normals"], a["intensity"], a["mask"], a["morans_i"], pyramid, None if np.isnan(plane).any() else plane)


__all__ = ["ESTIMATED_POSES", "FrameCache", "PairBatch", "PairDataset", "StartPolicy", "TrainingPair", "collate", "lidar_poses"]
