"""The streaming plausibility guard: steps the test chose, accepted or replaced for the stated reason."""

from __future__ import annotations

import numpy as np
import pytest

from snowlo.runtime.motion_guard import MotionGuard, MotionLimits
from snowlo.runtime.solver import euler_zyx_to_matrix


def step(tx: float, yaw_deg: float = 0.0) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = euler_zyx_to_matrix(0.0, 0.0, np.radians(yaw_deg))
    t[0, 3] = tx
    return t


def test_plausible_steps_pass_unchanged():
    guard = MotionGuard()
    for s in (step(1.0), step(1.3, 2.0), step(1.1, -0.5), step(0.4, 0.5)):
        used, reason = guard.check(s)
        assert reason is None and used is s


@pytest.mark.parametrize(
    "wild, words",
    [
        (step(7700.0), "translation 7.7e+03 m > 5 m"),
        (step(1.0, 45.0), "rotation 45 deg > 20 deg"),
        (step(2.5), "translation change 1.5 m > 1 m"),
        (step(1.0, 4.0), "rotation change 4 deg > 3 deg"),
        (np.full((4, 4), np.nan), "non-finite pose"),
    ],
)
def test_an_implausible_step_becomes_the_previous_one(wild, words):
    guard = MotionGuard()
    guard.check(step(1.0))
    guard.check(step(1.0))  # agrees with the first: from here on the change limits apply
    used, reason = guard.check(wild)
    assert reason == words
    np.testing.assert_array_equal(used, step(1.0))
    used, reason = guard.check(step(1.1))  # the next plausible step is compared with the last accepted one
    assert reason is None and used[0, 3] == 1.1


def test_first_step_implausible_gives_identity():
    used, reason = MotionGuard().check(step(100.0))
    assert reason.startswith("translation") and np.array_equal(used, np.eye(4))


def test_guard_does_not_lock_onto_an_old_motion():
    guard = MotionGuard(MotionLimits(max_consecutive=3))
    guard.check(step(0.2))
    guard.check(step(0.2))  # confirmed
    reasons = [guard.check(step(2.0))[1] for _ in range(4)]  # a real jump in speed (a dropped scan, say)
    assert [r is not None for r in reasons] == [True, True, True, False]
    assert guard.check(step(2.1))[1] is None  # compared with the newly accepted 2.0 m step


@pytest.mark.parametrize("mode", ["first", "always"])
def test_a_first_step_that_nothing_confirmed_does_not_hold_the_speed(mode):
    """At speed, the first step of a stream (no prior) can end near zero motion; the true steps after
    it are then no "translation change" until a step has agreed with the one before it."""
    guard = MotionGuard(MotionLimits(confirmed_reference=mode))
    assert guard.check(step(0.05))[1] is None  # the first step: wrong, but nothing to judge it by
    used, reason = guard.check(step(2.4))  # the true speed: 2.35 m from an unconfirmed step
    assert reason is None and used[0, 3] == 2.4
    assert guard.check(step(2.35))[1] is None  # agrees with 2.4: the reference is confirmed
    used, reason = guard.check(step(0.05))  # a fall back into the zero-motion basin is now caught
    assert reason == "translation change 2.3 m > 1 m" and used[0, 3] == 2.35
    assert guard.check(step(1e4))[1].startswith("translation 1e+04 m")  # the absolute limits hold throughout
    before = MotionGuard(MotionLimits(confirmed_reference="never"))  # the guard before: the first step is the reference
    before.check(step(0.05))
    used, reason = before.check(step(2.4))
    assert reason == "translation change 2.35 m > 1 m" and used[0, 3] == 0.05


@pytest.mark.parametrize("mode", ["first", "always"])
def test_an_unconfirmed_reference_after_a_replacement_streak(mode):
    """Mode "first" relaxes the change limits only at the start of a stream, until a step is confirmed;
    "always" also after a streak of max_consecutive replacements ends in an unconfirmed step."""
    guard = MotionGuard(MotionLimits(confirmed_reference=mode, max_consecutive=2))
    assert guard.check(step(0.05))[1] is None
    assert guard.check(step(2.4))[1] is None  # nothing confirmed yet: no change limit, in both modes
    assert guard.check(step(2.35))[1] is None  # confirmed
    assert [guard.check(step(0.05))[1] is not None for _ in range(3)] == [True, True, False]  # accepted after 2: unconfirmed
    used, reason = guard.check(step(2.4))
    if mode == "first":  # the stream has had a confirmed step: judged against the accepted 0.05 m step
        assert reason == "translation change 2.35 m > 1 m" and used[0, 3] == 0.05
    else:
        assert reason is None and used[0, 3] == 2.4
    guard.reset()  # a new stream starts unconfirmed again
    guard.check(step(0.05))
    assert guard.check(step(2.4))[1] is None


def test_confirmed_reference_names_its_modes():
    with pytest.raises(ValueError, match="confirmed_reference must be 'first', 'never' or 'always', got True"):
        MotionLimits(confirmed_reference=True)
    assert MotionLimits.for_frame_rate(5.0).confirmed_reference == MotionLimits().confirmed_reference == "first"


def test_an_absolute_limit_holds_against_an_unconfirmed_step():
    guard = MotionGuard(MotionLimits(confirmed_reference="always"))
    guard.check(step(1.0))
    used, reason = guard.check(step(1.0, 45.0))
    assert reason == "rotation 45 deg > 20 deg" and used[0, 3] == 1.0


def test_odometry_applies_the_guard_and_says_why(exported_small, tmp_path):
    from snowlo.runtime.io import Scan
    from snowlo.runtime.odometry import Odometry
    from snowlo.sim.simulator import SimConfig, Simulator

    _, model_dir = exported_small
    sim = Simulator(SimConfig(frames=3, seed=4))
    scans = [Scan(points[:, :3], points[:, 3]) for points, _ in map(sim.scan, range(3))]
    free = Odometry(model_dir, threads=1, motion_limits=None, ground_alignment=None)
    raw = [free.register(s) for s in scans]
    assert free.last.replaced is None and not np.allclose(raw[1], np.eye(4), atol=1e-4)  # the network moves
    strict = Odometry(model_dir, threads=1, motion_limits=MotionLimits(max_translation_m=1e-6), ground_alignment=None)
    guarded = [strict.register(s) for s in scans]
    assert strict.last.replaced.startswith("translation") and "> 1e-06 m" in strict.last.replaced
    np.testing.assert_array_equal(guarded[2], np.eye(4))  # every step replaced, none accepted before: identity
    strict.reset()
    assert strict.last.replaced is None


def test_replaying_the_network_steps_gives_the_streamed_poses(exported_small):
    """compare_methods replays one network run through other post-processing settings; that replay
    must be what streaming with those settings gives."""
    from snowlo.runtime.io import Scan
    from snowlo.runtime.odometry import Odometry
    from snowlo.runtime.steps import StepPostprocess
    from snowlo.sim.simulator import SimConfig, Simulator

    _, model_dir = exported_small
    sim = Simulator(SimConfig(frames=4, seed=8))
    scans = [Scan(points[:, :3], points[:, 3]) for points, _ in map(sim.scan, range(4))]
    tight = MotionLimits(max_translation_change_m=0.05)  # so that the guard has work to do
    # the refinement needs the frames, not only the network's step: compare_methods streams every row with it
    streamed = Odometry(model_dir, threads=1, motion_limits=tight, refinement=None)
    poses = [streamed.register(s) for s in scans]
    recorder = Odometry(model_dir, threads=1, motion_limits=None, ground_alignment=None, refinement=None)
    records = []
    for s in scans:
        recorder.register(s)
        records.append(recorder.last)
    post = StepPostprocess(motion_limits=tight)
    world = np.eye(4)
    for pose, record in zip(poses[1:], records[1:]):
        world = world @ post(record.raw, *record.planes).step
        np.testing.assert_allclose(world, pose, atol=1e-12)


def test_the_scans_can_overrule_a_change_limit_but_not_an_absolute_one():
    """A step over the translation change limit is kept where its replacement (the previous accepted step) fits the
    scans ``overrule_fit_ratio`` times worse and matches no more of their points; a rotation change or an absolute
    limit holds regardless."""
    asked = []

    def scans(fits: dict[float, tuple[float, float]]):  # (cost, fraction matched) by the step's translation
        def fit(pose):
            asked.append(pose[0, 3])
            return fits[pose[0, 3]]

        return fit

    guard = MotionGuard()
    guard.check(step(1.0))
    guard.check(step(1.0))  # confirmed
    for worse_fit in ({2.5: (0.04, 0.95), 1.0: (0.05, 0.90)}, {2.5: (0.04, 0.90), 1.0: (0.09, 0.95)}):  # not 1.5x; fewer matched
        used, reason = guard.check(step(2.5), scans(worse_fit))
        assert reason == "translation change 1.5 m > 1 m" and used[0, 3] == 1.0 and guard.overruled is None
    used, reason = guard.check(step(2.5), scans({2.5: (0.04, 0.95), 1.0: (0.06, 0.95)}))
    assert reason is None and used[0, 3] == 2.5 and guard.overruled == "translation change 1.5 m > 1 m"
    assert sorted(set(asked)) == [1.0, 2.5]  # the step and its replacement
    assert guard.check(step(2.6))[1] is None and guard.overruled is None  # judged against the kept step
    turn = step(2.6, 4.0)  # a rotation change is never overruled
    used, reason = guard.check(turn, lambda pose: (0.0, 1.0) if pose is turn else (1.0, 0.0))
    assert reason == "rotation change 4 deg > 3 deg" and guard.overruled is None
    asked.clear()
    used, reason = guard.check(step(7700.0), scans({}))
    assert reason.startswith("translation 7.7e+03") and not asked and guard.overruled is None
    never = MotionGuard(MotionLimits(overrule_fit_ratio=None))
    never.check(step(1.0))
    never.check(step(1.0))
    assert never.check(step(2.5), scans({2.5: (0.0, 1.0), 1.0: (1.0, 0.0)}))[1] == "translation change 1.5 m > 1 m"
    with pytest.raises(ValueError, match="overrule_fit_ratio"):
        MotionLimits(overrule_fit_ratio=0.5)


def test_a_true_step_that_fits_outweighs_a_wrong_speed_and_a_wrong_step_does_not():
    """Two simulated scans 1.65 m apart, their refinement clouds and refine.fit_at as the fit: after a wrong speed
    (0.3 m steps) the true step breaks the change limit and is kept by its fit; after the true speed a step 1.2 m
    off breaks it and is replaced."""
    from functools import partial

    from snowlo.runtime.refine import Refinement, fit_at, refinement_cloud
    from snowlo.runtime.steps import StepPostprocess
    from snowlo.sim.simulator import SimConfig, Simulator

    sim = Simulator(SimConfig(frames=3, seed=6, snow="heavy"))
    (a, _), (b, _) = sim.scan(0), sim.scan(2)
    truth = np.linalg.inv(sim.poses[0]) @ sim.poses[2]
    source, target = (refinement_cloud(s[:, :3], s[:, 3], Refinement(), mask_ratio=0.01) for s in (b, a))
    fit = partial(fit_at, source, target)
    wrong_speed = truth.copy()
    wrong_speed[:3, 3] *= 0.3 / np.linalg.norm(truth[:3, 3])
    post = StepPostprocess(ground_alignment=None)
    for _ in range(2):
        post(wrong_speed, None, None)
    kept = post(truth, None, None, pair_fit=fit)
    assert kept.replaced is None and kept.overruled.startswith("translation change") and np.array_equal(kept.step, truth)
    post.reset()
    for _ in range(2):
        post(truth, None, None)
    off = truth.copy()
    off[1, 3] += 1.2  # sideways
    replaced = post(off, None, None, pair_fit=fit)
    assert replaced.replaced.startswith("translation change") and replaced.overruled is None
    np.testing.assert_array_equal(replaced.step, truth)
