"""The deployed odometry: host geometry + onnxruntime graphs + float64 solve, no torch.

Per frame:  deskew (deskew.py) -> preprocess -> pyramid, mask, Moran's I (host) -> encoder graph (network.py)
Per pair:   the coarse-to-fine network from the prior (network.py; ``estimate_encoded`` is what parity compares)
Then (deployment, not the network): the refinement against a local map (refine.py, local_map.py) -> z, roll,
pitch from the ground planes (ground.py) -> streaming: the motion guard of the platform (motion_guard.py,
platforms.py). A scan with too little in it to register is coasted over (``Odometry.coast``).
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Literal

import numpy as np

from .deskew import STAMPS, deskewed, point_times, sweep_motion
from .errors import UsageError
from .geometry import Frame
from .ground import GroundAlignment
from .io import Scan, as_scan
from .local_map import LocalMap
from .manifest import ModelDirError, open_model_dir
from .motion_guard import MotionLimits
from .network import EncodedFrame, PairResult, coarse_to_fine, encode_frame, pyramid_level
from .platforms import platform as platform_named
from .preprocess import PreprocessConfig, UnusableScan, frame_from_scan, ground_plane, preprocess, raw_normal_tree
from .refine import Refinement, RefinementCloud, fit_at, motion_at_10m, refine_from_starts, refinement_cloud
from .sessions import GraphSession, InputError, session_options
from .steps import StepPostprocess, StepRecord
from .threads import SINGLE_THREADED_BLAS, kernel_threads, thread_count

DEFAULT_INTERVAL_S = 0.1  # between scans without stamps: KITTI's 10 Hz
DESKEW_STEPS = 4  # the steps whose mean motion deskews the next scan (deskew.sweep_motion)


class Odometry:
    """``Odometry(model_dir)``: ``.estimate(source, target)`` for a pair, ``.register(scan)`` streaming."""

    def __init__(
        self,
        model_dir: str | Path,
        threads: int | None = None,
        preprocess_config: PreprocessConfig | None = None,
        use_mask: bool | None = None,
        motion_limits: MotionLimits | None | Literal["platform"] = "platform",
        ground_alignment: GroundAlignment | None | Literal["auto"] = "auto",
        constant_velocity_prior: bool = True,
        points_l0: int | None = None,
        max_points_l0: int | None = None,
        refinement: Refinement | None = Refinement(),
        finest_level: int = 0,
        platform: str = "car",
        deskew: bool = True,
        stamp: str = "middle",
        deskew_again: bool = False,
    ):
        """``use_mask=False``: an all-ones intensity mask (the paper's mask ablation) without re-export.
        ``motion_limits`` / ``ground_alignment`` None: the guard / the ground alignment off ("auto": the gate
        that suits the refinement setting). ``constant_velocity_prior``: ``register`` starts each pair from the
        previous step (False: the identity; ``estimate`` always does). ``points_l0``: the same graphs at another
        N0 (the levels below scaled alike); ``max_points_l0``: at most this N0 where ``points_l0`` is None.
        ``refinement``: point-to-plane iterations on each scan's own cloud after the network (refine.py); None: the
        network's step. ``finest_level``: the finest level of the
        coarse-to-fine network ``register`` and ``estimate`` run (0: all four, as parity compares). ``platform``
        (platforms.py): what carries the sensor; "platform" and "auto" take its guard limits (at 10 Hz) and its
        ground alignment (none for a handheld sensor). ``deskew``: a scan with per-point time is moved to its
        reference instant (``stamp``: middle | start | end | auto, deskew.py; ``pose_offset_s`` says where that lies
        after the scan's stamp) by the previous steps; False: as it is; ``deskew_again``: each refined step deskews
        its scan once more and is refined again (refinement on)."""
        if stamp not in STAMPS:
            raise UsageError(f"--stamp {stamp!r}: choose one of {', '.join(STAMPS)}")
        self.deskew, self.stamp, self.deskew_again = deskew, stamp, deskew_again
        self.finest_level = pyramid_level(finest_level)
        self.model_dir = open_model_dir(model_dir)  # verifies format and every sha256 first
        self.config = self.model_dir.config
        if use_mask is not None:
            self.config = dataclasses.replace(self.config, use_mask=use_mask)
        self.config = self.config.deployed(points_l0, max_points_l0)
        self.preprocess_config = preprocess_config or PreprocessConfig.for_model(self.config)
        self.threads = thread_count(threads)  # the graphs' and the refinement kernel's
        options = session_options(self.threads)
        self.sessions = {
            name: GraphSession(self.model_dir.graph_path(name), self.model_dir.graph_bytes[name], spec, options, self.model_dir.config_hash)
            for name, spec in self.model_dir.specs.items()
        }
        self.timings_ms: dict[str, float] = {}
        self.platform = platform_named(platform)
        if motion_limits == "platform":
            motion_limits = self.platform.limits
        if ground_alignment == "auto":
            ground_alignment = GroundAlignment.for_refinement(refinement is not None) if self.platform.ground_alignment else None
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
        self._stamp: float | None = None  # the previous scan's stamp (register)
        self._recent_steps: list[np.ndarray] = []  # the last DESKEW_STEPS steps used (deskew_motion)
        self._previous: EncodedFrame | None = None
        self._world = np.eye(4)
        self._coasted: np.ndarray | None = None  # the steps coasted over since the previous frame (coast)
        self._coasted_scans = 0  # how many
        self.last = StepRecord()
        self.pose_offset_s = 0.0  # the last pose's instant after its scan's stamp: the reference instant deskewing chose
        self.postprocess.reset()
        if self.local_map is not None:
            self.local_map.reset()

    def register(self, scan: Scan, stamp_s: float | None = None) -> np.ndarray:
        """Add the next scan; returns its world pose (the first scan's sensor frame is the world). A scan with
        per-point time is deskewed first (deskew.py), by the previous step over the time since the previous scan
        (``stamp_s``; without stamps the frame interval is 0.1 s). A scan with too little in it to register is
        coasted over (``coast``; ``last.skipped`` says why), except the first: with no usable first scan there is
        no world frame, so that UnusableScan is raised."""
        interval = stamp_s - self._stamp if stamp_s is not None and self._stamp is not None and stamp_s > self._stamp else DEFAULT_INTERVAL_S
        self._stamp = stamp_s
        try:
            frame = self.prepare(scan, self.deskew_motion(), interval, stamp_s)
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
        step = np.eye(4) if self.last.motion is None else self.last.motion.copy()
        self._coasted = step if self._coasted is None else self._coasted @ step
        self._coasted_scans += 1
        self._world = self._world @ step
        self.last = StepRecord(step=step, skipped=reason)
        self.pose_offset_s = 0.0
        return self._world.copy()

    def register_frame(self, frame: Frame) -> np.ndarray:
        """``register`` for a scan already through ``prepare`` (which may run ahead, in another thread)."""
        if self.refinement is not None and frame.refinement_cloud is None:
            raise ValueError("register_frame: the frame has no refinement cloud; prepare its scan with Odometry.prepare (this Odometry refines)")
        current = self.encode(frame)
        prior = self.last.motion if self.constant_velocity_prior else None  # the previous motion used (None at first)
        coasted, gap = self._coasted, self._coasted_scans + 1  # the intervals the pair spans
        self._coasted, self._coasted_scans = None, 0
        if prior is not None and coasted is not None:  # the pair spans the coasted scans too
            prior = coasted @ prior
        self.last = StepRecord()
        if self._previous is not None and frame.deskewed and self._previous.frame.undeskewed is not None:
            self._deskew_previous(self.deskew_motion() if prior is None else prior)
        if self._previous is not None:
            t0 = time.perf_counter()
            planes = current.frame.ground_plane, self._previous.frame.ground_plane
            raw = self.estimate_encoded(current, self._previous, prior, self.finest_level).pose
            t1 = time.perf_counter()
            refined = None
            if self.refinement is not None:  # from the network's step and/or the prior (Refinement.starts)
                starts = self._starts(raw, prior, planes, gap)
                refined = self.refine(current, self.local_map.target(), *starts.values())
                won = list(starts)[refined.start] + (", coarse pass" if refined.coarse else "")
                if self.deskew_again and frame.sweep is not None:  # the scan deskewed again by its own refined step
                    refined = self._refine_deskewed_again(current, refined, coasted)
                    planes = current.frame.ground_plane, self._previous.frame.ground_plane
            t2 = time.perf_counter()
            pair_fit = None if refined is None else partial(self.fit, current, self.local_map.target())  # for the guard
            record = self.postprocess(raw if refined is None else refined.pose, *planes, coasted=coasted, pair_fit=pair_fit, gap=gap)
            if refined is not None:
                record = dataclasses.replace(record, raw=raw, refined=refined.pose, refine_iterations=refined.iterations, start_won=won,
                                             fit=(refined.cost, refined.inlier_fraction))  # fmt: skip
            self.last = record
            self._world = self._world @ record.step
            self._recent_steps = [*self._recent_steps, record.motion][-DESKEW_STEPS:]
            self.timings_ms["refine"] = (t2 - t1) * 1e3 if refined is not None else 0.0
            self.timings_ms["pose"] = (t1 - t0 + time.perf_counter() - t2) * 1e3  # network + post-processing
        self._previous = current  # its encoder outputs serve again when it is the target
        if self.local_map is not None:
            self.local_map.add(current.frame.refinement_cloud, self._world, current.frame.ground_plane)
        self.pose_offset_s = frame.point_times.offset_s if frame.point_times is not None else 0.0
        return self._world.copy()

    def _refine_deskewed_again(self, current: EncodedFrame, refined, coasted: np.ndarray | None):
        """The scan's refinement cloud and ground plane built again from its points deskewed by this pair's refined
        step (the motion nearest in time to its sweep, where the first deskewing had only earlier steps), and refined
        again from there. Once: iterated, the step and the deskewing fed each other off (docs/accuracy.md)."""
        raw, seconds, interval = current.frame.sweep
        step = refined.pose if coasted is None else np.linalg.inv(coasted) @ refined.pose
        again = deskewed(raw, seconds, step, interval)
        mask_ratio = self.config.mask_ratio if self.config.use_mask else None
        current.frame.refinement_cloud = refinement_cloud(again.xyz, again.intensity, self.refinement, mask_ratio)
        current.frame.ground_plane = ground_plane(again.xyz, self.preprocess_config)  # the alignment's, as deskewed
        return self.refine(current, self.local_map.target(), refined.pose)

    def _deskew_previous(self, motion: np.ndarray) -> None:
        """The first deskewed scan's target, prepared before any step was known and so as the sensor took it, prepared
        again deskewed by ``motion``: the pair and the local map then hold no skewed scan beside deskewed ones."""
        scan, interval, stamp = self._previous.frame.undeskewed
        again = self.prepare_timed(scan, motion, interval, stamp)[0]
        self._previous = self.encode(again)
        if self.local_map is not None:
            self.local_map.reset()
            self.local_map.add(again.refinement_cloud, self._world, again.ground_plane)

    def _starts(self, raw: np.ndarray, prior: np.ndarray | None, planes=None, gap: int = 1) -> dict[str, np.ndarray]:
        """Where the refinement starts, by name: the network's step, the prior (the identity without one), or both
        (the network's alone where the two lie within ``Refinement.same_start_m``); with ``planes``
        (streaming) a step the motion guard rejects is no start."""
        prior = np.eye(4) if prior is None else prior
        how = self.refinement.starts
        if how == "prior" or (planes is not None and not self.postprocess.plausible(raw, *planes, gap=gap)):
            return {"prior": prior}
        if how == "network" or motion_at_10m(np.linalg.inv(prior) @ raw) < self.refinement.same_start_m:
            return {"network": raw}
        return {"network": raw, "prior": prior}

    # ----- one pair -----
    def estimate(self, source: Scan, target: Scan) -> np.ndarray:
        """(4, 4) pose mapping ``source`` (the newer scan) into ``target``'s frame (Scans, or (N, 3) / (N, 4) arrays)."""
        src, tgt = self.encode(self.prepare(as_scan(source, "source"))), self.encode(self.prepare(as_scan(target, "target")))
        pose = self.estimate_encoded(src, tgt, finest_level=self.finest_level).pose
        if self.refinement is not None:  # as register's first pair: from the network's step and the identity
            pose = self.refine(src, tgt, *self._starts(pose, None).values()).pose
        return self.postprocess.align(pose, src.frame.ground_plane, tgt.frame.ground_plane)[0]

    # ----- steps -----
    def deskew_motion(self) -> np.ndarray | None:
        """The motion a scan is deskewed by: the mean of the last steps used (deskew.sweep_motion), None before the
        first step or with deskewing off."""
        return sweep_motion(self._recent_steps) if self.deskew and self._recent_steps else None

    def prepare(self, scan: Scan, motion: np.ndarray | None = None, interval_s: float = 0.1, stamp_s: float | None = None) -> Frame:
        frame, timings = self.prepare_timed(scan, motion, interval_s, stamp_s)
        self.timings_ms.update(timings)
        return frame

    def prepare_timed(
        self, scan: Scan, motion: np.ndarray | None = None, interval_s: float = 0.1, stamp_s: float | None = None
    ) -> tuple[Frame, dict[str, float]]:
        """``prepare`` that touches no state of the odometry: it may run in another thread while the graphs of the
        previous scan run (``snowlo run`` overlaps the two). With ``motion`` (a step over ``interval_s``) a scan with
        per-point time is deskewed to its reference instant first (``self.stamp``: which instant; frame.point_times).
        The normals' kd-tree and the refinement's cloud are built on a second thread beside the preprocessing: all of
        it is mostly serial code."""
        scan = as_scan(scan)
        with SINGLE_THREADED_BLAS, ThreadPoolExecutor(max_workers=1) as beside:  # threads.py
            t_deskew = time.perf_counter()
            how, raw, moved, sweep = None, scan, False, None
            if self.deskew and scan.time is not None:  # times read for every scan that has them: its reference instant
                seconds, how = point_times(scan, interval_s, self.stamp, stamp_s)
                if seconds is not None and motion is not None:
                    scan, moved = deskewed(scan, seconds, motion, interval_s), True
                    sweep = (raw, seconds, interval_s)
            t0 = time.perf_counter()
            # beside: first the normals' kd-tree (preprocess waits for it), then the refinement's cloud
            normal_tree = beside.submit(raw_normal_tree, scan, self.preprocess_config)
            cloud = beside.submit(self._timed_refinement_cloud, scan) if self.refinement is not None else None
            pre = preprocess(scan, self.config.points_per_level[0], self.preprocess_config, normal_tree)
            t1 = time.perf_counter()
            frame = frame_from_scan(scan, self.config, preprocessed=pre)
            t2 = time.perf_counter()
            timings = {"deskew": (t0 - t_deskew) * 1e3, "preprocess": (t1 - t0) * 1e3, "pyramid": (t2 - t1) * 1e3}
            if cloud is not None:
                frame.refinement_cloud, timings["refine_cloud"] = cloud.result()
                timings["refine_cloud_wait"] = (time.perf_counter() - t2) * 1e3  # what the cloud added to prepare
            frame.point_times, frame.deskewed, frame.sweep = how, moved, sweep
            frame.undeskewed = (raw, interval_s, stamp_s) if how is not None and not moved else None
        return frame, timings

    def _timed_refinement_cloud(self, scan: Scan) -> tuple[RefinementCloud, float]:
        """The scan's own cloud for refine.py, with the model's mask rule, and the ms it took."""
        t0 = time.perf_counter()
        mask_ratio = self.config.mask_ratio if self.config.use_mask else None
        cloud = refinement_cloud(scan.xyz, scan.intensity, self.refinement, mask_ratio)
        return cloud, (time.perf_counter() - t0) * 1e3

    def encode(self, frame: Frame) -> EncodedFrame:
        t0 = time.perf_counter()
        encoded = encode_frame(self.sessions["encoder"], frame)
        self.timings_ms["encoder"] = (time.perf_counter() - t0) * 1e3
        return encoded

    def refine(self, source: EncodedFrame, target: EncodedFrame | RefinementCloud, start: np.ndarray, *more_starts: np.ndarray):
        """refine.py: the source scan's cloud into the target's (a frame's, or the local map), from ``start`` (and
        ``more_starts``: the end of lowest cost)."""
        target_cloud = target if isinstance(target, RefinementCloud) else target.frame.refinement_cloud
        if source.frame.refinement_cloud is None or target_cloud is None:
            raise ValueError("refine: a frame has no refinement cloud; prepare its scan with Odometry.prepare (this Odometry refines)")
        with SINGLE_THREADED_BLAS, kernel_threads(self.threads):  # threads.py
            return refine_from_starts(source.frame.refinement_cloud, target_cloud, [start, *more_starts], self._settings(source))

    def fit(self, source: EncodedFrame, target: EncodedFrame | RefinementCloud, pose: np.ndarray) -> tuple[float, float]:
        """How ``pose`` fits the source scan's cloud to the target's (refine.fit_at): (robust cost, fraction matched)."""
        target_cloud = target if isinstance(target, RefinementCloud) else target.frame.refinement_cloud
        with kernel_threads(self.threads):
            return fit_at(source.frame.refinement_cloud, target_cloud, pose, self._settings(source))

    def _settings(self, source: EncodedFrame) -> Refinement:
        """The refinement's settings at the source scan's scale (Refinement.for_scene)."""
        return source.frame.refinement_cloud.settings or self.refinement or Refinement()

    def estimate_encoded(self, source: EncodedFrame, target: EncodedFrame, initial: np.ndarray | None = None, finest_level: int = 0) -> PairResult:
        """Coarse to fine (l = 3..0) from ``initial`` (default the identity): the source is warped by
        it before the coarsest level, and each level's solve refines it (paper III-C). By default the
        whole network, as parity compares it; ``register`` and ``estimate`` stop at ``self.finest_level``."""
        with SINGLE_THREADED_BLAS:  # threads.py
            return coarse_to_fine(self.sessions, self.config.cost_volume_k, source, target, initial, pyramid_level(finest_level))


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
