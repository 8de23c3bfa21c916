"""The deployed odometry: host geometry + onnxruntime graphs + float64 solve, no torch.

Per frame:  preprocess -> pyramid, mask, Moran's I (host) -> encoder graph (features, weights)
Per pair, coarse to fine l = 3..0 (mirrors SnowLO.estimate line by line; ``finest_level`` may stop it earlier):
    warp P_l by the current pose -> kNN of warped P_l in Q_l (host) -> flow-head graph l
    -> D_l = P_l + SF_l -> weighted point-to-plane solve (float64) -> T = dT_l T
Then (deployment, not the network: ``estimate_encoded`` alone is what parity compares):
    nearest-neighbour point-to-plane refinement on level 0 (refine.py) -> z, roll, pitch from the two
    ground planes (ground.py) -> streaming: plausibility guard (motion_guard.py)
Streaming, a scan with too little in it to register (preprocess.UnusableScan) is coasted over
(``Odometry.coast``): its step is the previous one, and the next scan pairs with the last usable one.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import onnxruntime as ort

from .geometry import Frame, KnnIndex
from .graphs import GraphSpec
from .ground import GroundAlignment, align_to_ground
from .io import Scan
from .local_map import LocalMap
from .manifest import ModelDirError, open_model_dir
from .motion_guard import MotionGuard, MotionLimits
from .preprocess import PreprocessConfig, UnusableScan, frame_from_scan, preprocess
from .refine import Refinement, RefinementCloud, motion_at_10m, refine_clouds, refinement_cloud
from .solver import solve_point_to_plane, transform_points
from .threads import SINGLE_THREADED_BLAS

_NP_DTYPES = {"float32": np.float32, "int64": np.int64}


class InputError(ValueError):
    """An array fed to a graph has the wrong dtype or shape; the message names graph and input."""


class GraphSession:
    """One onnxruntime session, fed and checked by its GraphSpec."""

    def __init__(self, path: Path, model: bytes, spec: GraphSpec, options: ort.SessionOptions):
        """``model``: the graph's bytes as verified against the manifest (``path`` names it in errors).
        From bytes, onnxruntime cannot follow external-data references, so none are ever read."""
        self.spec = spec
        try:
            self.session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime's own error types (Fail, InvalidGraph, ...)
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelDirError(f"{path}: onnxruntime cannot load this graph ({first}); snowlo loads self-contained graphs only (no external data)") from None
        self.on_run: Callable[[dict[str, np.ndarray]], object] | None = None  # sees each run's feeds (bench replays them)

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        symbols: dict[str, int] = {}
        for t in self.spec.inputs:
            if t.name not in feeds:
                raise InputError(f"{self.spec.name}: missing input {t.name!r}")
            a = feeds[t.name]
            if not isinstance(a, np.ndarray) or a.dtype != _NP_DTYPES[t.dtype]:
                got = a.dtype if isinstance(a, np.ndarray) else type(a).__name__
                raise InputError(f"{self.spec.name}: input {t.name!r} must be {t.dtype}, got {got}")
            if a.ndim != len(t.dims):
                raise InputError(f"{self.spec.name}: input {t.name!r} must have {len(t.dims)} dims {t.dims}, got shape {a.shape}")
            for axis, (dim, size) in enumerate(zip(t.dims, a.shape)):
                if isinstance(dim, int) and size != dim:
                    raise InputError(f"{self.spec.name}: input {t.name!r} axis {axis} must be {dim}, got shape {a.shape}")
                if isinstance(dim, str) and symbols.setdefault(dim, size) != size:
                    raise InputError(f"{self.spec.name}: input {t.name!r} axis {axis} ({dim}) is {size} but another input has {dim}={symbols[dim]}")
        if self.on_run is not None:
            self.on_run(feeds)
        out = self.session.run(self.spec.output_names, {t.name: feeds[t.name] for t in self.spec.inputs})
        return dict(zip(self.spec.output_names, out))


@dataclass
class EncodedFrame:
    frame: Frame
    features: list[np.ndarray]  # (1, N_l, C_l) float32 per level
    weights: list[np.ndarray]  # (1, N_l) float32 per level
    xyz: list[np.ndarray] = field(default_factory=list)  # (N_l, 3) float32 per level
    normals: list[np.ndarray] = field(default_factory=list)
    _indexes: dict[int, KnnIndex] = field(default_factory=dict, repr=False)

    def index(self, level: int) -> KnnIndex:
        """kd-tree of the level's points, built on first use: kept while the frame is the next target."""
        if level not in self._indexes:
            self._indexes[level] = KnnIndex(self.xyz[level])
        return self._indexes[level]


@dataclass
class PairResult:
    pose: np.ndarray  # (4, 4) float64, maps source into target's frame
    level_poses: list[np.ndarray]  # composed pose after each level 0..3
    graph_outputs: dict[str, np.ndarray]  # "flow_head3.scene_flow" -> array, ...
    knn: dict[int, np.ndarray]  # level -> (N_l, k) cost-volume neighbours used


@dataclass
class StepRecord:
    """What ``register`` did with the last scan's step (None fields for the first scan)."""

    raw: np.ndarray | None = None  # the network's step (estimate_encoded)
    step: np.ndarray | None = None  # the step used
    planes: tuple = (None, None)  # (source, target) ground planes
    ground_aligned: bool = False
    replaced: str | None = None  # why the motion guard replaced the step, or None
    refined: np.ndarray | None = None  # after refine.py (None: refinement off), before the ground alignment
    refine_iterations: int = 0
    skipped: str | None = None  # why the scan had no frame (Odometry.coast): its step is the previous step used
    # the steps coasted over between this pair's target and source (their product; None: adjacent scans). raw,
    # refined and planes are the pair's, across them; step is from the last coasted scan's pose
    coasted: np.ndarray | None = None


class StepPostprocess:
    """The deployment's steps after the network: ground alignment (ground.py), then, streaming, the
    motion guard (motion_guard.py). Either can be None (off); both None leaves the network's step."""

    def __init__(self, ground_alignment: GroundAlignment | None = GroundAlignment(), motion_limits: MotionLimits | None = MotionLimits()):
        self.ground_alignment = ground_alignment
        self.guard = MotionGuard(motion_limits) if motion_limits is not None else None

    def reset(self) -> None:
        if self.guard is not None:
            self.guard.reset()

    def align(self, raw: np.ndarray, source_plane, target_plane) -> tuple[np.ndarray, bool]:
        if self.ground_alignment is None:
            return raw, False
        return align_to_ground(raw, source_plane, target_plane, self.ground_alignment)

    def plausible(self, raw: np.ndarray, source_plane, target_plane, coasted: np.ndarray | None = None) -> bool:
        """Would the guard accept ``raw`` now (after the ground alignment)? Changes no state."""
        return self.guard is None or self.guard.violation(self._one_step(self.align(raw, source_plane, target_plane)[0], coasted)) is None

    def __call__(self, raw: np.ndarray, source_plane, target_plane, coasted: np.ndarray | None = None) -> StepRecord:
        """``coasted``: the steps of scans coasted over since the target (StepRecord.coasted): the guard
        judges, and the record keeps, the one step from the last of them."""
        step, aligned = self.align(raw, source_plane, target_plane)
        step = self._one_step(step, coasted)
        replaced = None
        if self.guard is not None:  # an implausible step becomes the previous one
            step, replaced = self.guard.check(step)
        return StepRecord(raw, step, (source_plane, target_plane), aligned, replaced, coasted=coasted)

    @staticmethod
    def _one_step(pair_step: np.ndarray, coasted: np.ndarray | None) -> np.ndarray:
        return pair_step if coasted is None else np.linalg.inv(coasted) @ pair_step


def session_options(threads: int | None) -> ort.SessionOptions:
    """Explicit threading: ``threads`` intra-op threads (None: all cores), sequential execution, denormals
    as 0, one shared memory arena."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads) if threads else (os.cpu_count() or 1)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    # flush denormals to zero: they change no output at the parity tolerances, but a MatMul whose
    # operands hold them runs several times slower on x86 (trained attention weights decay to them)
    opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    # no busy-waiting between runs: each graph has its own pool, and a pool that spins after its run
    # takes the cores from the next graph's pool and from the host kNN (flow heads 2-4x slower)
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    # one CPU arena for all graphs, grown by what is asked: each session's own arena kept its peak
    # (the encoder's attention scores alone are 2 x 268 MB), so peak RSS was their sum (1.09 GB -> 0.76 GB)
    _register_shared_arena()
    opts.add_session_config_entry("session.use_env_allocators", "1")
    return opts


def _pyramid_level(level) -> int:
    if level not in (0, 1, 2, 3):
        raise ValueError(f"finest_level must be a pyramid level 0..3, got {level!r}")
    return level


_SHARED_ARENA: list[bool] = []


def _register_shared_arena() -> None:
    if not _SHARED_ARENA:  # once per process: onnxruntime keeps it in its environment
        cpu = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
        ort.create_and_register_allocator(cpu, ort.OrtArenaCfg(0, 1, -1, -1))  # 1: kSameAsRequested
        _SHARED_ARENA.append(True)


class Odometry:
    """``Odometry(model_dir)``: ``.estimate(source, target)`` for a pair, ``.register(scan)`` streaming."""

    def __init__(
        self,
        model_dir: str | Path,
        threads: int | None = None,
        preprocess_config: PreprocessConfig | None = None,
        use_mask: bool | None = None,
        motion_limits: MotionLimits | None = MotionLimits(),
        ground_alignment: GroundAlignment | None | Literal["auto"] = "auto",
        constant_velocity_prior: bool = True,
        points_l0: int | None = None,
        refinement: Refinement | None = Refinement(),
        finest_level: int = 0,
    ):
        """``use_mask=False`` feeds an all-ones intensity mask (the paper's mask ablation) without re-export.
        ``ground_alignment=None`` keeps the network's z, roll and pitch (ground.py); "auto": the gate of
        ``GroundAlignment.after_refinement()`` with the refinement, ``GroundAlignment()`` without; ``motion_limits=None``
        switches the streaming plausibility guard off (motion_guard.py). Both None: the network's poses.
        ``constant_velocity_prior``: ``register`` starts each pair's coarse-to-fine estimate from the
        previous step (as ICP-po2pl and KISS-ICP do), so the network estimates only the change of
        motion; False starts from the identity. ``estimate`` (one pair) always starts from the identity.
        ``points_l0``: run the same graphs at another N0 (point counts are dynamic dims), the levels
        below scaled alike (N0 / 4, / 16, / 64): a speed / accuracy trade-off, timed by ``snowlo bench --points``.
        ``refinement``: point-to-plane iterations on each scan's own cloud after the network (refine.py),
        in ``register`` and ``estimate``; None: the network's step as it is.
        ``finest_level``: the finest level ``register`` and ``estimate`` run the coarse-to-fine network to:
        0 all four flow heads (the paper), 1 stops after level 1 and leaves the last alignment to the
        refinement. Level 0's head is the largest graph of a frame (8192 points x 16 neighbours), so 1 is a
        speed switch (pose estimator 85 -> 34 ms, ``snowlo bench``) that changes the poses: the same on
        the development drives, worse on one held-out rural road (docs/accuracy.md), hence not the
        default. ``estimate_encoded``, which parity compares, runs all four unless told."""
        self.finest_level = _pyramid_level(finest_level)
        self.model_dir = open_model_dir(model_dir)  # verifies format and every sha256 first
        self.config = self.model_dir.config
        if use_mask is not None:
            self.config = dataclasses.replace(self.config, use_mask=use_mask)
        if points_l0 is not None:
            n = self.config.points_per_level
            self.config = dataclasses.replace(self.config, points_per_level=tuple(max(1, points_l0 * p // n[0]) for p in n))
        self.preprocess_config = preprocess_config or PreprocessConfig.for_model(self.config)
        options = session_options(threads)
        self.sessions = {
            name: GraphSession(self.model_dir.graph_path(name), self.model_dir.graph_bytes[name], spec, options) for name, spec in self.model_dir.specs.items()
        }
        self.timings_ms: dict[str, float] = {}
        if ground_alignment == "auto":
            ground_alignment = GroundAlignment.for_refinement(refinement is not None)
        self.postprocess = StepPostprocess(ground_alignment, motion_limits)
        self.constant_velocity_prior = constant_velocity_prior
        self.refinement = refinement
        # streaming, the refinement's target: the previous scan and the ground of the ones before it (local_map.py)
        self.local_map = (
            LocalMap(refinement.map_scans, refinement.map_ground_band_m, refinement.voxel_m, refinement.range_m, refinement.max_distance_m)
            if refinement is not None
            else None
        )
        self.reset()

    # ----- streaming -----
    def reset(self) -> None:
        self._previous: EncodedFrame | None = None
        self._world = np.eye(4)
        self._coasted: np.ndarray | None = None  # the steps coasted over since the previous frame (coast)
        self.last = StepRecord()
        self.postprocess.reset()
        if self.local_map is not None:
            self.local_map.reset()

    def register(self, scan: Scan) -> np.ndarray:
        """Add the next scan; returns its world pose (the first scan's sensor frame is the world). A scan
        with too little in it to register is coasted over (``coast``; ``last.skipped`` says why), except
        the first: with no usable first scan there is no world frame, so that UnusableScan is raised."""
        try:
            frame = self.prepare(scan)
        except UnusableScan as unusable:
            if self._previous is None:
                raise
            return self.coast(str(unusable))
        return self.register_frame(frame)

    def coast(self, reason: str) -> np.ndarray:
        """The world pose of a scan that has no frame (``reason``: why, e.g. an UnusableScan's message):
        the previous pose moved by the previous step used (constant velocity), as the motion guard
        replaces a step. Nothing is measured, so the guard and the local map are left as they are, and
        the next scan is registered against the last scan that had a frame, its start the coasted steps
        and the prior composed (StepRecord.coasted)."""
        if self._previous is None:
            raise ValueError(f"coast: no scan registered yet, so there is no pose to coast from ({reason})")
        step = np.eye(4) if self.last.step is None else self.last.step.copy()
        self._coasted = step if self._coasted is None else self._coasted @ step
        self._world = self._world @ step
        self.last = StepRecord(step=step, skipped=reason)
        return self._world.copy()

    def register_frame(self, frame: Frame) -> np.ndarray:
        """``register`` for a scan already through ``prepare`` (which may run ahead, in another thread)."""
        if self.refinement is not None and frame.refinement_cloud is None:
            raise ValueError("register_frame: the frame has no refinement cloud; prepare its scan with Odometry.prepare (this Odometry refines)")
        current = self.encode(frame)
        prior = self.last.step if self.constant_velocity_prior else None  # the previous step used (None at first)
        coasted, self._coasted = self._coasted, None
        if prior is not None and coasted is not None:  # the pair spans the coasted scans too
            prior = coasted @ prior
        self.last = StepRecord()
        if self._previous is not None:
            t0 = time.perf_counter()
            planes = current.frame.ground_plane, self._previous.frame.ground_plane
            raw = self.estimate_encoded(current, self._previous, prior, self.finest_level).pose
            t1 = time.perf_counter()
            refined = None
            if self.refinement is not None:  # from the network's step and/or the prior (Refinement.starts)
                refined = self._refine_best(current, self.local_map.target(), self._starts(raw, prior, planes, coasted))
            t2 = time.perf_counter()
            record = self.postprocess(raw if refined is None else refined.pose, *planes, coasted=coasted)
            if refined is not None:
                record = dataclasses.replace(record, raw=raw, refined=refined.pose, refine_iterations=refined.iterations)
            self.last = record
            self._world = self._world @ record.step
            self.timings_ms["refine"] = (t2 - t1) * 1e3 if refined is not None else 0.0
            self.timings_ms["pose"] = (t1 - t0 + time.perf_counter() - t2) * 1e3  # network + post-processing
        self._previous = current  # its encoder outputs serve again when it is the target
        if self.local_map is not None:
            self.local_map.add(current.frame.refinement_cloud, self._world, current.frame.ground_plane)
        return self._world.copy()

    def _starts(self, raw: np.ndarray, prior: np.ndarray | None, planes=None, coasted: np.ndarray | None = None) -> list[np.ndarray]:
        """Where the refinement starts: the network's step, the prior (the identity without one), or both
        (the network's alone where the two lie within ``Refinement.same_start_m``); with ``planes``
        (streaming) a step the motion guard rejects is no start."""
        prior = np.eye(4) if prior is None else prior
        how = self.refinement.starts
        if how == "prior" or (planes is not None and not self.postprocess.plausible(raw, *planes, coasted)):
            return [prior]
        if how == "network" or motion_at_10m(np.linalg.inv(prior) @ raw) < self.refinement.same_start_m:
            return [raw]
        return [raw, prior]

    def _refine_best(self, source: EncodedFrame, target: EncodedFrame | RefinementCloud, starts: list[np.ndarray]):
        """The refinement from each start; the one with the lowest robust cost (refine.RefinedStep.cost)."""
        return min((self.refine(source, target, s) for s in starts), key=lambda r: r.cost)

    # ----- one pair -----
    def estimate(self, source: Scan, target: Scan) -> np.ndarray:
        """(4, 4) pose mapping ``source`` (the newer scan) into ``target``'s frame."""
        src, tgt = self.encode(self.prepare(source)), self.encode(self.prepare(target))
        pose = self.estimate_encoded(src, tgt, finest_level=self.finest_level).pose
        if self.refinement is not None:  # as register's first pair: from the network's step and the identity
            pose = self._refine_best(src, tgt, self._starts(pose, None)).pose
        return self.postprocess.align(pose, src.frame.ground_plane, tgt.frame.ground_plane)[0]

    # ----- steps -----
    def prepare(self, scan: Scan) -> Frame:
        frame, timings = self.prepare_timed(scan)
        self.timings_ms.update(timings)
        return frame

    def prepare_timed(self, scan: Scan) -> tuple[Frame, dict[str, float]]:
        """``prepare`` that touches no state of the odometry: it may run in another thread while the
        graphs of the previous scan run (``snowlo run`` overlaps the two)."""
        with SINGLE_THREADED_BLAS:  # threads.py
            t0 = time.perf_counter()
            pre = preprocess(scan, self.config.points_per_level[0], self.preprocess_config)
            t1 = time.perf_counter()
            frame = frame_from_scan(scan, self.config, preprocessed=pre)
            t2 = time.perf_counter()
            if self.refinement is not None:  # the scan's own cloud for refine.py, with the model's mask rule
                mask_ratio = self.config.mask_ratio if self.config.use_mask else None
                frame.refinement_cloud = refinement_cloud(scan.xyz, scan.intensity, self.refinement, mask_ratio)
        timings = {"preprocess": (t1 - t0) * 1e3, "pyramid": (t2 - t1) * 1e3, "refine_cloud": (time.perf_counter() - t2) * 1e3}
        return frame, timings

    def encode(self, frame: Frame) -> EncodedFrame:
        t0 = time.perf_counter()
        spec = self.sessions["encoder"].spec
        arrays = frame.arrays()
        out = self.sessions["encoder"].run({name: arrays[name][None] for name in spec.input_names})
        self.timings_ms["encoder"] = (time.perf_counter() - t0) * 1e3
        return EncodedFrame(
            frame,
            [out[f"features{l}"] for l in range(4)],
            [out[f"weights{l}"] for l in range(4)],
            [frame.level_xyz(l) for l in range(4)],
            [frame.level_normals(l) for l in range(4)],
        )

    def refine(self, source: EncodedFrame, target: EncodedFrame | RefinementCloud, start: np.ndarray):
        """refine.py: the source scan's cloud into the target's (a frame's, or the local map), from ``start``."""
        target_cloud = target if isinstance(target, RefinementCloud) else target.frame.refinement_cloud
        if source.frame.refinement_cloud is None or target_cloud is None:
            raise ValueError("refine: a frame has no refinement cloud; prepare its scan with Odometry.prepare (this Odometry refines)")
        with SINGLE_THREADED_BLAS:  # threads.py
            return refine_clouds(source.frame.refinement_cloud, target_cloud, start, self.refinement or Refinement())

    def estimate_encoded(self, source: EncodedFrame, target: EncodedFrame, initial: np.ndarray | None = None, finest_level: int = 0) -> PairResult:
        """Coarse to fine (l = 3..0) from ``initial`` (default the identity): the source is warped by
        it before the coarsest level, and each level's solve refines it (paper III-C). By default the
        whole network, as parity compares it; ``register`` and ``estimate`` stop at ``self.finest_level``."""
        with SINGLE_THREADED_BLAS:  # threads.py
            return self._estimate_encoded(source, target, initial, _pyramid_level(finest_level))

    def _estimate_encoded(self, source: EncodedFrame, target: EncodedFrame, initial: np.ndarray | None, finest_level: int) -> PairResult:
        pose = np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64).copy()
        level_poses: list[np.ndarray] = [np.eye(4)] * 4
        outputs: dict[str, np.ndarray] = {}
        neighbours: dict[int, np.ndarray] = {}
        coarse: dict[str, np.ndarray] = {}
        for l in range(3, finest_level - 1, -1):
            warped = transform_points(pose, source.xyz[l].astype(np.float64))  # P_l^warp
            normals = source.normals[l].astype(np.float64) @ pose[:3, :3].T
            warped32 = warped.astype(np.float32)
            neighbours[l] = target.index(l).query(warped32, self.config.cost_volume_k)
            head = self.sessions[f"flow_head{l}"]
            out = head.run(
                {
                    "source_xyz": warped32[None],
                    "source_features": source.features[l],
                    "target_xyz": target.xyz[l][None],
                    "target_features": target.features[l],
                    "knn_idx": neighbours[l][None],
                    "flow_idx": source.frame.pyramid.flow_idx[l][None],
                    **coarse,
                }
            )
            outputs.update({f"{head.spec.name}.{k}": v for k, v in out.items()})
            pseudo_target = warped + out["scene_flow"][0].astype(np.float64)  # D_l = P_l + SF_l
            delta = solve_point_to_plane(warped, pseudo_target, normals, source.weights[l][0])
            pose = delta @ pose
            rewarped = transform_points(delta, warped)
            if l > finest_level:  # the flow the rigid residual did not explain, for the next finer level
                coarse = {
                    "up_idx": source.frame.pyramid.up_idx[l - 1][None],
                    "coarse_xyz": rewarped.astype(np.float32)[None],
                    "coarse_flow": (pseudo_target - rewarped).astype(np.float32)[None],
                    "coarse_features": out["flow_features"],
                }
            level_poses[l] = pose
        for l in range(finest_level):  # levels not run leave the pose as it is
            level_poses[l] = pose
        return PairResult(pose, level_poses, outputs, neighbours)


__all__ = [
    "EncodedFrame",
    "GraphSession",
    "GroundAlignment",
    "InputError",
    "ModelDirError",
    "MotionLimits",
    "Odometry",
    "PairResult",
    "Refinement",
    "StepPostprocess",
    "StepRecord",
    "UnusableScan",
    "session_options",
]
