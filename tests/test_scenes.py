"""Scenes of planned vertebrae (xspine_data.scenes) on the tiny phantom store."""

import numpy as np
import pytest

from xspine_data.config import SimParams
from xspine_data.errors import InputError
from xspine_data.scenes import VIEWS, cameras, load_volume, open_scene, pedicle_axes, vertebra_frame
from xspine_data.sim.carm import random_offsets
from xspine_data.store import Store

SIM = SimParams(image_px=64, crop_px=48, step_mm=1.5)


def _entries(st, subject, level):
    rows = {
        r["side"]: r
        for r in st.read_table("trajectories").to_pylist()
        if r["subject"] == subject and r["level"] == level
    }
    return {s: np.array(r["entry_mm"]) for s, r in rows.items()}


def test_views_follow_the_plan_and_the_radiological_convention(tiny_store):
    """Seen from the source with the head up: on AP the patient's left pedicle
    on the image's left (a prone patient's back seen from above), both entries
    at one height; on LAT anterior on the left and the two entries nearly
    superimposed; every mesh vertex inside its crop."""
    st = Store(tiny_store)
    frame = vertebra_frame(st, "tiny-01", "L1")
    assert abs(frame.ap_beam @ frame.lat_beam) < 1e-9
    cams = cameras(frame, SIM)
    assert list(cams) == list(VIEWS)
    e = _entries(st, "tiny-01", "L1")
    ap = {s: cams["ap"].project(e[s][None])[0] for s in e}
    assert ap["left"][0] < 31.5 < ap["right"][0]
    up = frame.isocentre + 20.0 * frame.superior
    assert cams["ap"].project(up[None])[0, 1] < 31.5 and cams["lat"].project(up[None])[0, 1] < 31.5
    front = frame.isocentre + 20.0 * np.cross(frame.superior, frame.right)  # anterior
    assert cams["lat"].project(front[None])[0, 0] < 31.5
    assert abs(ap["left"][1] - ap["right"][1]) < 3.0
    lat = {s: cams["lat"].project(e[s][None])[0] for s in e}
    gap_px = np.linalg.norm(lat["left"] - lat["right"])
    across_px = np.linalg.norm(ap["left"] - ap["right"])
    assert gap_px < 0.25 * across_px
    for name in ("ap-crop", "lat-crop"):
        uv = cams[name].project(frame.points)
        assert uv.min() >= 0 and uv.max() <= cams[name].width - 1
    # the crop is the full view's window at a finer pitch: same rays, so a point lands consistently
    full, crop = cams["ap"].project(frame.isocentre[None])[0], cams["ap-crop"].project(frame.isocentre[None])[0]
    assert np.allclose(full, [31.5, 31.5]) and 0 < crop[0] < 47 and 0 < crop[1] < 47


def test_a_missing_side_is_mirrored_in_the_sagittal_plane():
    right = np.array([1.0, 0.0, 0.0])
    left_axis = np.array([0.3, 0.9, -0.2])
    axes = pedicle_axes({"left": left_axis, "right": np.zeros(3)}, right)
    assert np.allclose(axes["right"], np.array([-0.3, 0.9, -0.2]) / np.linalg.norm(left_axis))
    assert pedicle_axes({"left": np.zeros(3), "right": np.zeros(3)}, right) is None


def test_open_scene_renders_four_views_and_offsets_move_them(tiny_store):
    st = Store(tiny_store)
    key = next(r["import_key"] for r in st.read_table("trajectories").to_pylist() if r["subject"] == "tiny-01")
    vol = load_volume(st, "tiny-01", key)  # laid out once, shared by the subject's scenes
    scene = open_scene(st, "tiny-01", "L1", SIM)
    imgs = scene.render(None)
    assert list(imgs) == list(VIEWS)
    assert imgs["ap"].shape == (64, 64) and imgs["ap-crop"].shape == (48, 48)
    assert all(np.isfinite(v).all() and v.max() > 1.0 for v in imgs.values())
    off = random_offsets(np.random.default_rng(0), SIM.carm)
    moved = open_scene(st, "tiny-01", "L1", SIM, offsets=off, volume=vol)
    assert not np.allclose(moved.cameras["ap"].P, scene.cameras["ap"].P)
    again = open_scene(st, "tiny-01", "L1", SIM, offsets=off)  # its own volume: same arrays
    assert all(np.array_equal(again.anatomy(k), moved.anatomy(k)) for k in VIEWS)
    assert not np.allclose(moved.anatomy("ap"), scene.anatomy("ap"))


def test_an_unplanned_level_is_a_clear_error(tiny_store):
    st = Store(tiny_store)
    with pytest.raises(InputError, match="tiny-01.*no planned trajectories for T3"):
        vertebra_frame(st, "tiny-01", "T3")
