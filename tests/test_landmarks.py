"""The landmark policy: labels from the store, triangulation, heatmap readout, control, and what it may see."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from xspine_data.dataset import Episodes
from xspine_data.geometry.triangulate import DegenerateViews, camera_centres, dlt, project, triangulate
from xspine_data.sim.carm import CarmParams, crop_camera, view_camera

REPO = Path(__file__).resolve().parents[1]


def _views():
    """An AP and a LAT C-arm view of the origin, and the AP view's crop (same source)."""
    p = CarmParams()
    ap = view_camera(np.array([0.0, 1.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]), p)
    lat = view_camera(np.array([1.0, 0.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]), p)
    crop = crop_camera(ap, np.random.default_rng(0).uniform(-30, 30, (50, 3)), 128, 8.0, p.sid_mm)
    return ap, lat, crop


def test_triangulation_recovers_a_point_and_says_when_it_cannot():
    ap, lat, crop = _views()
    P = np.stack([ap.P, lat.P, crop.P])
    x = np.array([12.0, -7.5, 20.0])
    uv = project(P, x)
    assert np.allclose(camera_centres(P)[0], ap.source) and np.allclose(uv[0], ap.project(x[None])[0])
    assert np.allclose(dlt(P, uv), x, atol=1e-6)
    tri = triangulate(P, uv)
    assert np.allclose(tri.point, x, atol=1e-6) and tri.residual_mm < 1e-6 and 85 < tri.baseline_deg < 95
    # a 2 px error along the axis both views see (head-foot) moves the point, and the residual says so
    bad = uv.copy()
    bad[1, 1] += 2.0
    off = triangulate(P, bad)
    assert 0.05 < off.residual_mm < 1.0 and 0.1 < np.linalg.norm(off.point - x) < 2.0
    # one along the LAT view's columns only moves it in depth for the AP views: no disagreement
    bad = uv.copy()
    bad[1, 0] += 2.0
    assert triangulate(P, bad).residual_mm < 0.05
    # a view and its own crop share the source: no depth
    assert triangulate(P[[0, 2]], uv[[0, 2]]).baseline_deg < 1e-3
    # views that fix only a ray: a point on it (no depth) or DegenerateViews, never a crash or a
    # non-finite point (the linear estimate may land on the source itself, where nothing projects)
    rng, outcomes = np.random.default_rng(0), set()
    for _ in range(40):
        p = rng.normal(0, 30, 3)
        try:
            tri = triangulate(P[[0, 0]], project(P[[0, 0]], p))
            assert np.all(np.isfinite(tri.point)) and tri.baseline_deg < 1e-2
            outcomes.add("ray")
        except DegenerateViews:
            outcomes.add("degenerate")
    assert outcomes == {"ray", "degenerate"}
    with pytest.raises(ValueError, match="at least two views"):
        triangulate(P[:1], uv[:1])


def _hand_built():
    """The controller tests' world: the AP and LAT views of ``_views`` (no crop), their matrices, a
    config, step bounds, an observation stub (side 0), an entry and a target, and ``anatomy()``: a
    step's sightings with the entry and target triangulated and nothing else seen."""
    from xspine_model.policies.landmarks import ENTRY, TARGET, Sighting
    from xspine_model.policies.landmarks.config import Config, Stats

    ap, lat, _ = _views()
    P = np.stack([ap.P, lat.P])
    stats = Stats(2.0, 1.0, step_mm=2.5, step_rad=0.06, insert_mm=2.5, phase_steps=(15, 8, 15))

    class Obs:
        projections, views, side, images = P, ("ap", "lat"), 0, np.zeros((2, ap.height, ap.width))

    entry, target = np.array([5.0, -10.0, 0.0]), np.array([5.0, 20.0, 0.0])

    def anatomy():
        out = [Sighting(None, [], np.full((2, 2), np.nan)) for _ in range(4)]
        for k, x in ((ENTRY, entry), (TARGET, target)):
            out[k] = Sighting(triangulate(P, project(P, x)), [0, 1], project(P, x))
        return out

    return ap, lat, P, Config(width=4), stats, Obs, entry, target, anatomy


def test_soft_argmax_reads_gaussian_targets_back_at_sub_pixel_precision():
    from xspine_model.policies.landmarks import gaussian_targets, soft_argmax

    uv = torch.tensor(
        [[33.3, 27.8], [45.0, 21.2]]
    )  # over 3 sigma from the border (truncation biases the readout there)
    for stride in (2, 4):
        h = gaussian_targets(uv, 32, 32, stride, sigma=1.0)
        assert torch.allclose(h.sum((-2, -1)), torch.ones(2))
        back = soft_argmax(torch.log(h.clamp_min(1e-30)), stride)
        assert torch.allclose(back, uv, atol=1e-2)  # 0.01 px
    one_hot = torch.full((1, 8, 8), -1e4)
    one_hot[0, 2, 5] = 0.0  # cell (row 2, col 5) at stride 4: pixels 20..23 x 8..11
    assert torch.allclose(soft_argmax(one_hot, 4), torch.tensor([[21.5, 9.5]]))


def test_the_level_prior_picks_the_pedicle_of_the_framed_level():
    """Two look-alike peaks a level apart: the plain read-out lands between them, the prior's picks
    the one where the train frames put the landmark; without a prior nothing changes."""
    from xspine_model.policies.landmarks import log_prior, soft_argmax

    h = w = 32
    heat = torch.full((1, 4, h, w), -20.0, dtype=torch.float64)
    heat[0, 2, 10, 16] = heat[0, 2, 20, 16] = 0.0  # entry: this level's pedicle and the next one down
    plain = soft_argmax(heat, 4)[0, 2]
    assert torch.allclose(plain, torch.tensor([65.5, 61.5], dtype=torch.float64), atol=1e-6)  # halfway
    prior = {"ap-crop": {"entry": [65.5, 41.5, 4.0, 4.0]}}  # this level's entry at cell row 10
    lp = log_prior(prior, ("ap-crop",), 4, h, w, 4, 3.0)
    assert torch.all(lp[0, [0, 1, 3]] == 0)  # tip, shaft, target: no prior
    picked = soft_argmax(heat + lp, 4)[0, 2]
    # the peaks' log odds: (40 px / 12 px)^2 / 2 = 5.6 -> 99.6 % on the framed level's pedicle
    assert abs(float(picked[1]) - 41.5) < 0.5 and abs(float(picked[0]) - 65.5) < 1e-6
    assert torch.all(log_prior({}, ("ap-crop",), 4, h, w, 4, 3.0) == 0)
    # the policy's read-out uses its side's prior: the left side's here, none for the right
    from xspine_model.policies.landmarks import Config, LandmarkPolicy, Stats

    stats = Stats(0.0, 1.0, 1.0, 0.1, 1.0, (1, 1, 1), prior={"left": prior})
    policy = LandmarkPolicy(Config(width=4, views=("ap-crop", "lat-crop")), stats)
    two = heat.expand(2, -1, -1, -1)[None].clone()  # (1, V, K, h, w): both views alike
    policy.heatmaps = lambda images, side, level=None: (two.float(), torch.zeros(1, 2, 4))
    left, _ = policy.detect(np.zeros((2, 128, 128), np.float32), 0, "L1")
    right, _ = policy.detect(np.zeros((2, 128, 128), np.float32), 1, "L1")
    assert abs(left[0, 2, 1] - 41.5) < 0.5 and abs(left[1, 2, 1] - 61.5) < 1e-3  # no lat-crop prior given
    assert abs(right[0, 2, 1] - 61.5) < 1e-3


def test_treated_levels_are_indexed_with_the_transitional_ones_as_their_neighbours():
    from xspine_data.anatomy.levels import procedure_index
    from xspine_data.errors import ConfigError
    from xspine_model.policies.landmarks.config import LEVELS, level_index

    assert len(LEVELS) == 17 and (procedure_index("T1"), procedure_index("T12"), procedure_index("L5")) == (0, 11, 16)
    assert procedure_index("T13") == 11 and procedure_index("L6") == 16  # planned as T12 and L5
    for bad in ("S1", "C7", "L7", "t12"):
        with pytest.raises(ConfigError, match="T1-L5"):
            procedure_index(bad)
    with pytest.raises(ConfigError, match="give the level"):
        level_index(None)


def test_the_level_prior_overrides_the_pooled_one_where_the_level_has_it():
    """A level's prior replaces the pooled one landmark by landmark and view by view; a level, view
    or landmark it lacks keeps the pooled one, and so does no level."""
    from xspine_model.policies.landmarks import Stats

    pooled = {"left": {"ap-crop": {"entry": [60.0, 50.0, 4.0, 8.0], "target": [70.0, 50.0, 5.0, 9.0]},
                       "lat-crop": {"entry": [40.0, 60.0, 4.0, 4.0]}}}  # fmt: skip
    levels = {"T12": {"left": {"ap-crop": {"target": [58.0, 51.0, 2.0, 2.0]}}}}
    stats = Stats(0.0, 1.0, 1.0, 0.1, 1.0, (1, 1, 1), prior=pooled, level_prior=levels)
    got = stats.prior_of(0, "T12")
    assert got["ap-crop"]["target"] == [58.0, 51.0, 2.0, 2.0]  # the level's
    assert got["ap-crop"]["entry"] == pooled["left"]["ap-crop"]["entry"]  # the level has no entry prior
    assert got["lat-crop"] == pooled["left"]["lat-crop"]
    assert stats.prior_of(0, "T13") == got  # a transitional T13 is treated as T12
    for level in ("L1", None):
        assert stats.prior_of(0, level) == pooled["left"]
    assert Stats(0.0, 1.0, 1.0, 0.1, 1.0, (1, 1, 1), prior=pooled).prior_of(0, "T12") == pooled["left"]  # older runs
    assert stats.prior_of(1, "T12") is None  # no right-side prior at all
    back = Stats.from_dict(json.loads(json.dumps(stats.to_dict())))
    assert back == stats
    assert "level_prior" not in Stats(0.0, 1.0, 1.0, 0.1, 1.0, (1, 1, 1)).to_dict()  # older statistics unchanged
    # the read-out: of two look-alike pedicles the treated level's prior picks its own
    from xspine_model.policies.landmarks import Config, LandmarkPolicy

    heat = torch.full((1, 1, 4, 32, 32), -20.0)
    heat[0, 0, 2, 10, 16] = heat[0, 0, 2, 20, 16] = 0.0  # two entries: pixel rows 41.5 and 81.5
    one = {"left": {"ap-crop": {"entry": [65.5, 41.5, 4.0, 4.0]}}}
    lower = {"T12": {"left": {"ap-crop": {"entry": [65.5, 81.5, 4.0, 4.0]}}}}
    for levels, level, row in ((lower, "T12", 81.5), (lower, "L1", 41.5), (None, "T12", 41.5)):
        cfg = Config(width=4, views=("ap-crop", "lat-crop"))
        policy = LandmarkPolicy(cfg, Stats(0.0, 1.0, 1.0, 0.1, 1.0, (1, 1, 1), prior=one, level_prior=levels))
        policy.views = ("ap-crop",)
        policy.heatmaps = lambda images, side, level=None: (heat, torch.zeros(1, 1, 4))
        uv, _ = policy.detect(np.zeros((1, 128, 128), np.float32), 0, level)
        assert abs(uv[0, 2, 1] - row) < 0.5, (levels, level)


def test_each_levels_prior_is_the_mean_and_sd_of_that_levels_frames():
    """Hand-built episodes whose entry and target sit at known pixels per level: ``level_priors``
    gives each level's own mean (sd floored at 1 px), a transitional vertebra pooled with its
    neighbour, and leaves out a landmark seen fewer than ``LEVEL_PRIOR_MIN`` times."""
    from xspine_model.policies.landmarks.config import ENTRY, LEVEL_PRIOR_MIN, TARGET, level_priors

    where = {"T11": (30.0, 40.0), "T12": (50.0, 40.0), "T13": (54.0, 40.0)}  # entry u, target u per level

    class Ep:
        views, steps = ["ap-crop"], 10

        def __init__(self, level, k):
            self.level, self.k = level, k
            self.actions = np.zeros((10, 11))

        def landmarks(self, t, shaft_mm):
            uv = np.zeros((1, 4, 2))
            uv[0, ENTRY] = [where[self.level][0] + (self.k % 2) * 2.0, 64.0]  # two subjects, 2 px apart
            uv[0, TARGET] = [where[self.level][1], 64.0]
            vis = np.zeros((1, 4), bool)
            vis[0, [ENTRY, TARGET]] = True
            return uv, vis

    class Eps:
        ids = [f"{lv}-{k}" for lv in ("T11", "T12", "T13") for k in range(2)]
        rows = {i: {"level": i.split("-")[0]} for i in ids}

        def open(self, i):
            return Ep(i.split("-")[0], int(i.split("-")[1]))

    out = level_priors(Eps(), ("ap-crop",), 30.0, 64, 0)
    assert set(out) == {"T11", "T12"}  # T13 counted as T12
    t11 = out["T11"]["left"]["ap-crop"]
    assert abs(t11["entry"][0] - 31.0) < 0.5 and t11["entry"][2] == pytest.approx(1.0, abs=0.01)  # sd 1 px
    assert t11["target"][:3] == [40.0, 64.0, 1.0]
    t12 = out["T12"]["left"]["ap-crop"]["entry"]
    assert 50.0 < t12[0] < 56.0 and t12[2] > 1.0  # T12's and T13's entries pooled
    few = level_priors(Eps(), ("ap-crop",), 30.0, LEVEL_PRIOR_MIN // 2, 0)
    assert few == {}


def test_the_landmark_policy_needs_the_treated_level():
    """The detector is conditioned on the treated level (``tests/test_presets.py`` checks its FiLM):
    an observation without one is refused in one line, one with it reads every view."""
    from xspine_data.errors import ConfigError
    from xspine_model.policies.landmarks import Config, LandmarkPolicy, Stats

    policy = LandmarkPolicy(Config(width=4, views=("ap-crop", "lat-crop")), Stats(0.0, 1.0, 1.0, 0.1, 1.0, (1, 1, 1)))
    with pytest.raises(ConfigError, match="conditioned on the treated level"):
        policy.detect(np.zeros((2, 64, 64), np.float32), 0)
    uv, vis = policy.detect(np.zeros((2, 64, 64), np.float32), 0, "T12")
    assert uv.shape == (2, 4, 2) and vis.shape == (2, 4)


def test_labels_come_from_the_stored_poses_plan_and_projections(tiny_store):
    """At the last step the tip is at the target; the labels are the stored cameras' projections."""
    eps = Episodes(tiny_store)
    ep = eps.open(eps.ids[0])
    uv, vis = ep.landmarks(ep.steps - 1, shaft_mm=30.0)
    assert uv.shape == (4, 4, 2) and vis.shape == (4, 4)
    assert np.allclose(uv[:, 0], uv[:, 3], atol=1e-6)  # tip == target at the end
    target = np.asarray(ep.attrs["target_mm"])
    h = ep.projections @ np.append(target, 1.0)
    assert np.allclose(uv[:, 3], h[:, :2] / h[:, 2:3])
    assert vis[:, 2:].all()  # the plan lies inside every view of its vertebra
    shaft = ep.poses[0][:3, 3] - 1e4 * ep.poses[0][:3, 2]  # far outside: not visible
    far = ep.projections @ np.append(shaft, 1.0)
    u, v = far[:, :2].T / far[:, 2]
    assert not ((u > -0.5) & (u < 47.5) & (v > -0.5) & (v < 47.5)).all()


def _trajectories(store):
    from xspine_data.store import Store

    return Store(store).read_table("trajectories").to_pylist()


class _Oracle:
    """The detector replaced by the true projections, as a real detector would see them: a landmark off a
    view's image, or behind its source, is not visible there (so the tip of a start outside the crops is
    seen by the full views only, along one ray, or by none), and one view's tip is ``bad_px`` off (a wrong
    detection the reprojection check must drop while three views see it)."""

    def __init__(self, policy, state, bad_view: int = 0, bad_px: float = 0.0):
        self.policy, self.state, self.bad_view, self.bad_px = policy, state, bad_view, bad_px

    def __call__(self, images, side, level=None):
        pose, tgt, P = self.state["pose"], self.state["tgt"], self.state["P"]
        tip = pose[:3, 3]
        pts = np.stack([tip, tip - self.policy.cfg.shaft_mm * pose[:3, 2], tgt.entry, tgt.target])
        h = np.c_[pts, np.ones(4)] @ P.transpose(0, 2, 1)  # (V, 4, 3)
        uv = h[..., :2] / h[..., 2:3]
        height, width = images.shape[-2:]
        inside = (h[..., 2] > 0) & (uv[..., 0] > -0.5) & (uv[..., 0] < width - 0.5)
        inside &= (uv[..., 1] > -0.5) & (uv[..., 1] < height - 0.5)
        uv[self.bad_view, 0, 1] += self.bad_px  # head-foot: an error the LAT views can expose
        return uv, inside.astype(float)


def _landmark_policy(tiny_store, **cfg):
    from xspine_model.policies.landmarks import Config, LandmarkPolicy, Stats

    stats = Stats(2.0, 1.0, step_mm=2.5, step_rad=0.06, insert_mm=2.5, phase_steps=(15, 8, 15))
    torch.manual_seed(0)
    return LandmarkPolicy(Config(width=4, **cfg), stats)


def _spy_on_rollouts(monkeypatch) -> dict:
    """What an oracle detector reads (``_Oracle``): each rendered pose and the views' matrices, and the
    rollout's plan, recorded into the returned dict as eval's rollouts run."""
    import xspine_model.evaluation.evaluate as evaluate
    import xspine_model.evaluation.rollout as rollout

    state = {}
    observe, real_rollout = rollout.observe, rollout.rollout

    def spy(scene, pose, views, noise=None):
        state["pose"], state["P"] = pose.copy(), np.stack([scene.cameras[v].P for v in views])
        return observe(scene, pose, views, noise)

    def with_target(scene, views, policy, start, tgt, *a, **k):
        state["tgt"] = tgt
        return real_rollout(scene, views, policy, start, tgt, *a, **k)

    monkeypatch.setattr(rollout, "observe", spy)
    monkeypatch.setattr(evaluate, "rollout", with_target)
    return state


def test_the_control_law_with_perfect_landmarks_grades_a(tiny_store, monkeypatch):
    """Triangulation + phase logic + step bounds, with the detector replaced by exact projections."""
    import xspine_model.evaluation.evaluate as evaluate

    state = _spy_on_rollouts(monkeypatch)
    policy = _landmark_policy(tiny_store)
    policy.detect = _Oracle(policy, state, bad_view=0, bad_px=8.0)  # the AP view's tip 8 px off
    policy.name, policy.meta = "oracle", {}
    sightings = []
    locate = policy.locate

    def recorded(obs):
        seen = locate(obs)
        sightings.append(seen[0])  # the tip's
        return seen

    policy.locate = recorded
    monkeypatch.setattr(evaluate, "make_policy", lambda spec, run, *mode: policy)
    rows = evaluate.evaluate(str(tiny_store), None, split="all", run="oracle", limit=4)
    assert all(r["grade"] == "A" and r["inserted"] for r in rows), [(r["grade"], r["entry_mm"]) for r in rows]
    assert max(r["entry_mm"] for r in rows) < 1.0 and max(r["angle_deg"] for r in rows) < 1.0
    assert all(r["phase_reached"] == "insertion" and r["steps"] < r["max_steps"] for r in rows)  # it stopped itself
    planned = {
        r["trajectory"]: np.linalg.norm(np.subtract(r["target_mm"], r["entry_mm"])) for r in _trajectories(tiny_store)
    }
    assert all(abs(r["depth_mm"] - planned[r["trajectory"]]) < 1.0 for r in rows)  # stopped at the target depth
    triangulated = [s for s in sightings if s.tri is not None]
    assert sum(0 not in s.views for s in triangulated) > 0.5 * len(triangulated)  # the bad AP tip was dropped
    assert any(s.tri is None and s.views for s in sightings)  # steps with the tip on one ray only


def test_with_check_shots_the_control_law_finishes_a_pedicle_on_a_few_shots(tiny_store, monkeypatch):
    """Perfect landmarks, and a shot only where the controller asks for one (``check_shots``): between
    shots it moves on its own commands, so it still grades A and stops at the target depth, on a
    handful of shots; and on one shot, the rest open-loop, where that shot shows it the tip."""
    import xspine_model.evaluation.evaluate as evaluate

    state = _spy_on_rollouts(monkeypatch)
    policy = _landmark_policy(tiny_store, check_shots=True)
    policy.detect = _Oracle(policy, state)
    policy.name, policy.meta = "oracle", {}
    rows = evaluate.evaluate(str(tiny_store), None, split="all", policy=policy, limit=4)
    assert all(r["grade"] == "A" and r["complete"] for r in rows), [(r["grade"], r["depth_error_mm"]) for r in rows]
    assert all(4 <= r["shots"] <= 10 and 3 * r["shots"] < r["steps"] for r in rows), [
        (r["shots"], r["steps"]) for r in rows
    ]
    assert all(r["images"] == 4 * r["shots"] and not r["out_of_shots"] for r in rows)
    # one shot: the study's "two initial views", the rest open-loop on its own estimates (told that
    # no shot is left, it asks for none); perfect landmarks and exact motion still finish the pedicle
    one = evaluate.evaluate(str(tiny_store), None, split="all", policy=policy, limit=4, shots=1)
    assert all(r["shots"] == 1 and not r["out_of_shots"] and r["max_shots"] == 1 for r in one)
    # a start whose tip the one shot does not fix is never driven into the bone blind
    assert all(r["complete"] or not r["inserted"] for r in one), [(r["grade"], r["inserted"]) for r in one]
    assert sum(r["complete"] for r in one) >= len(one) / 2
    assert all(r["max_shots"] == 0 for r in rows)


def test_the_controller_finds_a_tip_no_view_sees_or_one_sees_along_a_ray():
    """Hand-built views: a start whose tip lies outside every image makes the policy advance along its own
    shaft (the probe) until a view sees it; a tip seen by the AP views alone, along one ray, is placed where
    that ray enters the LAT view's field, on the source's side (``_outside``), not at the ray's far end; a tip
    seen by the LAT view alone is placed at the AP field's edge on the pedicle's side (a right pedicle's
    cannula is on the patient's right), not on the LAT source's side."""
    from xspine_model.policies.landmarks import TIP, Controller, Sighting

    ap, lat, P, cfg, stats, Obs, entry, target, anatomy = _hand_built()

    def seen(tip_uv=None, tip_views=()):
        out = anatomy()
        if tip_uv is not None:
            out[TIP] = Sighting(None, list(tip_views), tip_uv)
        return out

    c = Controller(cfg, stats, Obs)
    a = c.step(seen())  # no view sees the tip: advance along the shaft, half a navigation step
    assert a[2] == pytest.approx(0.5 * stats.step_mm) and not a[[0, 1, 3, 4, 5, 6]].any() and a[7] == 1.0
    for _ in range(100):
        c.step(seen())
    assert c.probed == pytest.approx(cfg.probe_mm)  # at most probe_mm, then it holds still
    assert not c.step(seen())[:7].any()
    # the AP view alone sees a tip 60 mm in front of the entry (towards the AP source, outside the LAT image)
    tip = entry - np.array([0.0, 60.0, 0.0]) + np.array([0.0, 0.0, 3.0])
    c = Controller(cfg, stats, Obs)
    c.step(seen(project(P, tip), [0]))
    source = ap.source
    ray = (tip - source) / np.linalg.norm(tip - source)
    assert np.linalg.norm(np.cross(c.tip - source, ray)) < 1e-6  # on the AP view's ray
    h = lat.P @ np.append(c.tip, 1.0)
    u = h[0] / h[2]
    assert -6.0 < u < -0.5 or lat.width - 0.5 < u < lat.width + 6.0  # just outside the LAT image, where it enters
    assert (c.tip - source) @ ray < (entry - source) @ ray  # on the source's side of the entry
    # the LAT view alone sees a tip beside the patient, outside the AP image: the LAT ray crosses the AP
    # field twice, and the tip is put at the crossing on the pedicle's side, whichever side the source is on
    for side, x in ((1, 75.0), (0, -75.0)):

        class Sided(Obs):
            pass

        Sided.side = side
        tip = np.array([x, -12.0, 2.0])
        h = ap.P @ np.append(tip, 1.0)
        assert not -0.5 < h[0] / h[2] < ap.width - 0.5  # the AP view cannot see it
        c = Controller(cfg, stats, Sided)
        c.step(seen(project(P, tip), [1]))
        ray = (tip - lat.source) / np.linalg.norm(tip - lat.source)
        assert np.linalg.norm(np.cross(c.tip - lat.source, ray)) < 1e-6  # on the LAT view's ray
        assert np.sign(c.tip[0]) == np.sign(x) and 40.0 < abs(c.tip[0]) < 60.0, (side, c.tip)  # at the AP field's edge


def test_a_crop_detection_its_full_view_rules_out_is_not_the_tip():
    """Hand-built: the LAT view sees the tip outside its crop's window, and the crop (same source)
    reports a tip at its centre, something else. The tip is put on the full view's ray, as where
    the crop sees nothing; two detections of one source that agree are both kept."""
    from xspine_model.policies.landmarks import TIP, Controller, Sighting

    ap, lat, P2, cfg, stats, Obs2, entry, target, anatomy2 = _hand_built()
    crop = crop_camera(lat, np.stack([entry, target]), 128, 8.0, CarmParams().sid_mm)
    P = np.stack([ap.P, lat.P, crop.P])

    class Obs(Obs2):
        projections, views = P, ("ap", "lat", "lat-crop")

    def seen(tip_uv, views):
        out = [Sighting(s.tri, s.views, np.vstack([s.uv, project(P[2:], s.tri.point) if s.tri else [[np.nan] * 2]]))
               for s in anatomy2()]  # fmt: skip
        out[TIP] = Sighting(None, views, tip_uv)
        return out

    tip = np.array([-70.0, -20.0, 45.0])  # beside the patient, in the LAT view, outside its crop and the AP view
    uv = project(P, tip)
    assert not Controller(cfg, stats, Obs)._inside(tip[None], [0, 2])[0]
    assert Controller(cfg, stats, Obs)._inside(tip[None], [1])[0]
    false = uv.copy()
    false[2] = [64.0, 64.0]  # the crop's false tip
    lone, both = Controller(cfg, stats, Obs), Controller(cfg, stats, Obs)
    lone.step(seen(uv, [1]))
    both.step(seen(false, [1, 2]))
    ray = (tip - lat.source) / np.linalg.norm(tip - lat.source)
    assert np.linalg.norm(np.cross(both.tip - lat.source, ray)) < 1e-6  # on the LAT view's ray
    assert np.allclose(both.tip, lone.tip)
    # a tip inside the crop, seen by both at the same ray: both kept
    inside = entry + np.array([-40.0, 0.0, 0.0])
    s = Sighting(None, [1, 2], project(P, inside))
    assert Controller(cfg, stats, Obs)._plausible(s).views == [1, 2]


def test_check_shots_move_an_unfixed_tip_a_bounded_distance_between_shots():
    """Hand-built, with check shots: a probe for an unseen tip, and a tip one direction sees along a
    ray only, each take their next shot after ``check_unfixed_mm`` of commanded motion, not at every
    step (which spent a budget in a few probe steps) and not after the motion bound's 50 mm; a
    triangulated tip moves on to its phase's end, which a shot checks after a long move and the
    prediction settles after a short one (``Controller._fresh``)."""
    from dataclasses import replace

    from xspine_model.policies.landmarks import TIP, Controller, Sighting

    ap, lat, P, cfg, stats, Obs, entry, target, anatomy = _hand_built()
    cfg = replace(cfg, check_shots=True)
    c = Controller(cfg, stats, Obs)
    assert c.wants_shot  # nothing seen yet
    c.step(anatomy())  # the shot sees the anatomy, not the tip: probe
    blind = 0
    while not c.wants_shot:
        a = c.step(None)
        assert a[2] == pytest.approx(0.5 * stats.step_mm) and a[7] == 1.0
        blind += 1
    assert blind == int(np.ceil(cfg.check_unfixed_mm / (0.5 * stats.step_mm)))
    # the tip seen by the AP view alone: driven at most check_unfixed_mm before the next shot
    tip = entry - np.array([0.0, 60.0, 0.0])
    c = Controller(cfg, stats, Obs)
    out = anatomy()
    out[TIP] = Sighting(None, [0], project(P, tip))
    c.step(out)
    moved = 0.0
    while not c.wants_shot:
        a = c.step(None)
        moved += float(np.linalg.norm(a[0:3] + np.array([0.0, 0.0, a[6]])))
    assert cfg.check_unfixed_mm <= moved <= cfg.check_unfixed_mm + stats.step_mm
    # triangulated 30 mm from the entry: open-loop to the entry's neighbourhood
    c = Controller(cfg, stats, Obs)
    out = anatomy()
    tip = entry - np.array([0.0, 30.0, 0.0])
    out[TIP] = Sighting(triangulate(P, project(P, tip)), [0, 1], project(P, tip))
    c.step(out)
    steps = 0
    while not c.wants_shot and steps < 100:
        c.step(None)
        steps += 1
    assert np.linalg.norm(c._predicted()[0] - entry) < 2 * cfg.tol_mm and steps > 10
    assert c.phase == "navigation"  # 30 mm blind: its end is checked by a shot
    # a shot that shows the tip 1 mm short of the entry: the step there ends navigation on the
    # prediction (0.02 mm of motion error), with no second shot
    c = Controller(cfg, stats, Obs)
    out = anatomy()
    tip = entry - np.array([0.0, 1.0, 0.0])
    out[TIP] = Sighting(triangulate(P, project(P, tip)), [0, 1], project(P, tip))
    c.step(out)
    assert c.phase == "navigation" and not c.wants_shot
    c.step(None)
    assert c.phase == "orientation"


def test_a_tip_detection_that_ignores_the_commands_is_dropped_for_the_probe():
    """The motion check, hand-built: a tip triangulated at the same point every step while the policy
    drives it (a false positive on a fixed structure) is dropped after a few steps, the policy probes
    along its shaft as when no view sees the tip, and that detection stays ignored; a tip that moves
    as commanded is never dropped."""
    from xspine_model.policies.landmarks import TIP, Controller, Sighting
    from xspine_model.policies.landmarks.controller import GHOST_STEPS

    _, _, P, cfg, stats, Obs, entry, target, anatomy = _hand_built()

    def seen(tip):
        out = anatomy()
        out[TIP] = Sighting(triangulate(P, project(P, tip)), [0, 1], project(P, tip))
        return out

    ghost = entry + np.array([20.0, -25.0, 5.0])  # 33 mm from the entry: navigation drives hard
    c = Controller(cfg, stats, Obs)
    actions = [c.step(seen(ghost)) for _ in range(GHOST_STEPS + 3)]
    assert c.ghost is not None and c.tip is None
    assert actions[-1][2] == pytest.approx(0.5 * stats.step_mm) and not actions[-1][[0, 1, 3, 4, 5, 6]].any()
    assert c.step(seen(ghost))[2] == pytest.approx(0.5 * stats.step_mm)  # still ignored: probing
    # the real tip coming into view elsewhere is taken up again
    c.step(seen(entry + np.array([0.0, -30.0, 0.0])))
    assert c.tip is not None and np.linalg.norm(c.tip - (entry + np.array([0.0, -30.0, 0.0]))) < 1e-6
    # a tip that follows the commands: never dropped, and it reaches the entry
    c, tip = Controller(cfg, stats, Obs), ghost.copy()
    for _ in range(40):
        a = c.step(seen(tip))
        tip = tip + c.rot @ (a[0:3] + np.array([0.0, 0.0, a[6]]))
    assert c.ghost is None and np.linalg.norm(tip - entry) < 1.0
    # inserting, a tip seen late at the cortex is not dropped: the check is for navigation
    c = Controller(cfg, stats, Obs)
    for _ in range(3):
        c.step(seen(entry))
    c.phase, c.in_phase = "insertion", 1
    for _ in range(GHOST_STEPS + 4):
        a = c.step(seen(entry))
    assert c.ghost is None and c.phase in ("insertion", "done")


def test_with_check_shots_a_tip_seen_still_shot_after_shot_is_dropped():
    """The motion check across shots: with check shots the tip is triangulated at the shots alone, so
    a false tip at one point at two shots with a blind drive between them is dropped for the probe;
    a tip that moved as commanded between the shots is kept."""
    from dataclasses import replace

    from xspine_model.policies.landmarks import TIP, Controller, Sighting

    _, _, P, cfg, stats, Obs, entry, target, anatomy = _hand_built()
    cfg = replace(cfg, check_shots=True)

    def seen(tip):
        out = anatomy()
        out[TIP] = Sighting(triangulate(P, project(P, tip)), [0, 1], project(P, tip))
        return out

    for ghost in (True, False):
        c, tip = Controller(cfg, stats, Obs), entry + np.array([20.0, -25.0, 5.0])
        a = c.step(seen(tip))
        steps = 0
        while not c.wants_shot:
            tip = tip + c.rot @ (a[0:3] + np.array([0.0, 0.0, a[6]]))  # the motion is the command
            a = c.step(None)
            steps += 1
        assert steps > 8
        c.step(seen(entry + np.array([20.0, -25.0, 5.0]) if ghost else tip))
        assert (c.ghost is not None and c.tip is None) == ghost


def test_the_policy_never_sees_the_plan_or_the_pose(tiny_store):
    """Scrambling the plan and the pose fields handed to the rollout changes nothing it does."""
    from xspine_data.episode_scene import Target
    from xspine_data.motion import frame
    from xspine_data.scenes import open_scene, vertebra_frame
    from xspine_data.store import Store
    from xspine_model.evaluation.evaluate import store_settings
    from xspine_model.evaluation.rollout import rollout

    store = Store(tiny_store)
    sim, ep = store_settings(store)
    row = next(r for r in store.read_table("trajectories").to_pylist() if r["accepted"])
    scene = open_scene(store, row["subject"], row["level"], sim)
    vf = vertebra_frame(store, row["subject"], row["level"])
    entry, target = np.array(row["entry_mm"]), np.array(row["target_mm"])
    axis = (target - entry) / np.linalg.norm(target - entry)
    start = frame(entry - 30.0 * axis, axis, vf.right)
    policy = _landmark_policy(tiny_store, vis_threshold=0.0)  # untrained, but it uses every view: it moves
    true = Target(row["trajectory"], row["side"], entry, target, vf.right, vf.isocentre, vf.ap_beam)
    rng = np.random.default_rng(5)
    scrambled = Target(
        row["trajectory"],
        row["side"],
        rng.normal(size=3) * 50,
        rng.normal(size=3) * 50,
        rng.normal(size=3),
        rng.normal(size=3),
        rng.normal(size=3),
    )
    a = rollout(scene, ep.views, policy, start, true, 12, level=row["level"])
    b = rollout(scene, ep.views, policy, start, scrambled, 12, level=row["level"])
    assert a.steps == b.steps and np.array_equal(a.poses, b.poses)
    assert not np.allclose(a.poses[-1], start)  # it did act
    from dataclasses import fields

    from xspine_model.policies import Observation

    # the images, the calibration, what the procedure knows (the side and the treated level) and the
    # shots its budget still allows
    fields_seen = {f.name for f in fields(Observation)}
    assert fields_seen == {"t", "images", "projections", "views", "side", "level", "shots_left"}


def test_landmark_training_checkpoint_and_eval_end_to_end(tiny_store, tmp_path):
    from typer.testing import CliRunner

    from xspine_model.cli import app
    from xspine_model.training import checkpoint

    cfg = tmp_path / "lm.toml"
    cfg.write_text(
        'name = "lm"\n[model]\nkind = "landmarks"\nwidth = 4\n'
        "[train]\nbatch = 4\nepochs = 2\nsamples_per_epoch = 8\nval_samples = 4\nlr = 1e-3\nworkers = 0\n"
    )
    run = tmp_path / "run"
    runner = CliRunner()
    r = runner.invoke(
        app, ["train", "--store", str(tiny_store), "--out", str(run), "--config", str(cfg), "--no-progress"]
    )
    assert r.exit_code == 0, r.output
    log = (run / "log.csv").read_text().splitlines()
    assert log[0].startswith("epoch,step,train_loss,train_px,train_ce,train_vis,val_loss") and len(log) == 3
    policy, stats, meta = checkpoint.load(run / "checkpoints" / "best.safetensors")
    assert meta["kind"] == "landmarks" and policy.cfg.width == 4 and stats.step_mm > 0 and len(stats.phase_steps) == 3
    # the level prior: every crop frames its vertebra, so the entry and target sit near its middle
    eps = Episodes(tiny_store, split="train")
    size = eps.open(eps.ids[0]).images_at(0).shape[-1]  # square views
    assert set(stats.prior) <= {"left", "right"} and stats.prior
    for per_view in stats.prior.values():
        for view in ("ap-crop", "lat-crop"):
            for mark in ("entry", "target"):
                mu_u, mu_v, sd_u, sd_v = per_view[view][mark]
                assert abs(mu_v - (size - 1) / 2) < size / 4 and 0 < mu_u < size and sd_u >= 1 and sd_v >= 1
    # a run from before the prior: restat puts it back into every checkpoint, weights untouched
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    best = run / "checkpoints" / "best.safetensors"
    weights = load_file(str(best))
    for path in (run / "checkpoints").glob("*.safetensors"):
        with safe_open(str(path), framework="pt") as f:
            meta_old = dict(f.metadata())
        old_stats = json.loads(meta_old["stats"])
        del old_stats["prior"]
        save_file(load_file(str(path)), str(path), metadata={**meta_old, "stats": json.dumps(old_stats)})
    assert checkpoint.load(best)[1].prior is None
    r = runner.invoke(app, ["restat", str(run), "--store", str(tiny_store)])
    assert r.exit_code == 0, r.output
    again = checkpoint.load(best)[1]
    assert again.prior == stats.prior and again.step_mm == stats.step_mm
    assert all(torch.equal(weights[k], v) for k, v in load_file(str(best)).items())
    other = tmp_path / "other.json"
    (other).write_text((run / "config.json").read_text().replace('"dataset_digest": "', '"dataset_digest": "x'))
    (run / "config.json").rename(tmp_path / "config.keep")
    other.rename(run / "config.json")
    r = runner.invoke(app, ["restat", str(run), "--store", str(tiny_store)])
    assert r.exit_code == 1 and "cannot be recomputed from this store" in r.output
    (tmp_path / "config.keep").replace(run / "config.json")
    out = tmp_path / "lm.parquet"
    r = runner.invoke(
        app,
        [
            "eval",
            str(run),
            "--store",
            str(tiny_store),
            "--split",
            "all",
            "--limit",
            "1",
            "--max-steps",
            "5",
            "--out",
            str(out),
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    import pandas as pd

    row = pd.read_parquet(out).iloc[0]
    assert row["policy"] == "landmarks" and row["max_steps"] == 5 and row["steps"] <= 5
    r = runner.invoke(
        app,
        [
            "eval",
            str(run),
            "--policy",
            "act",
            "--store",
            str(tiny_store),
            "--split",
            "all",
            "--out",
            str(tmp_path / "x.parquet"),
        ],
    )
    assert r.exit_code == 1 and "a landmarks checkpoint" in r.output
    r = runner.invoke(
        app,
        [
            "diagnose",
            str(run),
            "--store",
            str(tiny_store),
            "--split",
            "train",
            "--frames",
            "3",
            "--out",
            str(tmp_path / "diag"),
        ],
    )
    assert r.exit_code == 0, r.output
    lm = pd.read_parquet(tmp_path / "diag" / "landmarks.parquet")
    assert set(lm["landmark"]) == {"tip", "shaft", "entry", "target"} and (tmp_path / "diag" / "actions.png").exists()
    acts = pd.read_parquet(tmp_path / "diag" / "actions.parquet")
    assert {"error", "baseline", "phase", "dim"} <= set(acts.columns)
    assert set(lm["split"]) == set(acts["split"]) == {"train"} and len(lm) == 3 * 4 * 4  # train once, not twice
    episodes = pd.read_parquet(tiny_store / "manifests" / "episodes.parquet")
    train = episodes[episodes["split"] == "train"]
    assert set(zip(lm["subject"], lm["level"])) <= set(zip(train["subject"], train["level"].astype(str)))
    # a store of held-out subjects (every episode test, as [splits] hold_out makes a real CT's own
    # store): diagnosed beside the train split of the store the run's config.json records
    import shutil

    held = tmp_path / "held"
    shutil.copytree(tiny_store, held)
    table = pd.read_parquet(held / "manifests" / "episodes.parquet")
    table["split"] = "test"
    table.to_parquet(held / "manifests" / "episodes.parquet")
    base = ["diagnose", str(run), "--store", str(held), "--frames", "2", "--out", str(tmp_path / "d2")]
    r = runner.invoke(app, [*base, "--split", "all"])
    assert r.exit_code == 0, r.output
    acts = pd.read_parquet(tmp_path / "d2" / "actions.parquet")
    assert list(dict.fromkeys(acts["split"])) == ["train", "all"] and len(acts) == 2 * 2 * 7
    r = runner.invoke(app, [*base, "--split", "all", "--train-store", str(held)])  # no train split there
    assert r.exit_code == 1 and "--train-store" in r.output


def test_diagnose_baseline_is_the_phase_mean():
    """Hand-built episodes: the baseline predicts each phase's own mean action, not the global one."""
    from types import SimpleNamespace

    from xspine_model.evaluation.diagnose import phase_means

    one = SimpleNamespace(actions=np.array([[1.0, 0.0], [3.0, 0.0], [0.0, 4.0]]), phase=np.array([0, 0, 1]))
    two = SimpleNamespace(actions=np.array([[0.0, 2.0], [0.0, 0.0], [5.0, 5.0]]), phase=np.array([1, 2, 2]))
    eps = SimpleNamespace(ids=["a", "b"], open={"a": one, "b": two}.__getitem__)
    assert np.allclose(phase_means(eps), [[2.0, 0.0], [0.0, 3.0], [2.5, 2.5]])


def test_frames_of_an_empty_split_are_a_clear_error(tiny_store):
    from xspine_data.dataset import Episodes
    from xspine_data.errors import InputError
    from xspine_model.evaluation.diagnose import _frames

    assert len(_frames(Episodes(tiny_store), 5, 0)) == 5
    with pytest.raises(InputError, match="no episodes in this split"):
        _frames(Episodes(tiny_store, split="nosuch"), 5, 0)


def test_landmark_configs_are_checked():
    from xspine_data.errors import ConfigError
    from xspine_model.config import RunConfig, load_config

    cfg = load_config(REPO / "pipelines" / "landmarks.toml")
    assert cfg.model.kind == "landmarks" and cfg.model.stride == 4
    with pytest.raises(ConfigError, match="an AP and a LAT view"):
        RunConfig.from_dict({"model": {"kind": "landmarks", "views": ["ap", "ap-crop"]}})
    with pytest.raises(ConfigError, match="stride 2 or 4"):
        RunConfig.from_dict({"model": {"kind": "landmarks", "stride": 8}})
    with pytest.raises(ConfigError, match="policy kind"):
        RunConfig.from_dict({"model": {"kind": "diffusion"}}, "x.toml")
    with pytest.raises(ConfigError, match="unknown key"):
        RunConfig.from_dict({"model": {"kind": "landmarks", "hidden": 3}})


def test_the_view_highpass_takes_a_smooth_density_away_and_keeps_an_edge():
    """``[model] highpass_px``: a density 60 px across over a view changes the high-passed view by
    a tenth of what it changes the raw one, while a 2 px wide bar keeps most of its contrast."""
    from xspine_model.policies.landmarks.config import Stats, highpass

    yy, xx = np.mgrid[:128, :128].astype(np.float32)
    bar = np.where(np.abs(xx - 64) < 1.5, 1.0, 0.0).astype(np.float32)[None]
    blob = np.exp(-((xx - 50) ** 2 + (yy - 70) ** 2) / (2 * 30.0**2)).astype(np.float32)[None]
    base, covered = highpass(bar, 6.0), highpass(bar + blob, 6.0)
    assert np.abs(covered - base).max() < 0.1 * np.abs(blob).max()
    assert base[0, 64, 64] > 0.6
    assert np.array_equal(highpass(bar, 0.0), bar)  # off
    s = Stats(0.5, 2.0, 1.0, 0.1, 1.0, (1, 2, 3), highpass_px=6.0)
    assert Stats.from_dict(s.to_dict()) == s
    assert "highpass_px" not in Stats(0.5, 2.0, 1.0, 0.1, 1.0, (1, 2, 3)).to_dict()  # older runs read back alike
    np.testing.assert_allclose(s.normalise_images(bar + blob), (covered - 0.5) / 2.0, atol=1e-6)


def test_the_highpass_channel_is_scipys_highpass_beside_the_view():
    """``[model] highpass_channel_px``: the detector's blur in torch agrees with scipy's (a second
    formulation) at the border too, and the detector then reads two channels."""

    from xspine_model.policies.landmarks import Config, Detector
    from xspine_model.policies.landmarks.config import highpass
    from xspine_model.policies.landmarks.detector import gaussian_blur

    x = np.random.default_rng(0).standard_normal((2, 1, 40, 52)).astype(np.float32)
    ours = x - gaussian_blur(torch.from_numpy(x), 3.5).numpy()
    np.testing.assert_allclose(ours, highpass(x, 3.5), atol=1e-5)
    det = Detector(Config(width=4, views=("ap", "lat"), highpass_channel_px=3.5))
    assert det.down[0][0].in_channels == 2
    assert Detector(Config(width=4, views=("ap", "lat"))).down[0][0].in_channels == 1
    heat, vis = det(torch.from_numpy(x[:, :, :32, :32]), torch.tensor([0, 1]), torch.tensor([0, 1]))
    assert heat.shape == (2, 4, 8, 8) and vis.shape == (2, 4)
    from xspine_data.errors import ConfigError

    with pytest.raises(ConfigError, match="highpass_channel_px"):
        Config(highpass_channel_px=-1.0)
