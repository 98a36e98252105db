"""Real X-ray mode: reading calibrated images, the policy's views, the cannula on static images,
and run-xray end to end on foreign DRRs (other physics, written as DICOM)."""

import dataclasses
import json

import cv2
import numpy as np
import pandas as pd
import pytest
from PIL import Image

from xspine_data.episode_scene import Target, draw_start
from xspine_data.errors import InputError
from xspine_data.scenes import cameras, load_volume, vertebra_frame
from xspine_data.sim.carm import CarmParams, view_camera
from xspine_data.sim.scene import Scene
from xspine_data.store import Store
from xspine_model import xray
from xspine_model.evaluation.evaluate import _seed, store_settings
from xspine_model.xray.foreign import Physics, render_case


@pytest.fixture(scope="module")
def case(tiny_store):
    """The first accepted tiny trajectory, its frame and eval's first case (seed 0, repeat 0)."""
    st = Store(tiny_store)
    sim, ep = store_settings(st)
    rows = st.read_table("trajectories").to_pylist()
    r = next(x for x in rows if x["accepted"])
    by_side = {x["side"]: x for x in rows if x["subject"] == r["subject"] and x["level"] == r["level"]}
    vf = vertebra_frame(st, r["subject"], r["level"], by_side)
    seed = _seed(0, r["trajectory"], 0)
    start = draw_start(np.random.default_rng(seed), Target.of(r, vf), sim, ep, ep.init)
    return st, sim, ep, r, vf, seed, start


@pytest.fixture(scope="module")
def foreign(case, tmp_path_factory):
    st, sim, _, r, _, seed, start = case
    out = tmp_path_factory.mktemp("foreign")
    images, matrices = render_case(st, r, start.offsets, sim, Physics(image_px=96), seed, out)
    return images, matrices


def test_a_camera_is_recovered_from_its_projection_matrix():
    cam = view_camera(
        np.array([0.3, 0.9, 0.1]) / np.linalg.norm([0.3, 0.9, 0.1]),
        np.array([5.0, -40, 20]),
        np.array([0, 0, 1.0]),
        CarmParams(),
    )
    got = xray.camera_from_projection(3.7 * cam.P, cam.width, cam.height)  # any positive scale of P
    np.testing.assert_allclose(got.K, cam.K, atol=1e-6)
    np.testing.assert_allclose(got.world_to_camera, cam.world_to_camera, atol=1e-9)
    np.testing.assert_allclose(got.source, cam.source, atol=1e-6)


def test_singular_and_mirrored_matrices_are_refused():
    cam = view_camera(np.array([0, 1.0, 0]), np.zeros(3), np.array([0, 0, 1.0]), CarmParams())
    singular = cam.P.copy()
    singular[2, :3] = singular[0, :3]
    with pytest.raises(InputError, match="singular"):
        xray.camera_from_projection(singular, 256, 256, "m.json")
    flip = np.array([[-1.0, 0, 255], [0, 1, 0], [0, 0, 1]])  # a left-right flipped image
    for wrong in (flip @ cam.P, -cam.P):  # mirrored, or w < 0 in front
        with pytest.raises(InputError, match="mirrored"):
            xray.camera_from_projection(wrong, 256, 256, "m.json")


def test_line_integrals_from_dicom_png_and_tiff(tmp_path):
    from xspine_model.xray.foreign import write_dicom

    p = np.linspace(0.0, 6.0, 64 * 48).reshape(48, 64)
    i0 = 50000.0
    pixels = np.rint(i0 * np.exp(-p)).astype(np.uint16)
    write_dicom(tmp_path / "a.dcm", pixels, "test")
    got = xray.to_line_integrals(xray.read_pixels(tmp_path / "a.dcm"), "intensity", i0)
    assert (np.abs(got - p) <= 0.51 / pixels + 1e-5).all()  # 16-bit rounding of I: |dp| = |dI| / I
    cv2.imwrite(str(tmp_path / "a.png"), pixels)
    cv2.imwrite(str(tmp_path / "a.tif"), pixels)
    for f in ("a.png", "a.tif"):
        np.testing.assert_array_equal(xray.read_pixels(tmp_path / f), pixels)
    stored = np.rint(p * 4096).astype(np.uint16)  # xspine's own quantised line integrals
    cv2.imwrite(str(tmp_path / "p.png"), stored)
    np.testing.assert_allclose(xray.to_line_integrals(xray.read_pixels(tmp_path / "p.png"), "none"), p, atol=1.3e-4)
    import pydicom

    ds = pydicom.dcmread(str(tmp_path / "a.dcm"))
    ds.PhotometricInterpretation = "MONOCHROME1"
    ds.PixelData = (pixels.max() + pixels.min() - pixels).astype("<u2").tobytes()
    ds.save_as(str(tmp_path / "m1.dcm"))
    np.testing.assert_array_equal(xray.read_pixels(tmp_path / "m1.dcm"), pixels)
    with pytest.raises(InputError, match="cannot read"):
        (tmp_path / "bad.dcm").write_bytes(b"\0" * 128 + b"DICM" + b"\1" * 10)
        xray.read_pixels(tmp_path / "bad.dcm")


def test_the_policy_views_resampled_from_a_finer_image_match_the_simulators(case):
    """A DRR rendered at 3x the pixels, warped into each simulator view (the same source, turned and zoomed),
    against the simulator's own render of that view; the same camera gives the image back exactly."""
    st, sim, _, r, vf, _, _ = case
    vol = load_volume(st, r["subject"], r["import_key"])
    cams = cameras(vf, sim, None)
    sc = Scene(vol, cams, sim.spectrum(), sim.cannula, step_mm=sim.step_mm)
    fine_cams = cameras(vf, dataclasses.replace(sim, image_px=3 * sim.image_px), None, ("ap", "lat"))
    fine = Scene(vol, fine_cams, sim.spectrum(), sim.cannula, step_mm=sim.step_mm)
    for name, cam in cams.items():
        src = fine_cams[name.split("-")[0]]
        got = xray.warp_into(fine.anatomy(name.split("-")[0]), src, cam)
        inside = xray.warp_into(np.ones((src.height, src.width), np.float32), src, cam) > 0.999
        want = sc.anatomy(name)
        assert inside.mean() > 0.5
        assert np.corrcoef(got[inside], want[inside])[0, 1] > 0.99, name
        assert np.abs(got - want)[inside].mean() < 0.02 * (want.max() - want.min()), name
        np.testing.assert_allclose(xray.warp_into(want, cam, cam), want, atol=1e-6)


def test_the_cannula_on_a_static_image_matches_the_simulator(case):
    """The simulator's anatomy images as the 'real' ones: the cannula drawn in through the water-equivalent
    path against the simulator's exact rendering (tissue and steel together): identical off the cannula,
    within 15 % of the steel's contribution on it (beam hardening by bone is approximated)."""
    st, sim, _, r, vf, _, _ = case
    vol = load_volume(st, r["subject"], r["import_key"])
    cams = cameras(vf, sim, None)
    sc = Scene(vol, cams, sim.spectrum(), sim.cannula, step_mm=sim.step_mm)
    tgt = Target.of(r, vf)
    pose = tgt.final_pose.copy()
    pose[:3, 3] -= 10.0 * tgt.axis
    exact = sc.render(pose)
    static = xray.ImageScene({n: (c, sc.anatomy(n)) for n, c in cams.items()}, sim.spectrum(), sim.cannula).render(pose)
    for n in cams:
        steel = exact[n] - sc.anatomy(n)
        hit = steel > 1e-6
        assert hit.sum() > 10
        np.testing.assert_array_equal(static[n][~hit], exact[n][~hit])
        assert (np.abs(static[n] - exact[n])[hit] / steel[hit]).mean() < 0.15, n


def test_run_xray_on_foreign_dicoms_grades_the_expert_a(case, foreign, tmp_path):
    st, sim, ep, r, vf, seed, start = case
    images, matrices = foreign
    res = xray.run_xray(
        None, images, matrices, str(r["level"]), r["side"], str(tmp_path / "out"),
        store=str(st.root), subject=r["subject"], policy_spec="expert",
    )  # fmt: skip
    assert res["graded"] and res["grade"] == "A" and res["acceptable"] and res["entry_mm"] < 0.5
    assert res["seed"] == seed and res["trajectory"] == r["trajectory"]
    steps = pd.read_parquet(tmp_path / "out" / "steps.parquet")
    poses = np.load(tmp_path / "out" / "poses.npy", allow_pickle=False)
    assert len(steps) == len(poses) == res["steps"] + 1
    np.testing.assert_allclose(poses[0], start.pose)  # eval's start for (seed 0, trajectory, repeat 0)
    np.testing.assert_allclose(np.stack(steps["pose"]).reshape(-1, 4, 4), poses)
    np.testing.assert_allclose(np.stack(steps["tip_mm"]), poses[:, :3, 3])
    gif = Image.open(tmp_path / "out" / "overlay.gif")
    assert gif.n_frames > 5
    assert json.loads((tmp_path / "out" / "result.json").read_text())["grade"] == "A"
    assert not list((tmp_path / "out").glob("*.tmp"))


def test_bad_calibration_is_refused_before_any_rollout(case, foreign, tmp_path):
    st, _, _, r, vf, _, _ = case
    images, matrices = foreign
    kw = dict(store=str(st.root), subject=r["subject"], policy_spec="expert")
    m = json.loads(open(matrices[0]).read())

    def variant(name, **change):
        path = tmp_path / name
        path.write_text(json.dumps({**m, **change}))
        return str(path)

    bad = {
        "size": (variant("size.json", width=m["width"] + 2), "says"),
        "singular": (variant("sing.json", P=[m["P"][0], m["P"][0], m["P"][2]]), "singular"),
        # the same camera moved 400 mm sideways: the level is off the image
        "away": (variant("away.json", P=(np.asarray(m["P"]) @ _shift([400.0, 0, 0])).tolist()), "not in this image"),
    }
    for what, (mat, message) in bad.items():
        out = tmp_path / f"out-{what}"
        with pytest.raises(InputError, match=message) as e:
            xray.run_xray(None, images, [mat, matrices[1]], str(r["level"]), r["side"], str(out), **kw)
        assert images[0] in str(e.value) or mat in str(e.value), what
        assert not out.exists(), what


def _shift(d):
    t = np.eye(4)
    t[:3, 3] = d
    return t


def test_a_trained_policy_runs_on_the_images_without_a_plan(tiny_store, case, foreign, tmp_path):
    """No registered CT: the level's centre and the start pose are given; nothing is graded."""
    from typer.testing import CliRunner

    from xspine_model.cli import app

    st, _, _, r, vf, _, start = case
    images, matrices = foreign
    cfg = tmp_path / "lm.toml"
    cfg.write_text(
        'name = "lm"\n[model]\nkind = "landmarks"\nwidth = 4\n'
        "[train]\nbatch = 4\nepochs = 1\nsamples_per_epoch = 8\nval_samples = 4\nlr = 1e-3\nworkers = 0\n"
    )
    runner = CliRunner()
    res = runner.invoke(
        app,
        ["train", "--store", str(tiny_store), "--out", str(tmp_path / "run"), "--config", str(cfg), "--no-progress"],
    )
    assert res.exit_code == 0, res.output
    (tmp_path / "start.json").write_text(json.dumps(start.pose.tolist()))
    args = [
        "run-xray",
        str(tmp_path / "run"),
        "--store",
        str(tiny_store),
        "--level",
        str(r["level"]),
        "--side",
        r["side"],
    ]
    args += ["--centre", ",".join(f"{v:.3f}" for v in vf.isocentre), "--start-pose", str(tmp_path / "start.json")]
    args += ["-o", str(tmp_path / "out"), "--max-steps", "6", "--no-gif"]
    for i, m in zip(images, matrices):
        args += ["-i", i, "-m", m]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.strip().splitlines()[-1])
    assert out["policy"] == "landmarks" and not out["graded"] and "grade" not in out and out["steps"] <= 6
    assert (tmp_path / "out" / "overlay.png").exists() and not (tmp_path / "out" / "overlay.gif").exists()
    res = runner.invoke(app, args + ["--side", "up"])  # the last --side wins
    assert res.exit_code == 1 and "side" in res.output
