"""Ground fit and ground alignment against planes and steps the test chose."""

from __future__ import annotations

import numpy as np
import pytest

from snowlo.runtime.ground import GroundAlignment, GroundFit, align_to_ground, fit_ground, ransac_plane, rotation_between
from snowlo.runtime.solver import euler_zyx_to_matrix, rotation_angle


def pose(yaw=0.0, pitch=0.0, roll=0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = euler_zyx_to_matrix(np.radians(roll), np.radians(pitch), np.radians(yaw))
    out[:3, 3] = t
    return out


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1, 1))))


@pytest.fixture()
def street(rng):
    """A road z = -1.73 + 0.03 x - 0.01 y (noise 2 cm), a sidewalk 0.15 m higher for y > 5, facades at y = +-9."""
    x, y = rng.uniform(-25, 25, 40000), rng.uniform(-9, 9, 40000)
    z = -1.73 + 0.03 * x - 0.01 * y + np.where(y > 5, 0.15, 0.0) + rng.normal(0, 0.02, len(x))
    fx, fz = rng.uniform(-25, 25, 8000), rng.uniform(-1.5, 8, 8000)
    facades = np.c_[fx, np.where(rng.random(8000) < 0.5, -9.0, 9.0), fz]
    truth = np.array([-0.03, 0.01, 1.0])
    return np.r_[np.c_[x, y, z], facades].astype(np.float32), truth / np.linalg.norm(truth), 1.73 / np.linalg.norm(truth)


def test_fit_ground_refines_ransac_to_the_road(street):
    points, normal, d = street
    ransac = fit_ground(points, GroundFit(refine_steps=0))
    refined = fit_ground(points)
    assert refined[2] > 0 and refined[3] > 0 and np.linalg.norm(refined[:3]) == pytest.approx(1.0)
    assert angle_deg(refined[:3], normal) < 0.05 and refined[3] == pytest.approx(d, abs=0.01)  # the road, not the sidewalk
    assert angle_deg(refined[:3], normal) <= angle_deg(ransac[:3], normal)


def test_fit_ground_is_the_same_every_time(street):
    # one scan, one plane: a plane that moved by 1e-6 between runs moved points across the ground band
    points, _, _ = street
    first = fit_ground(points)
    for _ in range(8):
        np.testing.assert_array_equal(fit_ground(points), first)


def test_ransac_plane_finds_the_plane_the_test_chose(rng):
    plane = np.array([0.6, 0.0, 0.8, 2.0])
    on = rng.normal(size=(600, 3)) * 5
    on -= np.outer(on @ plane[:3] + plane[3], plane[:3])  # project onto the plane
    points = np.r_[on, rng.uniform(-10, 10, (400, 3))]
    found, support = ransac_plane(points, 0.01, 50, np.random.default_rng(0))
    np.testing.assert_allclose(found, plane, atol=1e-9)
    assert 600 <= support < 620
    assert ransac_plane(np.zeros((5, 3)), 0.1, 10, np.random.default_rng(0)) == (None, 0)


def test_fit_ground_finds_none_without_a_floor(rng):
    wall = np.c_[rng.uniform(-10, 10, 3000), np.full(3000, 5.0), rng.uniform(-1, 5, 3000)].astype(np.float32)
    assert fit_ground(wall) is None
    assert fit_ground(np.zeros((2, 3), np.float32)) is None


def test_rotation_between_maps_a_onto_b(rng):
    for _ in range(5):
        a, b = rng.normal(size=3), rng.normal(size=3)
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        r = rotation_between(a, b)
        np.testing.assert_allclose(r @ a, b, atol=1e-12)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_array_equal(rotation_between(a, a), np.eye(3))


def planes_for(step: np.ndarray, n_t: np.ndarray, d_t: float) -> tuple[np.ndarray, np.ndarray]:
    """Source and target planes that ``step`` maps onto each other: n_s = R^T n_t, d_s = d_t + n_t . t."""
    n_s = step[:3, :3].T @ n_t
    return np.r_[n_s, d_t + n_t @ step[:3, 3]], np.r_[n_t, d_t]


def test_align_recovers_z_roll_pitch_and_keeps_x_y_yaw():
    truth = pose(yaw=4.0, pitch=0.3, roll=-0.2, t=(1.1, 0.2, 0.03))
    n_t = np.array([0.02, -0.01, 1.0]) / np.linalg.norm([0.02, -0.01, 1.0])
    source_plane, target_plane = planes_for(truth, n_t, 1.73)
    # a network error in the three weak directions only: about a horizontal axis, and along the normal
    tilt = pose(pitch=0.6, roll=-0.4)
    wrong = tilt @ truth
    wrong[:3, 3] += 0.12 * n_t
    aligned, changed = align_to_ground(wrong, source_plane, target_plane)
    assert changed
    np.testing.assert_allclose(aligned[:3, :3] @ source_plane[:3], target_plane[:3], atol=1e-12)  # R n_s = n_t
    assert n_t @ aligned[:3, 3] == pytest.approx(source_plane[3] - target_plane[3], abs=1e-12)
    assert np.degrees(rotation_angle(aligned[:3, :3].T @ truth[:3, :3])) < 0.02
    np.testing.assert_allclose(aligned[:3, 3], truth[:3, 3], atol=2e-3)


def test_align_leaves_the_step_when_it_cannot_trust_the_planes():
    truth = pose(yaw=2.0, t=(1.0, 0.0, 0.0))
    source_plane, target_plane = planes_for(truth, np.array([0.0, 0.0, 1.0]), 1.73)
    far_off = pose(pitch=5.0) @ truth  # 5 deg > the 3 deg limit: not the same ground
    assert align_to_ground(far_off, source_plane, target_plane) == (far_off, False)
    lifted = truth.copy()
    lifted[2, 3] += 0.8
    assert align_to_ground(lifted, source_plane, target_plane, GroundAlignment(max_translation_m=0.5))[1] is False
    assert align_to_ground(truth, None, target_plane) == (truth, False)


def test_the_gate_after_the_refinement_takes_only_what_flat_ground_can_correct():
    truth = pose(yaw=2.0, t=(1.0, 0.0, 0.0))
    source_plane, target_plane = planes_for(truth, np.array([0.0, 0.0, 1.0]), 1.73)
    gate = GroundAlignment.after_refinement()
    slightly = pose(pitch=0.05) @ truth  # what is left after the refinement on flat ground: corrected
    aligned, changed = align_to_ground(slightly, source_plane, target_plane, gate)
    assert changed and np.degrees(rotation_angle(aligned[:3, :3].T @ truth[:3, :3])) < 1e-6
    tilted = pose(pitch=0.8) @ truth  # two patches of rolling ground 0.8 deg apart: not the same plane
    assert align_to_ground(tilted, source_plane, target_plane, gate) == (tilted, False)
    assert align_to_ground(tilted, source_plane, target_plane)[1]  # the network's gate (3 deg) would take it


def test_simulated_scans_ground_planes_agree_with_ground_truth():
    """Two scans of the simulator: the ground-truth step is (nearly) a fixed point of the alignment,
    and a step wrong in z, roll and pitch is brought back to it."""
    from snowlo.runtime.io import Scan
    from snowlo.runtime.preprocess import preprocess
    from snowlo.sim.simulator import SimConfig, Simulator

    sim = Simulator(SimConfig(frames=2, snow="heavy", seed=3))
    planes = [preprocess(Scan(p[:, :3], p[:, 3]), 4096).ground_plane for p, _ in map(sim.scan, range(2))]
    truth = np.linalg.inv(sim.poses[0]) @ sim.poses[1]  # scan 1 into scan 0's frame
    kept, changed = align_to_ground(truth, planes[1], planes[0])
    assert changed and np.degrees(rotation_angle(kept[:3, :3].T @ truth[:3, :3])) < 0.05
    np.testing.assert_allclose(kept[:3, 3], truth[:3, 3], atol=0.01)
    wrong = pose(pitch=0.8, roll=0.5) @ truth
    wrong[2, 3] += 0.15
    fixed, _ = align_to_ground(wrong, planes[1], planes[0])
    assert np.degrees(rotation_angle(fixed[:3, :3].T @ truth[:3, :3])) < 0.05
    np.testing.assert_allclose(fixed[:3, 3], truth[:3, 3], atol=0.01)
