"""Classical baselines for the accuracy tables: constant velocity and Open3D point-to-plane ICP."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from ..runtime.geometry import intensity_mask
from ..runtime.io import Scan
from ..runtime.poses import compose_steps


class IcpPointToPlane:
    """Frame-to-frame Open3D point-to-plane ICP (the paper's ICP-po2pl row).

    Each scan: 0.2 m voxels within ``max_range``, normals (radius 1 m, 30 nn). The initial guess is the
    previous relative motion (constant velocity), as KISS-ICP does; correspondences within 1 m.
    """

    def __init__(self, voxel: float = 0.2, max_range: float = 60.0, max_distance: float = 1.0, iterations: int = 30, mask_ratio: float | None = None):
        """``mask_ratio``: drop the points the paper's intensity mask drops (I < ratio * max I) first."""
        self.voxel, self.max_range, self.max_distance, self.iterations = voxel, max_range, max_distance, iterations
        self.mask_ratio = mask_ratio
        self.reset()

    def reset(self) -> None:
        self._previous = None
        self._motion = np.eye(4)
        self._world = np.eye(4)

    def cloud(self, scan: Scan) -> o3d.geometry.PointCloud:
        xyz = scan.xyz
        if self.mask_ratio is not None and scan.intensity is not None:
            xyz = xyz[intensity_mask(np.nan_to_num(scan.intensity), self.mask_ratio)]
        xyz = xyz[np.isfinite(xyz).all(1)]
        xyz = xyz[np.linalg.norm(xyz, axis=1) <= self.max_range]
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64))).voxel_down_sample(self.voxel)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
        return pcd

    def estimate(self, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray) -> np.ndarray:
        result = o3d.pipelines.registration.registration_icp(
            source, target, self.max_distance, init,
            o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=self.iterations),
        )  # fmt: skip
        return np.asarray(result.transformation)

    def register(self, scan: Scan) -> np.ndarray:
        current = self.cloud(scan)
        if self._previous is not None:
            self._motion = self.estimate(current, self._previous, self._motion)
            self._world = self._world @ self._motion
        self._previous = current
        return self._world.copy()


def constant_velocity(gt_poses: np.ndarray) -> np.ndarray:
    """The trajectory that repeats the first ground-truth step forever (a lower bar than any odometry)."""
    step = np.linalg.inv(gt_poses[0]) @ gt_poses[1]
    return compose_steps([step] * (len(gt_poses) - 1))


class KissIcp:
    """KISS-ICP (PRBonn/kiss-icp, ``pip install kiss-icp``), the peer robotics users already run:
    its defaults for a 100 m sensor (voxels of max_range / 100, adaptive threshold, local map); ``deskew``
    (off: the simulated scans are instantaneous unless simulated skewed) with each point's time scaled to 0..1."""

    def __init__(self, max_range: float = 100.0, deskew: bool = False):
        self.max_range, self.deskew = max_range, deskew
        self.reset()

    def reset(self) -> None:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP

        config = load_config(None)
        config.data.max_range, config.data.deskew = self.max_range, self.deskew
        config.mapping.voxel_size = self.max_range / 100.0
        self._odometry = KissICP(config)

    def register(self, scan: Scan) -> np.ndarray:
        finite = np.isfinite(scan.xyz).all(1)
        xyz = scan.xyz[finite].astype(np.float64)
        times = np.zeros(len(xyz))
        if self.deskew and scan.time is not None and np.ptp(scan.time[finite]) > 0:
            t = scan.time[finite]
            times = (t - t.min()) / np.ptp(t)
        self._odometry.register_frame(xyz, times)
        return self._odometry.last_pose.copy()
