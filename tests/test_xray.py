"""Real X-ray mode: reading calibrated images, the policy's views, the cannula on static images,
and run-xray end to end on foreign DRRs (other physics, written as DICOM)."""

import dataclasses
import json
from pathlib import Path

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


def _reference_resampling(p: np.ndarray, real, view) -> tuple[np.ndarray, np.ndarray]:
    """``p`` (seen by camera ``real``) resampled into ``view`` pixel by pixel: each view pixel's ray from the
    source, projected through the real matrix, read bilinearly (scipy), with no homography and no OpenCV.
    Returns (image, mask of the pixels whose ray lands at least one pixel inside the real image)."""
    from scipy import ndimage

    v, u = np.mgrid[0 : view.height, 0 : view.width].astype(float)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(view.K).T @ view.world_to_camera[:3, :3]
    points = view.source + 300.0 * rays  # (H, W, 3) world mm, on each pixel's ray
    h = np.concatenate([points, np.ones_like(u)[..., None]], -1) @ real.P.T
    ur, vr = h[..., 0] / h[..., 2], h[..., 1] / h[..., 2]
    got = ndimage.map_coordinates(p.astype(np.float64), [vr, ur], order=1, cval=0.0)
    inside = (ur >= 1) & (ur <= real.width - 2) & (vr >= 1) & (vr <= real.height - 2)
    return got, inside


def test_policy_views_against_an_independent_resampling(case):
    """A coarse 'real' image (an off-centre, rolled camera with another pixel size and shape) resampled into
    the policy's four views: each view equals the pixel-by-pixel reference, sits at the real source and
    looks at the level's centre, and the crops frame the vertebra."""
    from scipy import ndimage

    from xspine_data.sim.projector import Camera, intrinsics, look_at

    st, sim, _, r, vf, _, _ = case
    centre = vf.isocentre
    rng = np.random.default_rng(3)
    pattern = ndimage.gaussian_filter(rng.normal(size=(36, 40)), 2.0) * 40.0 + 2.0  # smooth, any content
    reals = {}
    for kind, beam, up in (("ap", [0.1, 1.0, -0.05], [0.2, 0.0, 1.0]), ("lat", [1.0, -0.08, 0.1], [0.0, -0.1, 1.0])):
        beam = np.asarray(beam) / np.linalg.norm(beam)
        source = centre - sim.sid_mm * beam
        K = intrinsics(sim.sdd_mm, 1.3 * sim.detector_mm / 40, 36, 40, cu=21.2, cv=15.4)  # coarser pixels
        cam = Camera(K, look_at(source, centre + np.array([3.0, 0.0, -4.0]), np.asarray(up)), 36, 40)
        reals[kind] = xray.XrayImage(kind, pattern.astype(np.float32), cam, f"{kind}.dcm")
    views = xray.policy_views(list(reals.values()), ("ap", "lat", "ap-crop", "lat-crop"), sim, centre, vf.points)
    assert list(views) == ["ap", "lat", "ap-crop", "lat-crop"]
    for name, (cam, img) in views.items():
        real = reals[name.split("-")[0]]
        np.testing.assert_allclose(cam.source, real.camera.source, atol=1e-6)  # the same source
        assert img.shape == (cam.height, cam.width)
        want, inside = _reference_resampling(real.p, real.camera, cam)
        assert inside.mean() > 0.3, name
        err = np.abs(img - want)[inside]
        spread = want[inside].max() - want[inside].min()
        assert err.max() < 0.02 * spread and err.mean() < 0.004 * spread, (name, err.max(), spread)
        uv = cam.project(vf.points)  # the crops frame the vertebra, the full views see it
        assert ((uv >= -0.5) & (uv <= [cam.width - 0.5, cam.height - 0.5])).all(), name
        # the view keeps the real image's orientation: what runs down / right there runs down / right here
        r = real.camera.world_to_camera[:3, :3]
        for axis in (r[0], r[1]):  # the real image's column and row directions in the world
            d_real = np.diff(real.camera.project(centre + np.outer([-10.0, 10.0], axis)), axis=0)[0]
            d_view = np.diff(cam.project(centre + np.outer([-10.0, 10.0], axis)), axis=0)[0]
            cos = d_real @ d_view / np.linalg.norm(d_real) / np.linalg.norm(d_view)
            assert cos > np.cos(np.deg2rad(10.0)), (name, cos)
    full = views["ap"][0]
    np.testing.assert_allclose(full.project(centre[None])[0], [(full.width - 1) / 2, (full.height - 1) / 2], atol=1e-6)
    np.testing.assert_allclose(full.K[0, 0], sim.sdd_mm / (sim.detector_mm / sim.image_px))  # the simulator's focal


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
    assert res["complete"] and abs(res["depth_error_mm"]) < 1.0  # at the planned target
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


class _MarkerFollower:
    """A stub policy whose actions depend on the pixels only: it finds a radiopaque bead in each of its
    views (a local peak of the line integral, stronger than the steel cannula's), triangulates it through
    the views' matrices (its own DLT) and drives the tip there, dead-reckoning its pose from its own
    commands from the start it is handed."""

    name, horizon, views, done = "marker", 1, ("ap", "lat", "ap-crop", "lat-crop"), False

    def __init__(self, start: np.ndarray):
        self.start, self.meta = start, {}

    def reset(self):
        self.pose, self.goal, self.seen, self.done = self.start.copy(), None, None, False

    @staticmethod
    def _dot(img: np.ndarray) -> np.ndarray:
        from scipy import ndimage

        dip = img - ndimage.gaussian_filter(img.astype(np.float64), 3.0)  # > 0 where p peaks locally
        r, c = np.unravel_index(np.argmax(dip), dip.shape)
        win = np.clip(dip[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3], 0, None)
        rr, cc = np.mgrid[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3][:, : win.shape[0], : win.shape[1]]
        return np.array([(cc * win).sum(), (rr * win).sum()]) / win.sum()

    def chunk(self, obs):
        from xspine_data.motion import apply_action

        if self.goal is None:
            self.seen = np.stack([self._dot(im) for im in obs.images])
            rows = [u * P[2] - P[0] for P, (u, _) in zip(obs.projections, self.seen)]
            rows += [v * P[2] - P[1] for P, (_, v) in zip(obs.projections, self.seen)]
            x = np.linalg.svd(np.array(rows) / np.linalg.norm(rows, axis=1, keepdims=True))[2][-1]
            self.goal = x[:3] / x[3]
        err = self.goal - self.pose[:3, 3]
        self.done = bool(np.linalg.norm(err) < 1e-3)  # the rollout stops before executing this chunk
        step = err if np.linalg.norm(err) <= 3.0 else 3.0 * err / np.linalg.norm(err)
        a = np.zeros(11)
        a[0:3], a[7], a[10] = self.pose[:3, :3].T @ step, 1.0, obs.side
        self.pose = apply_action(self.pose, a)
        return a[None]


def test_run_xray_drives_an_image_reading_policy_to_a_bead_drawn_in_the_images(case, tmp_path, monkeypatch):
    """A radiopaque bead (a fiducial) drawn into both DICOMs where a chosen 3-D point projects (through the
    images' own matrices): a policy that sees only the pixels run-xray gives it, and the matrices of its views, must
    end with the tip on that point. Reading, calibration and the policy's views all have to be right."""
    import pydicom

    import xspine_model.evaluation.evaluate as evaluate
    from xspine_model.xray.foreign import write_dicom

    st, sim, _, r, vf, seed, start = case
    goal = np.asarray(r["target_mm"]) + np.array([1.5, -2.0, 1.0])  # in the vertebra, off the voxel centres
    images, matrices = render_case(st, r, start.offsets, sim, Physics(image_px=96, photons=0.0, blur_px=0.0), seed,
                                   tmp_path / "plain")  # fmt: skip
    dotted = []
    for img, mat in zip(images, matrices):
        P = np.asarray(json.loads(open(mat).read())["P"])
        h = P @ np.append(goal, 1.0)
        u, v = h[:2] / h[2]
        pixels = pydicom.dcmread(img).pixel_array.astype(np.float64)
        rows, cols = np.mgrid[0 : pixels.shape[0], 0 : pixels.shape[1]]
        dot = np.exp(-0.5 * ((cols - u) ** 2 + (rows - v) ** 2) / 1.5**2)
        out = str(tmp_path / Path(img).name)
        write_dicom(Path(out), np.clip(np.rint(pixels * np.exp(-8.0 * dot)), 1, 65535).astype(np.uint16), "dotted")
        dotted.append(out)
    # the start: 45 mm from the bead, the shaft pointing away from it obliquely to both beams, so that
    # the steel (seen end on, it is the darkest thing in a view) does not hide the bead
    away = np.array([1.0, 0.6, 0.8]) / np.linalg.norm([1.0, 0.6, 0.8])
    z = -away
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = np.stack([x, np.cross(z, x), z], axis=1), goal + 45.0 * away
    (tmp_path / "start.json").write_text(json.dumps(pose.tolist()))
    policy = _MarkerFollower(pose)
    monkeypatch.setattr(evaluate, "make_policy", lambda spec, run, *mode: policy)
    res = xray.run_xray(
        None, dotted, matrices, str(r["level"]), r["side"], str(tmp_path / "out"), store=str(st.root),
        subject=r["subject"], start_pose=str(tmp_path / "start.json"), i0=60000.0, max_steps=60,
    )  # fmt: skip
    poses = np.load(tmp_path / "out" / "poses.npy", allow_pickle=False)
    np.testing.assert_allclose(poses[0], pose)
    assert res["steps"] < 60 and res["graded"]  # it stopped itself, on the bead
    assert np.linalg.norm(poses[-1][:3, 3] - goal) < 1.0, (poses[-1][:3, 3], goal, policy.seen)
    assert res["shots"] == res["steps"] + 1 and not res["out_of_shots"]  # a shot a step, and the last one it saw
    # it reads only its first pair: asking for no other, one shot takes it to the same place
    monkeypatch.setattr(_MarkerFollower, "wants_shot", property(lambda self: self.goal is None), raising=False)
    one = xray.run_xray(
        None, dotted, matrices, str(r["level"]), r["side"], str(tmp_path / "one"), store=str(st.root),
        subject=r["subject"], start_pose=str(tmp_path / "start.json"), i0=60000.0, max_steps=60, shots=1,
    )  # fmt: skip
    assert one["shots"] == 1 and one["max_shots"] == 1 and not one["out_of_shots"]
    np.testing.assert_allclose(np.load(tmp_path / "one" / "poses.npy", allow_pickle=False), poses)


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
