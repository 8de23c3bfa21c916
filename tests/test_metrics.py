"""KITTI relative errors and ATE against a literal devkit transcription and hand-computed drifts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from snowlo.runtime.metrics import absolute_trajectory_error, kitti_errors, umeyama_se3
from snowlo.sim.synthetic import se3


def devkit_literal(gt, est):
    """A line-by-line transcription of the KITTI devkit's evaluate_odometry (calcSequenceErrors)."""
    dist = [0.0]
    for i in range(1, len(gt)):
        dx = gt[i][:3, 3] - gt[i - 1][:3, 3]
        dist.append(dist[-1] + math.sqrt(float(dx @ dx)))
    t_errs, r_errs = [], []
    for first in range(0, len(gt), 10):
        for length in (100, 200, 300, 400, 500, 600, 700, 800):
            last = -1
            for i in range(first, len(dist)):
                if dist[i] > dist[first] + length:
                    last = i
                    break
            if last == -1:
                continue
            pose_delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            pose_delta_result = np.linalg.inv(est[first]) @ est[last]
            pose_error = np.linalg.inv(pose_delta_result) @ pose_delta_gt
            a, b, c = pose_error[0, 0], pose_error[1, 1], pose_error[2, 2]
            d = 0.5 * (a + b + c - 1.0)
            r_errs.append(math.acos(max(min(d, 1.0), -1.0)) / length)
            t_errs.append(math.sqrt(float(pose_error[:3, 3] @ pose_error[:3, 3])) / length)
    return 100 * sum(t_errs) / len(t_errs), 100 * 180 / math.pi * sum(r_errs) / len(r_errs)


def wiggly(n, rng):
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(
            poses[-1] @ se3(rx=rng.normal(0, 0.002), ry=rng.normal(0, 0.002), rz=rng.normal(0, 0.02), t=(rng.uniform(0.8, 1.4), rng.normal(0, 0.05), 0))
        )
    return np.stack(poses)


def test_kitti_errors_match_the_literal_devkit(rng):
    gt = wiggly(900, rng)
    noisy = [np.eye(4)]
    for a, b in zip(gt, gt[1:]):
        step = np.linalg.inv(a) @ b
        noisy.append(noisy[-1] @ step @ se3(rz=rng.normal(0, 0.002), t=rng.normal(0, 0.02, 3)))
    est = np.stack(noisy)
    t, r = kitti_errors(gt, est)
    want_t, want_r = devkit_literal(gt, est)
    assert t == pytest.approx(want_t, rel=1e-9) and r == pytest.approx(want_r, rel=1e-9)
    assert t > 0.1 and r > 0.01


def test_constant_translation_drift_by_hand():
    # gt: 1 m steps along x for 1000 frames; estimate: 1.01 m steps. Every devkit segment of nominal
    # length L ends at the first frame beyond it, L + 1 steps later, with error 0.01 (L + 1).
    n = 1000
    gt = np.stack([se3(t=(k, 0, 0)) for k in range(n)])
    est = np.stack([se3(t=(1.01 * k, 0, 0)) for k in range(n)])
    errs = [0.01 * (L + 1) / L for first in range(0, n, 10) for L in range(100, 900, 100) if first + L + 1 < n]
    t, r = kitti_errors(gt, est)
    assert t == pytest.approx(100 * np.mean(errs), rel=1e-9)
    assert t == pytest.approx(1.0, abs=0.02) and r == pytest.approx(0.0, abs=1e-6)


def test_constant_heading_drift_by_hand():
    # same straight gt; the estimate's heading drifts by delta per frame about its own origin
    n, delta = 1000, np.deg2rad(0.01)
    gt = np.stack([se3(t=(k, 0, 0)) for k in range(n)])
    est = np.stack([se3(rz=k * delta, t=(k, 0, 0)) for k in range(n)])
    r_errs = [(L + 1) * delta / L for first in range(0, n, 10) for L in range(100, 900, 100) if first + L + 1 < n]
    _, r = kitti_errors(gt, est)
    assert r == pytest.approx(np.mean(r_errs) * 180 / np.pi * 100, rel=1e-6)
    assert r == pytest.approx(1.0, rel=0.02)  # 0.01 deg per metre = 1 deg / 100 m


def test_short_trajectories_give_nan():
    gt = np.stack([se3(t=(k, 0, 0)) for k in range(50)])
    assert all(math.isnan(v) for v in kitti_errors(gt, gt))


def test_ate_after_se3_alignment(rng):
    gt = wiggly(200, rng)
    offset = se3(rz=0.7, t=(5, -3, 1))
    est = offset @ gt  # the same trajectory in another world frame: zero error after alignment
    assert absolute_trajectory_error(gt, est) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(umeyama_se3(est[:, :3, 3], gt[:, :3, 3]), np.linalg.inv(offset), atol=1e-9)
    shifted = est.copy()
    shifted[:, 2, 3] += np.where(np.arange(200) % 2, 0.1, -0.1)  # +-10 cm alternating in z
    assert absolute_trajectory_error(gt, shifted) == pytest.approx(0.1, rel=1e-3)


def test_poses_between_stamps_move_as_the_simulator_sweeps_and_the_truth_follows_each_poses_instant():
    from snowlo.runtime.poses import poses_at, truth_at_instants

    # a sensor turning at 30 deg/s about z while it moves along a straight line at 20 m/s: positions linear in time
    # and the rotation a constant rate, so any instant's pose is known exactly
    def pose(t):
        return se3(rz=math.radians(30.0) * t, t=(20.0 * t, 3.0 * t, 0.1 * t))

    stamps = np.array([0.0, 0.1, 0.2, 0.3])
    poses = np.stack([pose(t) for t in stamps])
    instants = np.array([0.0, 0.05, 0.17, 0.3, 0.35])  # the last one past the end: the last step goes on
    np.testing.assert_allclose(poses_at(poses, stamps, instants), np.stack([pose(t) for t in instants]), atol=1e-12)
    truth = truth_at_instants(poses, stamps, np.arange(4), np.array([0.05, 0.05, 0.05, 0.05]))
    np.testing.assert_allclose(truth, np.stack([pose(t + 0.05) for t in stamps]), atol=1e-12)
    assert truth_at_instants(poses, stamps, np.arange(1, 3), np.zeros(2)) is not poses  # no offset: the poses as they are
    np.testing.assert_array_equal(truth_at_instants(poses, stamps, np.arange(1, 3), np.zeros(2)), poses[1:3])
    with pytest.raises(ValueError, match="increasing stamps"):
        poses_at(poses, stamps[::-1], instants)
