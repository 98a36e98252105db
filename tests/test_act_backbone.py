"""ACT with a backbone pretrained on the store's labels: camera tokens against hand-built
cameras, the heatmap spread against its analytic values, the landmark tokens against the
landmark policy's own read-out, and a backbone run trained, checkpointed and rolled out."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from scipy.spatial.transform import Rotation

from xspine_data.anatomy.levels import procedure_index
from xspine_data.dataset import Episodes
from xspine_data.errors import ConfigError
from xspine_model.config import load_config
from xspine_model.policies.act import tokens
from xspine_model.policies.landmarks import spread
from xspine_model.training import checkpoint


def _camera(K, R, C):
    return K @ R @ np.c_[np.eye(3), -np.asarray(C, float)]


def test_a_projection_matrix_decomposes_into_its_parts_whatever_its_scale_and_sign():
    K = np.array([[650.0, 0.0, 60.0], [0.0, 640.0, 70.0], [0.0, 0.0, 1.0]])
    R = Rotation.from_euler("xyz", [20, -35, 110], degrees=True).as_matrix()
    C = np.array([300.0, -900.0, 120.0])
    for scale in (1.0, -3.0, 0.01):
        k, r, c = tokens.decompose(scale * _camera(K, R, C))
        np.testing.assert_allclose(k, K, atol=1e-9)
        np.testing.assert_allclose(r, R, atol=1e-12)
        np.testing.assert_allclose(c, C, atol=1e-9)


def test_camera_features_mean_the_same_in_every_scan_and_find_the_isocentre():
    iso = np.array([10.0, -40.0, 250.0])
    K = np.array([[640.0, 0.0, 64.0], [0.0, 640.0, 60.0], [0.0, 0.0, 1.0]])
    r_ap = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # beam along -y... any rotation will do
    r_lat = Rotation.from_euler("y", 90, degrees=True).as_matrix() @ r_ap
    P = np.stack([_camera(K, r, iso - 700.0 * r[2]) for r in (r_ap, r_lat)])  # sources 700 mm before iso
    f = tokens.camera_features(P, (128, 128))
    assert f.shape == (2, tokens.CAMERA_FEATURES) and f.dtype == np.float32
    np.testing.assert_allclose(f[:, 13], 0.7, atol=1e-5)  # the source distance, in metres
    np.testing.assert_allclose(f[0, :9], r_ap.ravel(), atol=1e-6)
    np.testing.assert_allclose(f[0, 9:13], [5.0, 5.0, 0.0, 60 / 128 - 0.5], atol=1e-6)
    # moving the scan's origin (world point x -> x - o) changes P, never the features
    o = np.array([123.0, -45.0, 678.0])
    moved = P @ np.block([[np.eye(3), o[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
    np.testing.assert_allclose(tokens.camera_features(moved, (128, 128)), f, atol=1e-5)
    # a view and its crop look along one direction: no isocentre, the distance is 0
    crop = np.stack([P[0], np.array([[2.0, 0, -60], [0, 2.0, -50], [0, 0, 1]]) @ P[0]])
    assert np.all(tokens.camera_features(crop, (128, 128))[:, 13] == 0)


def test_a_shifted_view_projects_every_point_shifted():
    P = np.stack([_camera(np.diag([500.0, 500.0, 1.0]), np.eye(3), [0, 0, -800.0])] * 2)
    x = np.array([12.0, -7.0, 30.0, 1.0])
    moved = tokens.shifted(P, np.array([[3, -2], [0, 5]]))
    for v, (du, dv) in enumerate([(3, -2), (0, 5)]):
        before, after = P[v] @ x, moved[v] @ x
        np.testing.assert_allclose(after[:2] / after[2], before[:2] / before[2] + [du, dv], atol=1e-9)


def test_the_heatmap_spread_is_zero_for_one_cell_and_analytic_for_a_flat_map():
    s, h, w = 4, 6, 10
    one = torch.full((h, w), -1e4)
    one[2, 3] = 0.0
    assert float(spread(one, s)) == pytest.approx(0.0, abs=1e-6)
    # uniform over cell centres: variance s^2 (n^2 - 1) / 12 along each axis
    flat = float(spread(torch.zeros(h, w, dtype=torch.float64), s))
    assert flat == pytest.approx(s * np.sqrt((w * w - 1) / 12 + (h * h - 1) / 12), rel=1e-9)


@pytest.fixture(scope="module")
def landmark_run(tiny_store, tmp_path_factory):
    """A landmark run on the tiny store (width 4, two short epochs), conditioned on the treated level
    (its FiLM and its prior, as the recipe's): the backbone."""
    from xspine_model.training.train import train

    cfg = tmp_path_factory.mktemp("lmcfg") / "lm.toml"
    cfg.write_text(
        'name = "lm"\n[model]\nkind = "landmarks"\nwidth = 4\n'
        "[train]\nbatch = 4\nepochs = 2\nsamples_per_epoch = 8\nval_samples = 4\nlr = 1e-3\nworkers = 0\n"
    )
    run = tmp_path_factory.mktemp("lm") / "run"
    train(str(tiny_store), str(run), load_config(cfg), progress=False)
    return run


def _act_config(tmp_path, backbone, **model):
    extra = "".join(f"{k} = {json.dumps(v)}\n" for k, v in model.items())
    cfg = tmp_path / "act.toml"
    cfg.write_text(
        f'name = "act-lm"\n[model]\nkind = "act"\nbackbone = "{backbone}"\nhidden = 32\nfeedforward = 64\n'
        f"heads = 4\nencoder_layers = 1\nvae_layers = 1\nlatent = 8\nchunk = 6\ndropout = 0.0\n{extra}"
        "[train]\nbatch = 4\nepochs = 2\nsamples_per_epoch = 16\nval_samples = 8\nlr = 1e-3\nworkers = 0\n"
    )
    return cfg


def _train_on_a_copy(tiny_store, landmark_run, tmp_path, **model):
    """ACT's recipe (and ``model``) trained through the CLI on a
    copy of the landmark run: (the copy, the run, the CLI runner, the train arguments)."""
    from typer.testing import CliRunner

    from xspine_model.cli import app

    backbone = tmp_path / "backbone"
    shutil.copytree(landmark_run, backbone)
    cfg = _act_config(tmp_path, backbone, **model)
    run = tmp_path / "run"
    runner = CliRunner()
    args = ["train", "--store", str(tiny_store), "--out", str(run), "--config", str(cfg), "--no-progress"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    return backbone, run, runner, args


def test_landmark_tokens_are_the_landmark_policys_own_read_out(tiny_store, landmark_run, tmp_path):
    from xspine_model.policies import act

    lm, lm_stats, _ = checkpoint.load(landmark_run / "checkpoints" / "best.safetensors")
    cfg = load_config(_act_config(tmp_path, landmark_run))
    eps = Episodes(tiny_store, split="train")
    stats = act.train_stats(eps, cfg)
    assert (stats.image_mean, stats.image_std) == (lm_stats.image_mean, lm_stats.image_std)
    model = act.Policy(cfg.model, stats)
    act.initialise(model, cfg)
    ep = eps.open(eps.ids[0])
    images = ep.images_at(3)
    side, level = int(ep.actions[0, 10]), str(ep.attrs["level"])
    assert lm.stats.level_prior[level]  # the treated level's prior (and its FiLM, as every detector)
    uv, vis = lm.detect(images, side, level)  # the landmark policy: float64, its level prior
    x = torch.from_numpy(stats.normalise_images(images))[None]
    _, uv2, vis2, spr = model.backbone(x, torch.tensor([side]), torch.tensor([procedure_index(level)]))
    np.testing.assert_allclose(uv2[0].numpy(), uv, atol=2e-3)
    np.testing.assert_allclose(vis2[0].numpy(), vis, atol=1e-5)
    assert spr.shape == vis2.shape and bool((spr >= 0).all())


def test_act_on_a_landmark_backbone_trains_checkpoints_and_rolls_out(tiny_store, landmark_run, tmp_path):

    from xspine_model.cli import app

    backbone, run, runner, args = _train_on_a_copy(tiny_store, landmark_run, tmp_path)
    policy, stats, meta = checkpoint.load(run / "checkpoints" / "last.safetensors")
    assert stats.backbone["checkpoint"] == str(backbone / "checkpoints" / "best.safetensors")
    # frozen: the detector inside the ACT checkpoint is the landmark run's, bit for bit
    lm, _, _ = checkpoint.load(backbone / "checkpoints" / "best.safetensors")
    for k, v in lm.detector.state_dict().items():
        assert torch.equal(policy.backbone.detector.state_dict()[k], v), k
    # the ACT checkpoint stands alone: it loads and acts with the landmark run gone
    shutil.rmtree(backbone)
    policy, _, _ = checkpoint.load(run / "checkpoints" / "best.safetensors")
    out = tmp_path / "eval.parquet"
    r = runner.invoke(
        app,
        ["eval", str(run), "--store", str(tiny_store), "--split", "all", "--limit", "2", "--out", str(out)],
    )
    assert r.exit_code == 0, r.output
    import pandas as pd

    rows = pd.read_parquet(out)
    assert len(rows) == 2 and set(rows["policy"]) == {"act"}
    # a fresh run whose backbone is gone, or changed since the statistics read it, is refused
    r = runner.invoke(app, [*args[:4], str(tmp_path / "run2"), *args[5:]])
    assert r.exit_code == 1 and "backbone" in r.output and "\n" not in r.output.strip()


def test_a_view_ablated_act_reads_its_views_as_the_full_backbone_does(tiny_store, landmark_run, tmp_path):
    """ACT on AP and LAT only, with a backbone trained on all four views: the detector runs on
    those two, each with its own conditioning, and reads them exactly as the four-view one."""
    from xspine_model.policies import act

    eps = Episodes(tiny_store, split="train")
    full = load_config(_act_config(tmp_path, landmark_run))
    part = load_config(_act_config(tmp_path, landmark_run, views=["ap", "lat"]))
    stats = act.train_stats(eps, full)
    m_full, m_part = act.Policy(full.model, stats), act.Policy(part.model, act.train_stats(eps, part))
    act.initialise(m_full, full)
    act.initialise(m_part, part)
    x = torch.from_numpy(stats.normalise_images(eps.open(eps.ids[0]).images_at(2)))[None]
    side, level = torch.tensor([1]), torch.tensor([procedure_index("L1")])
    _, uv, vis, _ = m_full.backbone(x, side, level)
    _, uv2, vis2, _ = m_part.backbone(x[:, [0, 1]], side, level)  # ap, lat
    torch.testing.assert_close(uv2, uv[:, [0, 1]])
    torch.testing.assert_close(vis2, vis[:, [0, 1]])


def test_a_backbone_that_never_saw_a_view_or_changed_is_refused(tiny_store, landmark_run, tmp_path):
    from xspine_model.policies import act
    from xspine_model.training.train import train

    eps = Episodes(tiny_store, split="train")
    two = tmp_path / "lm2.toml"
    two.write_text(
        'name = "lm2"\n[model]\nkind = "landmarks"\nwidth = 4\nviews = ["ap", "lat"]\n'
        "[train]\nbatch = 2\nepochs = 1\nsamples_per_epoch = 2\nval_samples = 2\nworkers = 0\n"
    )
    train(str(tiny_store), str(tmp_path / "lm2"), load_config(two), progress=False)
    cfg = load_config(_act_config(tmp_path, tmp_path / "lm2", views=["ap", "ap-crop"]))
    with pytest.raises(ConfigError, match=r"include \['ap-crop'\], which it was never trained on"):
        act.train_stats(eps, cfg)
    copy = tmp_path / "copy"
    shutil.copytree(landmark_run, copy)
    cfg = load_config(_act_config(tmp_path, copy))
    stats = act.train_stats(eps, cfg)
    model = act.Policy(cfg.model, stats)
    best = copy / "checkpoints" / "best.safetensors"
    best.write_bytes(best.read_bytes() + b" ")  # not the file the statistics describe
    with pytest.raises(ConfigError, match="changed"):
        act.initialise(model, cfg)
    # the recipe's detector is frozen: nothing of it is trained
    assert not any(p.requires_grad for n, p in model.named_parameters() if n.startswith("backbone."))


def test_act_with_memory_trains_on_cached_detector_outputs_equal_to_its_rollouts(tiny_store, landmark_run, tmp_path):
    """The recipe's memory: training caches the frozen detector's outputs per stored frame; the
    cached arrays are what the policy computes from the images, the cached running entry and
    target are what a rollout folds in frame by frame, and a stale file is rebuilt (the action
    frames come from the same memory in training and in a rollout)."""

    from xspine_model.cli import app
    from xspine_model.policies import Observation, act
    from xspine_model.policies.act import cache

    _, run, runner, args = _train_on_a_copy(tiny_store, landmark_run, tmp_path)
    policy, stats, _ = checkpoint.load(run / "checkpoints" / "best.safetensors")
    # a second run on the cache the first one built trains to the same weights, bit for bit
    again = tmp_path / "again"
    r = runner.invoke(app, [*args[:3], "--out", str(again), *args[5:]])
    assert r.exit_code == 0, r.output
    first, second = (load_file(p / "checkpoints" / "last.safetensors") for p in (run, again))
    assert first.keys() == second.keys()
    assert all(torch.equal(first[k], second[k]) for k in first)
    root = cache.folder(stats.backbone)
    eps = Episodes(tiny_store, split="train")
    assert {f"{eps.rows[i]['key']}.npz" for i in eps.ids} <= {p.name for p in root.iterdir()}
    eid = eps.ids[0]
    ep = eps.open(eid)
    reader = cache.Reader(root, {eid: eps.rows[eid]["key"]}, policy.views, stats.backbone["sha256"], memory=True)
    cached = reader.get(eid, ep.projections)
    side, level = int(ep.actions[0, 10]), str(ep.attrs["level"])
    policy.reset()
    for t in range(ep.steps):
        x = torch.from_numpy(stats.normalise_images(ep.images_at(t)))[None]
        enc = policy.encode(x, torch.tensor([side]), torch.tensor([procedure_index(level)]))
        for k in ("features", "uv", "vis", "spread"):
            np.testing.assert_allclose(cached[k][t], enc[k][0].numpy(), atol=1e-5, err_msg=k)
        obs = Observation(t, ep.images_at(t), ep.projections, tuple(policy.views), side, level)
        chunk = policy.chunk(obs)  # folds frame t into the rollout's memory
        np.testing.assert_allclose(policy.memory.sums / policy.memory.total[:, None], cached["memory"][t], atol=1e-4)
    # the last query from the images equals the same query from the cache
    batch = {
        k: torch.from_numpy(np.ascontiguousarray(cached[k][-1]))[None] for k in ("features", "uv", "vis", "spread")
    }
    batch["image_size"] = torch.from_numpy(cached["size"])
    P = torch.from_numpy(ep.projections)[None]
    cams = torch.from_numpy(tokens.camera_features(ep.projections, ep.image_shape))[None]
    memory = torch.from_numpy(cached["memory"][-1])[None]
    with torch.no_grad():
        pred, _, _ = policy(None, torch.tensor([side]), cameras=cams, projections=P, memory=memory, encoded=batch)
    np.testing.assert_allclose(stats.denormalise_actions(pred[0].numpy()), chunk, atol=1e-4)
    # a file another backbone wrote is rebuilt; a reader for another backbone refuses it
    path = root / f"{eps.rows[eid]['key']}.npz"
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    np.savez(path, **{**arrays, "sha256": np.array("0" * 64)})
    with pytest.raises(Exception, match="another backbone"):
        cache.Reader(root, {eid: eps.rows[eid]["key"]}, policy.views, stats.backbone["sha256"], True).get(
            eid, ep.projections
        )
    cache.build(policy.backbone, stats, eps, [eid], progress=False)
    with np.load(path) as f:
        assert str(f["sha256"]) == stats.backbone["sha256"]
        np.testing.assert_array_equal(f["uv"], arrays["uv"])  # the same detector, the same arrays
    # augmented images have no cached outputs: refused before training
    aug = load_config(tmp_path / "act.toml")  # the config _train_on_a_copy wrote
    aug = dataclasses.replace(aug, augment=dataclasses.replace(aug.augment, shift_px=2))
    with pytest.raises(ConfigError, match="no \\[augment\\]"):
        act.prepare(policy, aug, None, None)
    # and it rolls out (its memory reset per rollout)
    out = tmp_path / "eval.parquet"
    r = runner.invoke(
        app, ["eval", str(run), "--store", str(tiny_store), "--split", "all", "--limit", "1", "--out", str(out)]
    )
    assert r.exit_code == 0, r.output


def test_a_view_ablated_recipe_trains_on_what_its_detector_reads(tiny_store, landmark_run, tmp_path):
    """The recipe without its geometry (an AP-only ACT, which cannot triangulate): training reads
    the cached detector outputs of its views, and a window's prediction from them equals the one
    from that window's images."""
    from xspine_model.policies import act
    from xspine_model.policies.act import cache

    backbone = tmp_path / "backbone"
    shutil.copytree(landmark_run, backbone)
    views = ["ap", "ap-crop"]
    cfg_path = _act_config(tmp_path, backbone, views=views)
    cfg = load_config(cfg_path)
    from xspine_model.training.train import train

    train(str(tiny_store), str(tmp_path / "run"), cfg, progress=False)
    policy, stats, _ = checkpoint.load(tmp_path / "run" / "checkpoints" / "best.safetensors")
    eps = Episodes(tiny_store, split="train")
    root = cache.folder(stats.backbone)
    assert {f"{eps.rows[i]['key']}.npz" for i in eps.ids} <= {p.name for p in root.iterdir()}
    ds = act.dataset(str(tiny_store), "train", cfg, stats, 4, 0, eps.ids, training=True)
    act.prepare(policy, cfg, ds, None, progress=False)
    assert "features" in ds[0] and "memory" not in ds[0] and "images" not in ds[0]
    # the detector's outputs as cached, before the motion check masks ghost tips in them (the
    # check's masking against the rollout's: tests/test_act_sightings.py)
    keys = {i: eps.rows[i]["key"] for i in eps.ids}
    ds.reader = cache.Reader(root, keys, ds.views, stats.backbone["sha256"], memory=False, ghosts=None)
    item = ds[0]
    eid, t = ds.draw(0)
    ep = eps.open(eid)
    images = torch.from_numpy(stats.normalise_images(ep.images_at(t)[[ep.views.index(v) for v in views]]))[None]
    side = item["side"][None]
    encoded = {k: item[k][None] for k in ("features", "uv", "vis", "spread")}
    encoded["image_size"] = item["image_size"]
    policy.eval()
    with torch.no_grad():
        from_cache, _, _ = policy(None, side, cameras=item["cameras"][None], encoded=encoded)
        level = torch.tensor([procedure_index(ep.attrs["level"])])  # the cache read the episode's level
        from_images, _, _ = policy(images, side, cameras=item["cameras"][None], level=level)
    torch.testing.assert_close(from_cache, from_images, atol=1e-4, rtol=1e-4)
