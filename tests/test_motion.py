"""Expert motion and 11-D actions (xspine_data.motion) against their invariants."""

import numpy as np
import pytest

from xspine_data.motion import (
    INSERTION,
    NAVIGATION,
    ORIENTATION,
    apply_action,
    center_initial_pose,
    encode_actions,
    expert_poses,
    frame,
    phase_steps,
    random_initial_pose,
    replay,
)

ENTRY = np.array([-22.0, -40.0, 10.0])
TARGET = np.array([-4.0, -2.0, 6.0])
RIGHT = np.array([1.0, 0.0, 0.0])


def _episode(seed=0, steps=200):
    axis = (TARGET - ENTRY) / np.linalg.norm(TARGET - ENTRY)
    init, dist, ang = random_initial_pose(
        np.random.default_rng(seed), ENTRY, axis, RIGHT, (20.0, 60.0), (5.0, 25.0), 45.0
    )
    final = frame(TARGET, axis, RIGHT)
    pivot = np.arccos(np.clip(init[:3, 2] @ axis, -1, 1))
    counts = phase_steps(np.linalg.norm(ENTRY - init[:3, 3]), pivot, np.linalg.norm(TARGET - ENTRY), steps, 10, 50.0)
    poses, phase = expert_poses(init, ENTRY, final, counts)
    return poses, phase, encode_actions(poses, phase, "left"), final, counts, (dist, ang, init, axis)


def test_actions_replay_the_poses_and_end_on_the_plan():
    poses, phase, actions, final, counts, _ = _episode()
    assert poses.shape == (200, 4, 4) and actions.shape == (200, 11) and sum(counts) == 199
    again = replay(poses[0], actions)
    assert np.abs(again[:, :3, 3] - poses[:, :3, 3]).max() <= 1e-6
    assert np.abs(again[:, :3, :3] - poses[:, :3, :3]).max() <= 1e-9
    end = apply_action(again[-1], actions[-1])  # the stop action stays
    assert np.allclose(end, again[-1])
    axis = (TARGET - ENTRY) / np.linalg.norm(TARGET - ENTRY)
    assert np.linalg.norm(again[-1, :3, 3] - TARGET) <= 0.01
    assert np.rad2deg(np.arccos(np.clip(again[-1, :3, 2] @ axis, -1, 1))) <= 0.01


def test_phases_move_as_specified():
    poses, phase, actions, final, (n_nav, n_or, n_ins), (dist, ang, init, axis) = _episode(seed=3)
    nav, ori, ins = (phase == NAVIGATION), (phase == ORIENTATION), (phase == INSERTION)
    assert (nav.sum(), ori.sum(), ins.sum()) == (n_nav, n_or, n_ins + 1)
    assert np.allclose(poses[nav][:, :3, :3], init[:3, :3])  # navigation keeps the orientation
    seg = poses[nav][:, :3, 3] - init[:3, 3]  # ... and runs straight towards the entry
    assert np.allclose(np.cross(seg, ENTRY - init[:3, 3]), 0.0, atol=1e-9)
    assert np.allclose(poses[ori][:, :3, 3], ENTRY)  # orientation pivots about the tip at the entry
    tips = poses[ins][:, :3, 3] - ENTRY  # insertion: along the planned axis
    assert np.allclose(np.cross(tips, axis), 0.0, atol=1e-9) and np.allclose(poses[ins][:, :3, 2], axis)
    # smooth: each phase starts and ends slowly (minimum jerk), fastest mid-phase
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    nav_speed = speed[:n_nav]
    assert nav_speed[0] < 0.05 * nav_speed.max() and nav_speed[-1] < 0.05 * nav_speed.max()
    # actions: phase one-hot, side flag, insertion only along the shaft
    assert np.array_equal(actions[:, 7:10].sum(axis=1), np.ones(200)) and np.all(actions[:, 10] == 0)
    assert np.all(actions[~ins, 6] == 0) and np.abs(actions[ins][:-1, 0:3]).max() < 1e-9
    assert np.all(actions[ins][:-1, 6] > 0) and np.all(actions[-1, :7] == 0)
    assert encode_actions(poses, phase, "right")[0, 10] == 1.0


def test_random_starts_are_seeded_and_within_the_ranges():
    for seed in range(20):
        _, _, _, _, _, (dist, ang, init, axis) = _episode(seed=seed, steps=60)
        assert 20.0 <= dist <= 60.0 and 5.0 <= ang <= 25.0
        assert abs(np.linalg.norm(init[:3, 3] - ENTRY) - dist) < 1e-9
        assert abs(np.rad2deg(np.arccos(init[:3, 2] @ axis)) - ang) < 1e-6
        back = (init[:3, 3] - ENTRY) / dist
        assert np.rad2deg(np.arccos(back @ -axis)) <= 45.0 + 1e-9  # behind the entry, on the approach side
    a, b = _episode(seed=7)[0], _episode(seed=7)[0]
    assert np.array_equal(a, b)


def test_center_start_and_step_budget():
    beam = np.array([0.0, 1.0, 0.0])
    p = center_initial_pose(np.zeros(3), beam, RIGHT, 60.0)
    assert np.allclose(p[:3, 3], [0.0, -60.0, 0.0]) and np.allclose(p[:3, 2], beam)
    assert sum(phase_steps(30.0, 0.3, 40.0, 50, 10, 50.0)) == 49
    assert min(phase_steps(300.0, 0.0, 1.0, 50, 10, 50.0)) == 10
    with pytest.raises(ValueError, match="steps >= 3 x min_steps"):
        phase_steps(30.0, 0.3, 40.0, 30, 10, 50.0)


def test_the_constant_profile_moves_evenly_and_ends_where_minimum_jerk_ends():
    """profile = "constant": each phase's moves are all one size (path / moves), over the same
    phase counts and to the same poses at every phase boundary as the minimum-jerk profile."""
    from xspine_data.config import EpisodeParams

    poses, phase, actions, final, counts, (_, _, init, _) = _episode(seed=5)
    even, even_phase = expert_poses(init, ENTRY, final, counts, profile="constant")
    assert np.array_equal(even_phase, phase)
    bounds = np.cumsum(counts)
    np.testing.assert_allclose(even[bounds], poses[bounds], atol=1e-9)  # entry, on axis, target
    acts = encode_actions(even, even_phase, "left")
    n_nav, n_or, n_ins = counts
    nav = np.linalg.norm(acts[:n_nav, 0:3], axis=1)
    rot = np.linalg.norm(acts[n_nav : n_nav + n_or, 3:6], axis=1)
    ins = acts[n_nav + n_or : n_nav + n_or + n_ins, 6]
    np.testing.assert_allclose(nav, np.linalg.norm(ENTRY - init[:3, 3]) / n_nav, rtol=1e-9)
    np.testing.assert_allclose(ins, np.linalg.norm(TARGET - ENTRY) / n_ins, rtol=1e-9)
    pivot = np.arccos((np.trace(init[:3, :3].T @ final[:3, :3]) - 1) / 2)  # the geodesic's angle
    np.testing.assert_allclose(rot, pivot / n_or, rtol=1e-6)
    with pytest.raises(ValueError, match="profile"):
        expert_poses(init, ENTRY, final, counts, profile="jerky")
    # a new key: stores built before it keep their parameter keys
    assert "profile" not in EpisodeParams().to_dict()
    assert EpisodeParams(profile="constant").to_dict()["profile"] == "constant"
