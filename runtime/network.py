"""The network as deployed: the encoder and flow-head graphs in onnxruntime sessions, the host kNN of the warped
points and the float64 point-to-plane solve, coarse to fine (mirrors SnowLO.estimate line by line):

    warp P_l by the current pose -> kNN of warped P_l in Q_l (host) -> flow-head graph l
    -> D_l = P_l + SF_l -> weighted point-to-plane solve (float64) -> T = dT_l T

This is exactly what ``snowlo parity`` compares with torch; odometry.py adds what the deployment does around it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import UsageError
from .geometry import Frame, KnnIndex
from .solver import solve_point_to_plane, transform_points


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


def pyramid_level(level) -> int:
    if level not in (0, 1, 2, 3):
        raise UsageError(f"finest_level must be a pyramid level 0..3, got {level!r}")
    return level


def encode_frame(session, frame: Frame) -> EncodedFrame:
    """The encoder graph on one frame: its features and weights at every level, with the levels' points and normals."""
    spec = session.spec
    arrays = frame.arrays()
    out = session.run({name: arrays[name][None] for name in spec.input_names})
    return EncodedFrame(
        frame,
        [out[f"features{l}"] for l in range(4)],
        [out[f"weights{l}"] for l in range(4)],
        [frame.level_xyz(l) for l in range(4)],
        [frame.level_normals(l) for l in range(4)],
    )


def coarse_to_fine(sessions: dict, cost_volume_k: int, source: EncodedFrame, target: EncodedFrame, initial: np.ndarray | None, finest_level: int) -> PairResult:
    """Coarse to fine (l = 3..finest_level) from ``initial`` (default the identity): the source warped by it before
    the coarsest level, each level's flow head and solve refining it (paper III-C), as SnowLO.estimate does it."""
    pose = np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64).copy()
    level_poses: list[np.ndarray] = [np.eye(4)] * 4
    outputs: dict[str, np.ndarray] = {}
    neighbours: dict[int, np.ndarray] = {}
    coarse: dict[str, np.ndarray] = {}
    for l in range(3, finest_level - 1, -1):
        warped = transform_points(pose, source.xyz[l].astype(np.float64))  # P_l^warp
        normals = source.normals[l].astype(np.float64) @ pose[:3, :3].T
        warped32 = warped.astype(np.float32)
        neighbours[l] = target.index(l).query(warped32, cost_volume_k)
        head = sessions[f"flow_head{l}"]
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


__all__ = ["EncodedFrame", "PairResult", "coarse_to_fine", "encode_frame", "pyramid_level"]
