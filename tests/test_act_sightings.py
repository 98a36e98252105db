"""ACT's motion check and probe (``policies.act.sightings``, ``[model] motion_check``, ``probe_mm``)
on hand-built detections: a detection that stays put while the cannula is driven is a ghost,
one that follows the commands is not, and a rollout's frame-by-frame check finds what the
training windows' check over a whole episode finds."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from xspine_data.errors import ConfigError
from xspine_data.motion import INSERTION, NAVIGATION, ORIENTATION
from xspine_model.policies.act import Config
from xspine_model.policies.act.model import ACT
from xspine_model.policies.act.sightings import GHOST_STEPS, GhostCheck, mask
from xspine_model.policies.landmarks.config import TIP

V, T = 4, 20


def _executed(step_mm: float, phase: int = NAVIGATION, n: int = T) -> np.ndarray:
    """n actions, each a step of ``step_mm`` along the cannula's x in ``phase``."""
    a = np.zeros((n, 11))
    a[:, 0], a[:, 7 + phase] = step_mm, 1.0
    return a


def _detections(static_views: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(T, V, 2) tip pixels and (T, V) visibilities: ``static_views`` hold one pixel throughout, the
    others follow the cannula at 1 px a step; every detection is confident."""
    uv = np.zeros((T, V, 2))
    uv[:, :, 0] = 40.0 + np.arange(T)[:, None]
    uv[:, :, 1] = 60.0
    uv[:, static_views] = [[20.0, 30.0]]
    return uv, np.full((T, V), 0.9)


def test_a_detection_that_stays_put_while_the_cannula_is_driven_is_a_ghost():
    uv, vis = _detections([2])
    ghost = mask(uv, vis, _executed(0.5), threshold=0.5)  # 8 steps of 0.5 mm: 4 mm commanded, at least 3
    assert not ghost[:8].any()  # no full window yet
    assert ghost[8:, 2].all() and not ghost[:, [0, 1, 3]].any()  # the moving views are the cannula
    # too little commanded (8 x 0.3 = 2.4 mm), a window with a turn or an insertion step, a doubtful
    # detection: no ghost
    assert not mask(uv, vis, _executed(0.3), 0.5).any()
    assert not mask(uv, vis, _executed(0.5, ORIENTATION), 0.5).any()
    assert not mask(uv, vis, _executed(0.5, INSERTION), 0.5).any()
    doubtful = vis.copy()
    doubtful[:, 2] = 0.3
    assert not mask(uv, doubtful, _executed(0.5), 0.5).any()
    # the commands' sum counts, not their lengths: back and forth is no motion
    shuttle = _executed(0.5)
    shuttle[1::2, 0] = -0.5
    assert not mask(uv, vis, shuttle, 0.5).any()


def test_a_ghost_stays_masked_where_it_sat_and_only_there():
    uv, vis = _detections([1])
    uv[14:, 1] = [[20.0 + 2.0, 30.0]]  # a detection 2 px off the ghost: the ghost again
    uv[17:, 1] = [[60.0, 30.0]]  # the real tip found at last, far from it
    ghost = mask(uv, vis, _executed(0.5), 0.5)
    assert ghost[8:17, 1].all() and not ghost[17:, 1].any()


def test_the_rollouts_frame_by_frame_check_finds_the_episodes_ghosts():
    """ACT's rollout state (``executed`` after each step, ``sightings`` at each query) against
    ``mask`` over the whole episode, as the cached training windows apply it."""
    uv, vis = _detections([0, 3])
    executed = _executed(0.5)
    executed[12:, :] = _executed(0.5, INSERTION, T - 12)  # the phase changes mid-episode
    expected = mask(uv, vis, executed, 0.5)
    cfg = SimpleNamespace(stop_mm=0.1, stop_deg=0.1)
    policy = SimpleNamespace(ghosts=GhostCheck(0.5), since=[np.zeros(3), True], still=0, cfg=cfg)  # ACT.reset's state
    seen = []
    for t in range(T):
        k = np.zeros((V, 4, 2), np.float32)
        k[:, TIP] = uv[t]
        p = np.full((V, 4), 0.9, np.float32)
        out = ACT.sightings(policy, torch.from_numpy(k), torch.from_numpy(p))
        seen.append(out[:, TIP].numpy() == 0.0)
        assert (out[:, 1:].numpy() == 0.9).all()  # the other landmarks untouched
        ACT.executed(policy, executed[t])
    np.testing.assert_array_equal(np.array(seen), expected)
    assert expected[8:12, [0, 3]].all() and expected[:, [1, 2]].sum() == 0


def _prober(views=("ap", "lat", "ap-crop", "lat-crop"), probe_mm=4.0):
    cfg = SimpleNamespace(probe_mm=probe_mm, action_dim=11)
    backbone = SimpleNamespace(cfg=SimpleNamespace(vis_threshold=0.5), stats=SimpleNamespace(step_mm=1.6))
    return SimpleNamespace(
        cfg=cfg,
        backbone=backbone,
        horizon=3,
        tip_seen=False,
        in_view=0,
        probed=0.0,
        ap_views=[i for i, v in enumerate(views) if v.startswith("ap")],
        lat_views=[i for i, v in enumerate(views) if v.startswith("lat")],
    )


def _vis(tip: list[float]) -> torch.Tensor:
    out = torch.full((len(tip), 4), 0.9)
    out[:, TIP] = torch.tensor(tip)
    return out


def test_the_probe_advances_along_the_shaft_until_both_directions_see_the_tip():
    p = _prober()
    first = ACT.probe(p, _vis([0.2, 0.1, 0.3, 0.0]), side=1)
    assert first.shape == (3, 11)
    np.testing.assert_allclose(first[:, 2], 0.8)  # half the expert's largest navigation step, along the shaft
    assert (first[:, 7 + NAVIGATION] == 1.0).all() and (first[:, 10] == 1.0).all()
    assert not first[:, [0, 1, 3, 4, 5, 6]].any()
    assert ACT.probe(p, _vis([0.9, 0.1, 0.9, 0.0]), side=1) is not None  # the AP views alone: one direction
    assert ACT.probe(p, _vis([0.9, 0.8, 0.1, 0.0]), side=1) is None  # an AP and a LAT view: the network acts
    assert ACT.probe(p, _vis([0.9, 0.0, 0.1, 0.0]), side=1) is not None  # a direction lost (a ghost caught): again
    for _ in range(GHOST_STEPS):  # until both directions have seen it for the motion check's window
        assert ACT.probe(p, _vis([0.9, 0.8, 0.1, 0.0]), side=1) is None
    assert ACT.probe(p, _vis([0.0, 0.0, 0.0, 0.0]), side=1) is None  # then the network acts for good
    # the probe's length is capped, its last step cut to fit
    p = _prober(probe_mm=2.0)
    steps = [ACT.probe(p, _vis([0.0] * 4), side=0) for _ in range(4)]
    assert [s[0, 2] for s in steps[:3]] == pytest.approx([0.8, 0.8, 0.4]) and steps[3] is None
    # an AP-only ablation has one direction: its AP views end the probe
    p = _prober(views=("ap", "ap-crop"))
    assert ACT.probe(p, _vis([0.9, 0.0]), side=0) is None


def test_the_probe_needs_the_recipes_detector():
    with pytest.raises(ConfigError, match="probe_mm = 0"):
        Config(preset="study", probe_mm=40.0)
    with pytest.raises(ConfigError, match="probe_mm as a distance"):
        Config(backbone="runs/lm", probe_mm=-1.0)
    ok = Config(backbone="runs/lm", probe_mm=40)
    assert ok.probe_mm == 40.0 and "probe_mm" in Config.ROLLOUT_ONLY


def test_the_training_windows_read_the_cache_with_the_ghosts_masked(tmp_path):
    from xspine_model.policies.act import cache

    uv, vis = _detections([2])
    views = ("ap", "lat", "ap-crop", "lat-crop")
    marks = np.zeros((T, V, 4, 2), np.float32)
    marks[:, :, TIP] = uv
    arrays = dict(
        features=np.zeros((T, V, 2, 1, 1), np.float32),
        uv=marks,
        vis=np.full((T, V, 4), 0.9, np.float32),
        spread=np.ones((T, V, 4), np.float32),
    )
    np.savez(tmp_path / "k.npz", **arrays, sha256=np.array("s"), views=np.array(views), size=np.array([8, 8]))
    executed = _executed(0.5)
    P = np.tile(np.eye(3, 4), (V, 1, 1))
    plain = cache.Reader(tmp_path, {"e": "k"}, views, "s", memory=False).get("e", P)
    np.testing.assert_array_equal(plain["vis"], arrays["vis"])  # no check: as cached
    checked = cache.Reader(tmp_path, {"e": "k"}, views[::-1], "s", memory=False, ghosts=0.5).get("e", P, executed)
    expected = mask(uv[:, ::-1], vis[:, ::-1], executed, 0.5)  # ACT's views in its own order
    np.testing.assert_array_equal(checked["vis"][:, :, TIP] == 0.0, expected)
    assert expected[8:, 1].all() and (checked["vis"][:, :, 1:] == 0.9).all()
    with pytest.raises(ValueError, match="executed actions"):
        cache.Reader(tmp_path, {"e": "k"}, views, "s", memory=False, ghosts=0.5).get("e", P)
