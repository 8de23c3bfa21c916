"""Export parity: the torch model and the torch-free runtime on the same frames and host indices.

Compared, with the manifest's tolerances:
- every graph output by name (encoder features/weights, each level's scene flow and flow features):
  shape, dtype, max abs and max rel error, each graph on the inputs torch gave its twin;
- the per-level and final poses of the two pipelines run end to end: rotation error (rad) and
  translation error (m);
- the torch-side neighbour search against the runtime's kNN on the same warped points (same sets).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..model import FrameInputs, SnowLO, TorchKnn, load_checkpoint
from ..runtime.errors import UsageError
from ..runtime.geometry import Frame, knn
from ..runtime.manifest import open_model_dir, sha256_file
from ..runtime.odometry import Odometry
from ..runtime.solver import rotation_angle, transform_points
from ..sim.synthetic import synthetic_frames
from .validate import OutputDiff, compare_outputs


@dataclass
class PoseDiff:
    name: str  # "level3" .. "level0", "final"
    rotation_rad: float
    translation_m: float
    ok: bool


@dataclass
class NeighbourDiff:
    level: int
    queries: int  # query points compared over all pairs
    differing: int  # query points whose k-neighbour sets differ by more than a tie
    tied: int = 0  # query points whose sets differ only where candidates tie at the k-th distance

    @property
    def ok(self) -> bool:
        return self.differing == 0


@dataclass
class ParityReport:
    checkpoint: str
    model_dir: str
    pairs: int
    tolerances: dict[str, float]
    outputs: list[OutputDiff] = field(default_factory=list)
    poses: list[PoseDiff] = field(default_factory=list)
    neighbours: list[NeighbourDiff] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  # failures that are not a tolerance (config mismatch)

    @property
    def ok(self) -> bool:
        return not self.problems and all(d.ok for d in self.outputs) and all(p.ok for p in self.poses) and all(n.ok for n in self.neighbours)

    def to_dict(self) -> dict:
        out = asdict(self)
        out["ok"] = self.ok
        for n, d in zip(out["neighbours"], self.neighbours):
            n["ok"] = d.ok
        return out


def check_parity(
    checkpoint_path: str | os.PathLike,
    model_dir: str | os.PathLike,
    frames: int = 3,
    seed: int = 1,
    threads: int | None = None,
    test_frames: list[Frame] | None = None,
    data: str | os.PathLike | None = None,
    topic: str | None = None,
) -> ParityReport:
    """Run both sides on ``frames`` frames (consecutive pairs): synthetic ones, the first scans of
    ``data`` (a folder of scans, KITTI sequence or recording; ``topic`` for a recording with several
    PointCloud2 topics), or the given ``test_frames``."""
    model = checkpoint_for(checkpoint_path, model_dir)
    odometry = Odometry(model_dir, threads=threads)
    tol = odometry.model_dir.tolerances
    report = ParityReport(str(checkpoint_path), str(model_dir), 0, tol)
    exported_from = odometry.model_dir.manifest.get("checkpoint", {})
    if exported_from.get("sha256") and exported_from["sha256"] != sha256_file(Path(checkpoint_path)):
        report.notes.append(f"{model_dir} was exported from a different checkpoint file ({exported_from.get('file')})")
    if test_frames is None and data is not None:
        test_frames = frames_from_scans(data, model.config, frames, topic)
    if test_frames is None:
        if frames < 2:
            raise UsageError("parity needs at least 2 frames (one pair)")
        test_frames, _ = synthetic_frames(model.config, frames, seed)
    model.neighbour_search = TorchKnn()
    runs = [_compare_pair(model, odometry, src, tgt, tol) for tgt, src in zip(test_frames, test_frames[1:])]
    report.pairs = len(runs)
    report.outputs = _worst_outputs([d for run in runs for d in run[0]])
    for name in ("level3", "level2", "level1", "level0", "final"):
        rows = [p for run in runs for p in run[1] if p.name == name]
        rot, trans = max(p.rotation_rad for p in rows), max(p.translation_m for p in rows)
        report.poses.append(PoseDiff(name, rot, trans, rot <= tol["rotation_rad"] and trans <= tol["translation_m"]))
    for level in (3, 2, 1, 0):
        rows = [n for run in runs for n in run[2] if n.level == level]
        report.neighbours.append(NeighbourDiff(level, sum(n.queries for n in rows), sum(n.differing for n in rows)))
    return report


def checkpoint_for(checkpoint_path: str | os.PathLike, model_dir: str | os.PathLike) -> SnowLO:
    """The checkpoint's model, where it can be the one ``model_dir`` was exported from (a readable checkpoint whose
    config is the manifest's); else a UsageError naming the checkpoint: unusable input (exit 2), not a numeric failure."""
    model, config = load_checkpoint(checkpoint_path), open_model_dir(model_dir).config
    if model.config != config:
        differ = sorted(k for k, v in model.config.to_dict().items() if config.to_dict()[k] != v)
        manifest = Path(model_dir) / "manifest.json"
        raise UsageError(f"{checkpoint_path}: its model config differs from {manifest}'s ({', '.join(differ)}): not the checkpoint it was exported from")
    return model


def frames_from_scans(data: str | os.PathLike, config, count: int, topic: str | None = None) -> list[Frame]:
    """The first ``count`` scans of a folder, KITTI sequence or recording, preprocessed as the runtime does."""
    from ..runtime.preprocess import frame_from_scan
    from ..runtime.sources import open_sequence

    sequence = open_sequence(data, topic)
    frames = [frame_from_scan(sequence.read(i), config) for i in range(min(count, len(sequence)))]
    if len(frames) < 2:
        raise UsageError(f"{data}: parity needs at least 2 scans")
    return frames


def _compare_pair(model: SnowLO, odometry: Odometry, source: Frame, target: Frame, tol: dict):
    # torch side, capturing each flow head's inputs, and its outputs by the graph's output names
    captured: dict[str, np.ndarray] = {}
    head_inputs: dict[str, tuple[torch.Tensor, ...]] = {}

    def keep(level):
        def hook(_module, args, out):
            head_inputs[f"flow_head{level}"] = args
            captured[f"flow_head{level}.scene_flow"] = out[0].detach().numpy()
            captured[f"flow_head{level}.flow_features"] = out[1].detach().numpy()

        return hook

    hooks = [head.register_forward_hook(keep(l)) for l, head in enumerate(model.flow_heads)]
    try:
        with torch.no_grad():
            src_t, tgt_t = model.encode(FrameInputs.from_frames([source])), model.encode(FrameInputs.from_frames([target]))
            est = model.estimate(src_t, tgt_t, FrameInputs.from_frames([source]))
    finally:
        for h in hooks:
            h.remove()
    for l in range(4):
        captured[f"encoder.features{l}"] = src_t.features[l].numpy()
        captured[f"encoder.weights{l}"] = src_t.weights[l].numpy()
    # runtime side: same frames, hence the same host indices and encoder inputs. Each flow head is fed
    # the inputs torch gave its twin: the cascade's own small float differences can flip a near-tie in
    # a later level's kNN, which changes that point's flow but is no export error (poses, compared
    # end to end below, are what such flips would show in)
    src_r, tgt_r = odometry.encode(source), odometry.encode(target)
    pair = odometry.estimate_encoded(src_r, tgt_r)
    runtime_outputs = {}
    for name, args in head_inputs.items():
        session = odometry.sessions[name]
        out = session.run({n: a.numpy() for n, a in zip(session.spec.input_names, args)})
        runtime_outputs.update({f"{name}.{k}": v for k, v in out.items()})
    for l in range(4):
        runtime_outputs[f"encoder.features{l}"] = src_r.features[l]
        runtime_outputs[f"encoder.weights{l}"] = src_r.weights[l]
    diffs = compare_outputs(captured, runtime_outputs, tol["graph_atol"], tol["graph_rtol"])
    # poses
    poses = []
    for l in (3, 2, 1, 0):
        poses.append(_pose_diff(f"level{l}", est.level_poses[l][0].numpy(), pair.level_poses[l], tol))
    poses.append(_pose_diff("final", est.pose[0].numpy(), pair.pose, tol))
    # neighbour sets: torch-side search vs runtime kNN on the runtime's own warped points
    neighbours = []
    for l in (3, 2, 1, 0):
        before = pair.level_poses[l + 1] if l < 3 else np.eye(4)
        warped = transform_points(before, src_r.xyz[l].astype(np.float64)).astype(np.float32)
        k = model.config.cost_volume_k
        t_idx = model.neighbour_search(torch.from_numpy(tgt_r.xyz[l])[None], torch.from_numpy(warped)[None], k)[0].numpy()
        r_idx = knn(tgt_r.xyz[l], warped, k)
        neighbours.append(NeighbourDiff(l, len(warped), *compare_neighbour_sets(tgt_r.xyz[l], warped, t_idx, r_idx)))
    return diffs, poses, neighbours


TIE_M = 1e-6  # two float32 searches may order candidates within this of the k-th distance either way


def compare_neighbour_sets(ref: np.ndarray, query: np.ndarray, a: np.ndarray, b: np.ndarray, tie_m: float = TIE_M) -> tuple[int, int]:
    """(differing, tied) query points between two (Q, k) neighbour index sets into ``ref``. A row whose
    sets differ but whose sorted distances (float64) agree within ``tie_m`` is a tie at the k-th
    neighbour, where float32 rounding decides, not a different search: both sets are nearest."""
    rows = np.flatnonzero((np.sort(a, axis=1) != np.sort(b, axis=1)).any(axis=1))
    ref, query = np.asarray(ref, dtype=np.float64), np.asarray(query, dtype=np.float64)
    tied = sum(
        np.allclose(np.sort(np.linalg.norm(ref[a[i]] - query[i], axis=1)), np.sort(np.linalg.norm(ref[b[i]] - query[i], axis=1)), rtol=0.0, atol=tie_m)
        for i in rows
    )
    return len(rows) - tied, tied


def _pose_diff(name: str, a: np.ndarray, b: np.ndarray, tol: dict) -> PoseDiff:
    rot = rotation_angle(a[:3, :3].T @ b[:3, :3])
    trans = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    return PoseDiff(name, rot, trans, rot <= tol["rotation_rad"] and trans <= tol["translation_m"])


def _worst_outputs(diffs: list[OutputDiff]) -> list[OutputDiff]:
    """One row per output name: the pair with the largest absolute error (failed rows win)."""
    worst: dict[str, OutputDiff] = {}
    for d in diffs:
        cur = worst.get(d.name)
        if cur is None or (cur.ok and not d.ok) or (cur.ok == d.ok and d.max_abs > cur.max_abs):
            worst[d.name] = d
    return list(worst.values())
