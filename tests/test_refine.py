"""runtime/refine.py: the point-to-plane refinement recovers a transform the test chose, on its real nearest-neighbour index."""

from __future__ import annotations

import numpy as np
import pytest

from snowlo.runtime.nearest import NearestIndex
from snowlo.runtime.refine import Refinement, motion_at_10m, refine_clouds, refine_from_starts, refine_step, refinement_cloud
from snowlo.runtime.solver import rotation_angle, transform_points

from .conftest import se3


def planes(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n points on five planes (a sloped floor, three walls, a slanted wall) with exact normals: every
    degree of freedom is pinned and the point-to-plane residual is exactly 0 at the true pose."""
    specs = [  # (point on plane, two in-plane axes, extent)
        (np.array([0.0, 0.0, -1.7]), np.array([1.0, 0.0, 0.02]), np.array([0.0, 1.0, 0.0]), 25.0),
        (np.array([0.0, 8.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 20.0),
        (np.array([0.0, -9.0, 0.0]), np.array([np.cos(0.15), np.sin(0.15), 0.0]), np.array([0.0, 0.0, 1.0]), 20.0),
        (np.array([18.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), 8.0),
        (np.array([-15.0, 0.0, 1.0]), np.array([0.3, 1.0, 0.0]), np.array([0.0, 0.2, 1.0]), 6.0),
    ]
    points, normals = [], []
    for (origin, u, v, extent), count in zip(specs, rng.multinomial(n, [0.3, 0.2, 0.2, 0.15, 0.15])):
        u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
        normal = np.cross(u, v)
        a, b = rng.uniform(-extent, extent, (2, count))
        points.append(origin + a[:, None] * u + b[:, None] * v)
        normals.append(np.tile(normal / np.linalg.norm(normal), (count, 1)))
    return np.concatenate(points), np.concatenate(normals)


def pair(true: np.ndarray, rng: np.random.Generator, n: int = 8192):
    """Target points (world = target frame) and an independent sample seen from the source pose ``true``."""
    target, target_normals = planes(n, rng)
    world, _ = planes(n, rng)
    source = transform_points(np.linalg.inv(true), world)  # so that true @ source = world
    return source, target, target_normals


def errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(a) @ b
    return float(np.linalg.norm(d[:3, 3])), float(rotation_angle(d[:3, :3]))


def test_refinement_recovers_the_chosen_transform_from_a_perturbed_start():
    rng = np.random.default_rng(0)
    true = se3(rx=0.01, ry=-0.02, rz=0.08, t=(1.2, -0.3, 0.05))
    source, target, normals = pair(true, rng)
    start = se3(rz=0.02, t=(0.25, 0.2, -0.1)) @ true  # 25-30 cm and ~1 degree off
    assert errors(start, true)[0] > 0.2
    out = refine_step(source, np.ones(len(source)), target, normals, NearestIndex(target, 1.0), start, Refinement(max_iterations=30))
    dt, dr = errors(out.pose, true)
    assert dt < 2e-3 and dr < 2e-4, (dt, dr, out.iterations)
    assert 1 < out.iterations < 30 and out.inlier_fraction > 0.95
    # exact planes: at the true pose the source points beyond the target's extent cost 1 each, and
    # little else does (a few neighbours across a corner, on the other plane)
    assert 1.0 - out.inlier_fraction <= out.cost < 1.0 - out.inlier_fraction + 0.02
    wrong = refine_step(source, np.ones(len(source)), target, normals, NearestIndex(target, 1.0), start, Refinement(max_iterations=1))
    assert wrong.cost > out.cost + 0.005, (wrong.cost, out.cost)  # one iteration from 30 cm off: what Odometry's choice of start compares


def test_the_kernel_keeps_outliers_from_pulling_and_zero_weights_are_never_used():
    rng = np.random.default_rng(1)
    true = se3(rz=0.05, t=(0.9, 0.1, 0.0))
    source, target, normals = pair(true, rng)
    # a third as many again of snow-like clutter near the surfaces, all with weight 1
    clutter = source[rng.integers(0, len(source), len(source) // 3)] + rng.normal(0, 0.4, (len(source) // 3, 3))
    cluttered = np.concatenate([source, clutter])
    start, index = se3(t=(0.1, -0.1, 0.0)) @ true, NearestIndex(target, 1.0)
    robust = refine_step(cluttered, np.ones(len(cluttered)), target, normals, index, start, Refinement(max_iterations=30))
    plain = refine_step(cluttered, np.ones(len(cluttered)), target, normals, index, start, Refinement(max_iterations=30, kernel_m=1e3))
    assert errors(robust.pose, true)[0] < 5e-3
    assert errors(plain.pose, true)[0] > 2 * errors(robust.pose, true)[0]  # without the kernel the clutter pulls
    # the same clutter at weight 0 (what the intensity mask does to snow): as if it were not there
    masked = refine_step(cluttered, np.r_[np.ones(len(source)), np.zeros(len(clutter))], target, normals, index, start)
    clean = refine_step(source, np.ones(len(source)), target, normals, index, start)
    np.testing.assert_allclose(masked.pose, clean.pose, atol=1e-10)


def test_weights_scale_free_and_nothing_to_refine_keeps_the_start():
    rng = np.random.default_rng(2)
    true = se3(rz=0.03, t=(0.5, 0.0, 0.0))
    source, target, normals = pair(true, rng, 4096)
    index, start = NearestIndex(target, 1.0), se3(t=(0.05, 0.0, 0.0)) @ true
    w = rng.uniform(0.1, 1.0, len(source))
    a = refine_step(source, w, target, normals, index, start)
    b = refine_step(source, w * 1e-6, target, normals, index, start)  # a network whose weights all shrank
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)
    none = refine_step(source, np.zeros(len(source)), target, normals, index, start)
    assert none.iterations == 0 and np.array_equal(none.pose, start)
    far = refine_step(source, w, target, normals, index, se3(t=(50.0, 0.0, 0.0)))  # no neighbour within 1 m
    np.testing.assert_array_equal(far.pose, se3(t=(50.0, 0.0, 0.0)))
    assert far.inlier_fraction == 0.0 and far.cost == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    "bad",
    [dict(max_iterations=0), dict(max_distance_m=0.0), dict(kernel_m=-1.0), dict(min_update_m=-1.0), dict(voxel_m=0.0), dict(min_spread=1.5)]
    + [dict(normal_max_nn=2), dict(starts="random"), dict(same_start_m=-1.0), dict(coarse_distance_m=0.0), dict(coarse_kernel_m=0.0)]
    + [dict(coarse_iterations=0), dict(map_scans=0), dict(map_ground_band_m=0.0)],
)
def test_bad_refinement_settings_are_refused(bad):
    with pytest.raises(ValueError, match="Refinement"):
        Refinement(**bad)
    with pytest.raises(ValueError, match="3 source points but 2 weights"):
        refine_step(np.zeros((3, 3)), np.ones(2), np.zeros((3, 3)), np.zeros((3, 3)), NearestIndex(np.zeros((3, 3)), 1.0), np.eye(4))


def test_refinement_cloud_keeps_planar_voxels_and_drops_lines_masked_far_and_nan_points():
    rng = np.random.default_rng(4)
    # a dense floor patch at z = -1.7 (a plane), one sparse ring far out (a line: 2 m from the floor
    # patch, its voxels see only each other), a dim patch the mask drops, a patch beyond range, NaNs
    floor = np.c_[rng.uniform(2, 12, (20000, 2)), np.full(20000, -1.7)]
    angle = rng.uniform(0, 0.5, 3000)
    ring = np.c_[25 * np.cos(angle), 25 * np.sin(angle), np.full(3000, -1.7)]
    dim = np.c_[rng.uniform(-12, -2, (5000, 2)), np.full(5000, -1.7)]
    far = np.c_[rng.uniform(70, 80, (5000, 2)), np.full(5000, -1.7)]
    xyz = np.concatenate([floor, ring, dim, far, np.full((10, 3), np.nan)]).astype(np.float32)
    intensity = np.r_[np.full(23000, 0.5), np.full(5000, 0.001), np.full(5010, 0.5)].astype(np.float32)
    cloud = refinement_cloud(xyz, intensity, Refinement(), mask_ratio=0.01)
    assert len(cloud.xyz) > 300 and np.isfinite(cloud.xyz).all()
    assert (cloud.xyz[:, 0] > 1.5).all() and (cloud.xyz[:, 0] < 12.5).all()  # the floor patch only
    np.testing.assert_allclose(cloud.normals, np.tile([0.0, 0.0, 1.0], (len(cloud.xyz), 1)), atol=1e-3)  # up, towards the sensor
    with_ring = refinement_cloud(xyz, intensity, Refinement(min_spread=0.0), mask_ratio=0.01)
    assert (with_ring.xyz[:, 0] > 20).sum() > 5  # the ring's voxels, kept when lines are allowed
    unmasked = refinement_cloud(xyz, intensity, Refinement(), mask_ratio=None)
    assert (unmasked.xyz[:, 0] < -1.5).sum() > 100  # the dim patch, kept without the mask
    empty = refinement_cloud(xyz[:3], None, Refinement())
    assert len(empty.xyz) == 0 and empty.index is None
    start = se3(t=(1.0, 0.0, 0.0))
    kept = refine_clouds(empty, cloud, start)
    assert kept.iterations == 0 and np.array_equal(kept.pose, start)


def test_a_second_start_that_ends_in_a_known_basin_gets_no_coarse_pass():
    """Two starts near the truth end in one basin: the second's fine pass is run, its coarse pass is not (the first
    start's found that basin), and the pose is the one every start's coarse pass gives. A second start far off
    (the identity, 1.65 m short: its fine pass settles elsewhere) still gets its coarse pass."""
    from snowlo.sim.simulator import SimConfig, Simulator

    sim = Simulator(SimConfig(frames=3, seed=6, snow="heavy"))
    (a, _), (b, _) = sim.scan(0), sim.scan(2)
    truth = np.linalg.inv(sim.poses[0]) @ sim.poses[2]
    source, target = (refinement_cloud(s[:, :3], s[:, 3], Refinement(), mask_ratio=0.01) for s in (b, a))
    near, nearer = se3(rz=0.005, t=(0.1, 0.05, 0.0)) @ truth, se3(rz=-0.003, t=(-0.08, 0.0, 0.02)) @ truth
    known = refine_from_starts(source, target, [near, nearer], Refinement())
    every = refine_from_starts(source, target, [near, nearer], Refinement(coarse_from_known_basins=True))
    first, second_fine = refine_clouds(source, target, near), refine_clouds(source, target, nearer, Refinement(coarse_distance_m=None))
    assert known.iterations == first.iterations + second_fine.iterations < every.iterations
    assert known.pose == pytest.approx(every.pose, abs=1e-3)
    assert errors(known.pose, truth)[0] < 0.03
    lost_fine = refine_clouds(source, target, np.eye(4), Refinement(coarse_distance_m=None))
    assert errors(lost_fine.pose, truth)[0] > 0.5  # the identity's fine pass alone: another basin
    with_lost = refine_from_starts(source, target, [near, np.eye(4)], Refinement())
    assert with_lost.iterations > first.iterations + lost_fine.iterations  # its coarse pass ran
    assert errors(with_lost.pose, truth)[0] < 0.03


def test_refine_clouds_recovers_the_simulated_motion_between_two_scans():
    """Two scans of the simulator (a real beam pattern, the ground and snow) against its own poses."""
    from snowlo.sim.simulator import SimConfig, Simulator

    sim = Simulator(SimConfig(frames=3, seed=5, snow="heavy"))
    (a, _), (b, _) = sim.scan(0), sim.scan(2)
    truth = np.linalg.inv(sim.poses[0]) @ sim.poses[2]  # scan 2 into scan 0's frame, ~2 m
    clouds = [refinement_cloud(s[:, :3], s[:, 3], Refinement(), mask_ratio=0.01) for s in (a, b)]
    start = se3(rz=0.01, t=(0.3, -0.2, 0.05)) @ truth
    out = refine_clouds(clouds[1], clouds[0], start, Refinement(max_iterations=30))
    dt, dr = errors(out.pose, truth)
    assert dt < 0.03 and np.degrees(dr) < 0.1, (dt, np.degrees(dr), out.iterations)
    assert errors(start, truth)[0] > 10 * dt


def test_the_coarse_pass_finds_a_basin_the_fine_pass_misses_from_a_start_far_off():
    """Scans 0 and 2 of a simulated street (1.65 m apart) from the identity, as a lost prior would start:
    the fine pass alone settles 1.8 m off; with the coarse pass the step is found, at a lower cost."""
    from snowlo.sim.simulator import SimConfig, Simulator

    sim = Simulator(SimConfig(frames=3, seed=6, snow="heavy"))
    (a, _), (b, _) = sim.scan(0), sim.scan(2)
    truth = np.linalg.inv(sim.poses[0]) @ sim.poses[2]
    clouds = [refinement_cloud(s[:, :3], s[:, 3], Refinement(), mask_ratio=0.01) for s in (a, b)]
    fine = refine_clouds(clouds[1], clouds[0], np.eye(4), Refinement(coarse_distance_m=None))
    both = refine_clouds(clouds[1], clouds[0], np.eye(4), Refinement())
    assert errors(np.eye(4), truth)[0] > 1.5
    assert errors(fine.pose, truth)[0] > 0.5, errors(fine.pose, truth)
    dt, dr = errors(both.pose, truth)
    assert dt < 0.03 and np.degrees(dr) < 0.1, (dt, np.degrees(dr))
    assert both.cost < fine.cost and both.iterations > fine.iterations  # the passes' iterations all count
    # from a start in the right basin the coarse pass ends where the fine one does: the fine result stands
    near = se3(rz=0.005, t=(0.1, 0.05, 0.0)) @ truth
    assert refine_clouds(clouds[1], clouds[0], near, Refinement()).pose == pytest.approx(
        refine_clouds(clouds[1], clouds[0], near, Refinement(coarse_distance_m=None)).pose, abs=1e-3
    )


def test_odometry_refines_each_streamed_step_toward_the_simulated_motion(exported_small):
    """The small test model's scene flow is wild (scaled x30): its steps are far off, and the deployed
    step, refined from the network's step or (guard) from the prior, follows the simulator's poses."""
    from snowlo.runtime.io import Scan
    from snowlo.runtime.odometry import Odometry
    from snowlo.sim.simulator import SimConfig, Simulator

    _, model_dir = exported_small
    sim = Simulator(SimConfig(frames=5, seed=3, snow="none"))
    scans = [Scan(points[:, :3], points[:, 3]) for points, _ in map(sim.scan, range(5))]
    truth = [np.linalg.inv(sim.poses[i]) @ sim.poses[i + 1] for i in range(4)]
    refined, plain = Odometry(model_dir, threads=1), Odometry(model_dir, threads=1, refinement=None)
    steps = {"refined": [], "plain": [], "network": []}
    for scan in scans:
        refined.register(scan), plain.register(scan)
        if refined.last.step is not None:
            assert refined.last.refined is not None and refined.last.refine_iterations >= 1 and plain.last.refined is None
            steps["refined"].append(refined.last.step), steps["plain"].append(plain.last.step), steps["network"].append(refined.last.raw)
    err = {k: max(errors(s, t)[0] for s, t in zip(v, truth)) for k, v in steps.items()}
    assert err["refined"] < 0.05, err  # 5 cm per step against ~1 m of motion
    assert err["network"] > 4 * err["refined"], err
    # the pair API refines too: estimate() is the first streamed step, ground-aligned
    np.testing.assert_allclose(refined.estimate(scans[1], scans[0]), steps["refined"][0], atol=1e-9)
    # the cloud that prepare() builds on its second thread is the scan's own refinement cloud
    mask_ratio = refined.config.mask_ratio if refined.config.use_mask else None
    built, direct = refined.prepare(scans[2]).refinement_cloud, refinement_cloud(scans[2].xyz, scans[2].intensity, refined.refinement, mask_ratio)
    np.testing.assert_array_equal(built.xyz, direct.xyz), np.testing.assert_array_equal(built.normals, direct.normals)


def test_motion_at_10m_is_translation_plus_the_arc_at_10m():
    step = se3(rz=0.002, t=(0.03, -0.04, 0.0))
    assert motion_at_10m(step) == pytest.approx(0.05 + 10 * 0.002, rel=1e-9)


def test_two_starts_this_close_are_refined_once(exported_small):
    """``same_start_m``: where the network's step and the prior agree, one start (the network's);
    where they do not, both; ``starts`` chooses otherwise."""
    from snowlo.runtime.odometry import Odometry

    _, model_dir = exported_small
    prior = se3(rz=0.01, t=(1.0, 0.1, 0.0))
    close, apart = prior @ se3(t=(0.02, 0.0, 0.0)), prior @ se3(t=(0.5, 0.0, 0.0))
    both = Odometry(model_dir, threads=1)
    assert {name: s is close for name, s in both._starts(close, prior).items()} == {"network": True}
    assert {name: s is apart for name, s in both._starts(apart, prior).items()} == {"network": True, "prior": False}
    assert list(Odometry(model_dir, threads=1, refinement=Refinement(same_start_m=0.0))._starts(close, prior)) == ["network", "prior"]
    only_prior = Odometry(model_dir, threads=1, refinement=Refinement(starts="prior"))._starts(close, prior)
    assert {name: s is prior for name, s in only_prior.items()} == {"prior": True}


def test_the_kernel_sums_the_literal_equations_the_same_on_any_number_of_threads():
    from snowlo.runtime._kernels import refine_equations_kernel
    from snowlo.runtime.threads import kernel_threads

    rng = np.random.default_rng(4)
    true = se3(rx=0.01, rz=0.05, t=(0.8, 0.1, 0.0))
    source, target, normals = pair(true, rng, n=3000)
    start, k2 = se3(rz=0.01, t=(0.1, -0.05, 0.02)) @ true, 0.3**2
    index = NearestIndex(target, 1.0)
    sorted_normals = np.ascontiguousarray(normals[index.order], dtype=np.float32)
    args = (source, np.ones(len(source)), start, index.points, sorted_normals, index.cell_start, index.origin, index.cell, index.dims, 1.0, k2)
    with kernel_threads(1):
        one = refine_equations_kernel(*args)
    with kernel_threads(2):
        two = refine_equations_kernel(*args)
    assert all(np.array_equal(x, y) for x, y in zip(one, two))  # fixed spans, summed in order: bit for bit
    # the literal sums: brute-force nearest target point, residual along its normal, Geman-McClure weight
    warped = transform_points(start, source)
    distance = np.linalg.norm(warped[:, None, :] - target[None, :, :], axis=2)
    nearest = distance.argmin(axis=1)
    near = distance[np.arange(len(warped)), nearest] < 1.0
    n, q, p = normals[nearest][near], target[nearest][near], warped[near]
    residual = np.einsum("ij,ij->i", n, p - q)
    weight = (k2 / (k2 + residual**2)) ** 2
    h = np.hstack([np.cross(p, n), n])
    a, b, cost, count = one
    assert count == near.sum()
    literal_a, literal_b = (h * weight[:, None]).T @ h, -(h * (weight * residual)[:, None]).sum(axis=0)
    # the kernel's target points and normals are float32: agreement to their precision, of the largest entry
    np.testing.assert_allclose(a, literal_a, rtol=1e-5, atol=1e-6 * np.abs(literal_a).max())
    np.testing.assert_allclose(b, literal_b, rtol=1e-5, atol=1e-6 * np.abs(literal_b).max())
    assert cost == pytest.approx((~near).sum() + np.sum(residual**2 / (k2 + residual**2)), rel=1e-6)


def test_fit_at_scores_a_pose_as_the_refinement_scores_its_end():
    """refine.fit_at at a refined end is that end's cost and inlier fraction; the true step of two simulated scans
    costs less than the step 1 m short; no target: cost 1, nothing matched."""
    from snowlo.runtime.refine import RefinementCloud, fit_at
    from snowlo.sim.simulator import SimConfig, Simulator

    sim = Simulator(SimConfig(frames=3, seed=5, snow="heavy"))
    (a, _), (b, _) = sim.scan(0), sim.scan(2)
    truth = np.linalg.inv(sim.poses[0]) @ sim.poses[2]
    source, target = (refinement_cloud(s[:, :3], s[:, 3], Refinement(), mask_ratio=0.01) for s in (b, a))
    end = refine_clouds(source, target, se3(rz=0.01, t=(0.3, -0.2, 0.05)) @ truth)
    assert fit_at(source, target, end.pose) == pytest.approx((end.cost, end.inlier_fraction), rel=1e-12)
    short = truth.copy()
    short[:3, 3] -= truth[:3, 3] / np.linalg.norm(truth[:3, 3])
    assert 2 * fit_at(source, target, truth)[0] < fit_at(source, target, short)[0] < 1.0
    nothing = RefinementCloud(np.empty((0, 3), np.float32), np.empty((0, 3), np.float32), None)
    assert fit_at(source, nothing, truth) == (1.0, 0.0)


def test_a_small_scene_scales_the_refinement_and_an_outdoor_one_keeps_a_cars_lengths():
    # the 90th-percentile range of a room's scan (4 m x 4 m box: ~2.6 m) scales every length by it / 12 m,
    # no lower than min_scale; a street's (points out to 40 m) keeps the defaults, the same object
    rng = np.random.default_rng(3)
    room = rng.uniform(-3.0, 3.0, size=(20000, 3))
    street = rng.uniform(-40.0, 40.0, size=(20000, 3))
    config = Refinement()
    assert config.for_scene(np.einsum("ij,ij->i", street, street)) is config
    range2 = np.einsum("ij,ij->i", room, room)
    expected = max(np.sort(np.sqrt(range2))[int(0.9 * (len(range2) - 1))] / 12.0, config.min_scale)
    scaled = config.for_scene(range2)
    assert scaled.voxel_m == pytest.approx(0.5 * expected, rel=1e-3) and scaled.max_distance_m == pytest.approx(expected, rel=1e-3)
    assert scaled.coarse_distance_m == pytest.approx(2.0 * expected, rel=1e-3) and scaled.kernel_m == pytest.approx(0.3 * expected, rel=1e-3)
    assert scaled.range_m == config.range_m and scaled.max_iterations == config.max_iterations  # only lengths of the scene
    tiny = config.for_scene(range2 / 100.0)
    assert tiny.voxel_m == pytest.approx(0.5 * config.min_scale)  # bounded below
    assert Refinement(scale_reference_m=None).for_scene(range2).voxel_m == 0.5
    cloud = refinement_cloud(room, None, config)  # the cloud is built, and refined, at its own scale
    assert cloud.settings.voxel_m == pytest.approx(scaled.voxel_m, rel=0.02) and cloud.index.cell == pytest.approx(cloud.settings.max_distance_m)
    with pytest.raises(ValueError, match="min_scale"):
        Refinement(min_scale=0.0)
