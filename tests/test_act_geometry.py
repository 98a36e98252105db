"""ACT's geometry token against hand-built bi-plane cameras: known points triangulate back, a point
seen along one direction only is flagged, and the features are the cannula-frame vectors the
expert's actions are made of, the same in any scan frame and for any scale of the matrices."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from xspine_data.motion import frame
from xspine_model.policies.act import geometry, tokens

ISO = np.array([15.0, -30.0, 240.0])


def _camera(K, R, C):
    return K @ R @ np.c_[np.eye(3), -np.asarray(C, float)]


def _views():
    """AP, LAT and their 2x crops, sources 650 mm before the isocentre; the LAT beam is +x."""
    K = np.array([[600.0, 0.0, 64.0], [0.0, 600.0, 64.0], [0.0, 0.0, 1.0]])
    crop = np.array([[2.0, 0.0, -64.0], [0.0, 2.0, -64.0], [0.0, 0.0, 1.0]]) @ K
    r_ap = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # beam +y (anterior)
    r_lat = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # beam +x (right)
    tilt = Rotation.from_euler("z", 7, degrees=True).as_matrix()  # a C-arm a little off the axes
    r_ap, r_lat = r_ap @ tilt, r_lat @ tilt
    return np.stack(
        [_camera(k, r, ISO - 650.0 * r[2]) for k, r in ((K, r_ap), (K, r_lat), (crop, r_ap), (crop, r_lat))]
    )


def _project(P, pts):
    h = np.c_[pts, np.ones(len(pts))] @ P.transpose(0, 2, 1)
    return h[..., :2] / h[..., 2:3]


def _features(P, pts, vis=None, memory=None, directions=False, shaft_ray=False):
    uv = _project(P, pts)
    vis = np.ones(uv.shape[:2]) if vis is None else vis
    t = torch.from_numpy
    held = None if memory is None else t(np.asarray(memory, np.float64))[None]
    f = geometry.features(t(uv)[None], t(vis)[None], t(P)[None], 1, 30.0, held, directions, shaft_ray)
    return f[0].numpy().astype(np.float64)


def test_landmarks_seen_in_both_directions_triangulate_back_and_one_seen_once_is_flagged():
    P = _views()
    pts = ISO + np.array([[5.0, -60.0, 3.0], [8.0, -88.0, 1.0], [12.0, -20.0, -4.0], [10.0, 15.0, -2.0]])
    t = torch.from_numpy
    Pn = geometry.normalised(t(P)[None])
    iso = geometry.isocentre(Pn)
    np.testing.assert_allclose(iso[0].numpy(), ISO, atol=1e-3)
    vis = np.ones((4, 4))
    vis[[1, 3], 1] = 0.0  # the shaft point: the LAT views miss it
    points, residual, strength = geometry.triangulate(t(_project(P, pts))[None], t(vis)[None], Pn, iso)
    for k in (0, 2, 3):
        np.testing.assert_allclose(points[0, k].numpy(), pts[k], atol=0.05)  # the ridge's pull: < 0.05 mm
        assert float(residual[0, k]) < 0.05 and float(strength[0, k]) > 0.1
    assert float(strength[0, 1]) < 1e-2  # one direction does not fix it
    assert np.isfinite(points.numpy()).all()


def test_geometry_features_are_the_cannula_frame_vectors_in_any_scan_frame_and_matrix_scale():
    P = _views()
    entry, target = ISO + [14.0, -18.0, 2.0], ISO + [8.0, 16.0, -1.0]
    axis = Rotation.from_euler("xz", [12, -9], degrees=True).apply((target - entry) / np.linalg.norm(target - entry))
    tip = entry - 22.0 * axis + [3.0, -2.0, 4.0]
    right = tokens.decompose(P[1])[1][2]  # the LAT beam
    pose = frame(tip, axis, right)  # the robot's start convention: x as near the LAT beam as can be
    R = pose[:3, :3]
    pts = np.stack([tip, tip - 30.0 * axis, entry, target])
    f = _features(P, pts)
    assert f.shape == (geometry.GEOMETRY_FEATURES,)
    plan = R.T @ (target - entry) / np.linalg.norm(target - entry)
    np.testing.assert_allclose(f[0:3], R.T @ (entry - tip) / 10.0, atol=5e-3)
    np.testing.assert_allclose(f[3:6], R.T @ (target - tip) / 10.0, atol=5e-3)
    np.testing.assert_allclose(f[6:9], plan, atol=1e-3)
    np.testing.assert_allclose(f[9:12], np.cross([0.0, 0.0, 1.0], plan), atol=1e-3)
    assert f[12] == pytest.approx(plan[2], abs=1e-3)
    assert f[13] == pytest.approx(np.linalg.norm(entry - tip) / 10.0, abs=5e-3)
    assert f[14] == pytest.approx(1.0, abs=1e-3)
    # the scan's origin moved (x -> x - o), and the matrices scaled by any non-zero factor
    o = np.array([-210.0, 95.0, 400.0])
    moved = P @ np.block([[np.eye(3), o[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
    np.testing.assert_allclose(_features(moved, pts - o), f, atol=2e-3)
    np.testing.assert_allclose(_features(-3.5 * P, pts), f, atol=1e-5)
    # the unit directions of the step to the entry and of the turn (``geometry_directions``)
    g = _features(P, pts, directions=True)
    assert g.shape == (geometry.GEOMETRY_FEATURES + geometry.DIRECTION_FEATURES,)
    np.testing.assert_allclose(g[: geometry.GEOMETRY_FEATURES], f, atol=1e-12)
    to_entry, turn = R.T @ (entry - tip), np.cross([0.0, 0.0, 1.0], plan)
    np.testing.assert_allclose(g[23:26], to_entry / np.linalg.norm(to_entry), atol=1e-3)
    np.testing.assert_allclose(g[26:29], turn / np.linalg.norm(turn), atol=1e-3)
    # with a memory: the same features again, the held entry and target in place of this frame's
    held = np.stack([entry + [1.5, -0.5, 0.0], target + [0.0, 2.0, 1.0]])
    m = _features(P, pts, memory=held)
    np.testing.assert_allclose(m[:23], f, atol=1e-12)
    np.testing.assert_allclose(m[23:26], R.T @ (held[0] - tip) / 10.0, atol=5e-3)
    np.testing.assert_allclose(m[26:29], R.T @ (held[1] - tip) / 10.0, atol=5e-3)
    np.testing.assert_allclose(m[23:][13], np.linalg.norm(held[0] - tip) / 10.0, atol=5e-3)
    np.testing.assert_allclose(m[23:][14:], f[14:], atol=1e-12)  # the frame check, residuals, strengths: this frame's


def _action_frames(P, pts, memory=None):
    t = torch.from_numpy
    uv = _project(P, pts)
    held = None if memory is None else t(np.asarray(memory, np.float64))[None]
    f = geometry.action_frames(t(uv)[None], t(np.ones(uv.shape[:2]))[None], t(P)[None], 1, 30.0, held)
    return f[0].numpy().astype(np.float64)


def test_action_frames_point_along_the_step_to_the_entry_and_the_turns_axis():
    P = _views()
    entry, target = ISO + [14.0, -18.0, 2.0], ISO + [8.0, 16.0, -1.0]
    axis = Rotation.from_euler("xz", [12, -9], degrees=True).apply((target - entry) / np.linalg.norm(target - entry))
    tip = entry - 22.0 * axis + [3.0, -2.0, 4.0]
    R = frame(tip, axis, tokens.decompose(P[1])[1][2])[:3, :3]
    pts = np.stack([tip, tip - 30.0 * axis, entry, target])
    held = np.stack([entry + [1.5, -0.5, 0.0], target + [0.0, 2.0, 1.0]])
    e_z = np.array([0.0, 0.0, 1.0])
    for memory, (e, g) in ((None, (entry, target)), (held, held)):
        f = _action_frames(P, pts, memory)
        for k in range(2):  # orthonormal and right-handed
            np.testing.assert_allclose(f[k].T @ f[k], np.eye(3), atol=1e-5)
            assert np.linalg.det(f[k]) == pytest.approx(1.0, abs=1e-5)
        step = R.T @ (e - tip)
        np.testing.assert_allclose(f[0][:, 0], step / np.linalg.norm(step), atol=1e-3)
        assert f[0][:, 1] @ e_z > 0.0 and abs(f[0][:, 1] @ f[0][:, 0]) < 1e-5  # the shaft's axis, less the step's part
        turn = np.cross(e_z, R.T @ (g - e) / np.linalg.norm(g - e))
        np.testing.assert_allclose(f[1][:, 0], turn / np.linalg.norm(turn), atol=1e-3)
        np.testing.assert_allclose(f[1][:, 1], e_z, atol=1e-5)  # a turn's axis is across the shaft
    # degenerate: no turn left (the shaft on the planned axis) and a step along the shaft
    on_axis = np.stack([entry - 22.0 * axis, entry - 52.0 * axis, entry, entry + 40.0 * axis])
    f = _action_frames(P, on_axis)
    np.testing.assert_allclose(f[0][:, 0], e_z, atol=1e-3)  # the step to the entry is along the shaft
    for k in range(2):
        np.testing.assert_allclose(f[k].T @ f[k], np.eye(3), atol=1e-5)
        assert np.isfinite(f[k]).all()


def test_geometry_actions_rotate_the_heads_output_into_the_cannulas_frame():
    """``into_cannula_frame`` against the inverse done by hand: actions in the cannula's frame,
    taken into each frame and scaled in numpy, come back as the labels' normalised actions."""
    from xspine_model.policies.act.model import ACT

    rng = np.random.default_rng(3)
    std = rng.uniform(0.1, 0.6, 11)
    std[3:6] = [0.0056, 0.0054, 0.0015]
    stats = type("S", (), {"action_mean": tuple(rng.normal(0, 0.2, 11)), "action_std": tuple(std)})()
    frames = Rotation.random(4, random_state=4).as_matrix().reshape(2, 2, 3, 3)  # (B = 2, 2, 3, 3)
    a = rng.normal(0, 1, (2, 5, 11)) * std + np.asarray(stats.action_mean)  # physical, cannula's frame
    head = a.copy()
    for k, dims in enumerate((slice(0, 3), slice(3, 6))):
        head[..., dims] = np.einsum("bji,bhj->bhi", frames[:, k], a[..., dims]) / std[dims].max()
    head[..., 6:] = (a[..., 6:] - np.asarray(stats.action_mean)[6:]) / std[6:]
    holder = type("A", (), {"stats": stats})()
    out = ACT.into_cannula_frame(holder, torch.from_numpy(head), torch.from_numpy(frames))
    np.testing.assert_allclose(out.numpy(), (a - np.asarray(stats.action_mean)) / std, atol=1e-9)


def test_a_shaft_point_seen_from_one_side_is_put_on_its_ray_at_the_shafts_length_from_the_tip():
    P = _views()
    entry, target = ISO + [14.0, -18.0, 2.0], ISO + [8.0, 16.0, -1.0]
    axis = Rotation.from_euler("xz", [15, 20], degrees=True).apply((target - entry) / np.linalg.norm(target - entry))
    tip = entry - 25.0 * axis + [4.0, -1.0, 3.0]
    pts = np.stack([tip, tip - 30.0 * axis, entry, target])  # the shaft point: back towards the AP source
    seen_twice = _features(P, pts, directions=True)  # the frame from a triangulated shaft point
    vis = np.ones((4, 4))
    vis[[1, 3], 1] = 0.0  # the LAT views miss the shaft point, as for most of an approach
    vis[2, 1] = 0.3  # and the AP crop only half sees it: the full AP view's ray
    t = torch.from_numpy
    Pn = geometry.normalised(t(P)[None])
    uv = t(_project(P, pts))[None]
    points, _, strength = geometry.triangulate(uv, t(vis)[None], Pn, geometry.isocentre(Pn))
    assert float(strength[0, 1]) < 1e-2 < float(strength[0, 0])
    shaft, on_ray = geometry.shaft_on_ray(uv, t(vis)[None], Pn, points, strength, 30.0)
    assert bool(on_ray[0])
    shaft = shaft[0].numpy()
    np.testing.assert_allclose(shaft, pts[1], atol=0.05)  # the nearer root of the ray and the sphere
    assert np.linalg.norm(points[0, 1].numpy() - pts[1]) > 10.0  # the linear triangulation's guess
    got = _features(P, pts, vis, directions=True, shaft_ray=True)
    vectors = np.r_[0:15, 23:29]  # the cannula-frame vectors and directions; the residuals and strengths are the views'
    np.testing.assert_allclose(got[vectors], seen_twice[vectors], atol=1e-2)
    assert got[20] < 1e-2  # the shaft point's strength still says one direction saw it
    off = _features(P, pts, vis, directions=True)
    assert np.abs(off[vectors] - seen_twice[vectors]).max() > 0.1  # without it the frame, and the axis in it, are off
    # a triangulated shaft point, or a tip seen from one side only: left as triangulated
    np.testing.assert_array_equal(_features(P, pts, directions=True, shaft_ray=True), seen_twice)
    vis[[1, 3], 0] = 0.0
    np.testing.assert_array_equal(_features(P, pts, vis, shaft_ray=True), _features(P, pts, vis))


def test_the_memory_is_the_weighted_mean_of_the_frames_so_far_in_training_and_in_a_rollout():
    from xspine_model.policies.act.memory import Memory, running

    rng = np.random.default_rng(3)
    points = rng.normal(size=(7, 2, 3)) * 10.0
    w = rng.uniform(0.1, 1.0, size=(7, 2))
    w[:3, 1] = 0.0  # the target not fixed in 3-D by the first three frames
    got = running(torch.from_numpy(points), torch.from_numpy(w)).numpy()
    for t in range(7):
        for k in range(2):
            if w[: t + 1, k].sum() == 0:
                np.testing.assert_array_equal(got[t, k], points[t, k])  # this frame's own, until one counts
            else:
                want = (w[: t + 1, k, None] * points[: t + 1, k]).sum(0) / w[: t + 1, k].sum()
                np.testing.assert_allclose(got[t, k], want, rtol=1e-12)
    mem = Memory()  # a rollout's, one frame at a time
    for t in range(7):
        np.testing.assert_allclose(
            mem.add(torch.from_numpy(points[t]), torch.from_numpy(w[t])).numpy(), got[t], rtol=1e-12
        )
    # the weights: a point fixed by two directions counts, one seen along one direction does not
    P = _views()
    pts = ISO + np.array([[5.0, -60.0, 3.0], [8.0, -88.0, 1.0], [12.0, -20.0, -4.0], [10.0, 15.0, -2.0]])
    vis = np.ones((4, 4))
    vis[[1, 3], 3] = 0.0  # the target: only the AP views see it
    from xspine_model.policies.act.memory import frame_estimates

    t = torch.from_numpy
    est, weight = frame_estimates(t(_project(P, pts))[None], t(vis)[None], t(P)[None])
    np.testing.assert_allclose(est[0, 0].numpy(), pts[2], atol=0.05)
    assert float(weight[0, 0]) > 0.1 and float(weight[0, 1]) < 1e-2
