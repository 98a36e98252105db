"""xspine-data show: orientation letters and scale bars from the geometry, legends, the GIF.

Geometry checks use hand-built projection matrices and axes (world RAS+: +x the patient's
right, +y anterior, +z superior); picture checks draw the tiny store's L1 plan and one of
its episodes (48 px views, 40 steps)."""

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import PathCollection
from matplotlib.colors import to_hex
from PIL import Image

from xspine_data.dataset import open_episode
from xspine_data.show import (
    GIF_MAX_BYTES,
    PHASE_LABELS,
    PIXEL_MM,
    GifFrames,
    edge_letters,
    episode_gif,
    episode_plot,
    gif_label,
    gif_palette,
    gif_steps,
    nice_length_mm,
    orientation_letter,
    plan_plot,
    projection_axes,
    projection_pixel_mm,
    scale_bar_px,
    write_episode_gif,
)
from xspine_data.store import Store

EPISODE = "tiny-01/L1/left/0"


def _camera(rows: np.ndarray, source: np.ndarray, f: float, c: float = 23.5) -> np.ndarray:
    """P = K [R | -R source] from hand-written camera axes (rows: image u, image v, beam)."""
    K = np.array([[f, 0.0, c], [0.0, abs(f), c], [0.0, 0.0, 1.0]])
    return K @ np.c_[rows, -rows @ source]


# a posterior source looking anterior, image rows running inferior, columns along +x
AP_ROWS = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
# a source on the patient's left looking right, columns along -y (posterior)
LAT_ROWS = np.array([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]])


def test_orientation_letter_is_the_dominant_ras_axis():
    assert [orientation_letter(d) for d in np.eye(3)] == ["R", "A", "S"]
    assert [orientation_letter(-d) for d in np.eye(3)] == ["L", "P", "I"]
    assert orientation_letter([0.3, -0.9, 0.2]) == "P" and orientation_letter([-0.6, 0.5, 0.5]) == "L"
    assert edge_letters([0, 1.0, 0.2], [0.1, 0.2, 1.0]) == {"left": "P", "right": "A", "top": "S", "bottom": "I"}
    with pytest.raises(ValueError, match="Expected a finite, non-zero 3-vector"):
        orientation_letter([0, 0, 0])


def test_projection_axes_come_from_the_matrix():
    ap = _camera(AP_ROWS, np.array([0, -500.0, 0]), 2000.0)
    assert edge_letters(*projection_axes(ap)) == {"left": "L", "right": "R", "top": "S", "bottom": "I"}
    assert edge_letters(*projection_axes(3.0 * ap)) == edge_letters(*projection_axes(ap))  # any positive scale
    mirrored = _camera(AP_ROWS, np.array([0, -500.0, 0]), -2000.0)  # a flipped detector: columns along -x
    assert edge_letters(*projection_axes(mirrored))["right"] == "L"
    lat = _camera(LAT_ROWS, np.array([-500.0, 0, 0]), 2000.0)
    assert edge_letters(*projection_axes(lat)) == {"left": "A", "right": "P", "top": "S", "bottom": "I"}
    # a tilted view: still the dominant letters, and image right/up really move the projection so
    right, up = projection_axes(_camera(AP_ROWS @ _rot_z(0.3), np.array([0, -500.0, 0]), 2000.0))
    assert orientation_letter(right) == "R" and orientation_letter(up) == "S"


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _pixels(P, X):
    h = P @ np.r_[X, 1.0]
    return h[:2] / h[2]


def test_pixel_size_at_the_isocentre_is_depth_over_focal_length():
    source = np.array([0, -500.0, 0])
    P = _camera(AP_ROWS, source, 2000.0)  # sdd 1000 mm over 0.5 mm pixels
    assert projection_pixel_mm(P, 500.0) == pytest.approx(0.25)
    assert projection_pixel_mm(7.0 * P, 500.0) == pytest.approx(0.25)
    iso = source + 500.0 * AP_ROWS[2]
    right, up = projection_axes(P)
    du, dv = _pixels(P, iso + 10.0 * right) - _pixels(P, iso)
    assert du == pytest.approx(10.0 / 0.25) and dv == pytest.approx(0.0, abs=1e-9)
    du, dv = _pixels(P, iso + 10.0 * up) - _pixels(P, iso)
    assert du == pytest.approx(0.0, abs=1e-9) and dv == pytest.approx(-40.0)  # up is towards row 0


def test_scale_bar_length():
    assert nice_length_mm(104.0) == 20.0 and nice_length_mm(80.0) == 20.0 and nice_length_mm(30.0) == 5.0
    assert nice_length_mm(3.0) == pytest.approx(0.5) and nice_length_mm(400.0) == 100.0
    assert scale_bar_px(20.0, 0.25) == 80.0 and scale_bar_px(10.0, 2.0) == 5.0


def _legend_texts(fig) -> list[str]:
    return [t.get_text() for lg in fig.legends for t in lg.get_texts()]


def _labelled(artists) -> list:
    return [a for a in artists if a.get_label() and not a.get_label().startswith("_")]


def _gid(ax, gid: str) -> list:
    return [a for a in ax.get_children() if a.get_gid() == gid]


def _letters(ax) -> dict[str, str]:
    """The orientation letters drawn on ``ax``, by edge."""
    return {t.get_gid().split("-")[1]: t.get_text() for t in ax.texts if (t.get_gid() or "").startswith("orient")}


def _legend_clear_of_axes(fig) -> None:
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    (legend,) = fig.legends
    box = legend.get_window_extent(renderer)
    for ax in fig.axes:
        assert not box.overlaps(ax.get_window_extent(renderer)), (
            f"Expected the legend clear of every picture. Got it over {ax.get_title() or ax.get_ylabel()!r} instead."
        )
    assert fig.bbox.contains(box.x0, box.y0) and fig.bbox.contains(box.x1, box.y1)


@pytest.fixture(scope="module")
def tiny_episode(tiny_store):
    return open_episode(Store(str(tiny_store)), EPISODE)


def test_episode_figure_letters_scale_and_legend(tiny_episode):
    ep = tiny_episode
    fig = episode_plot(ep)
    try:
        axs = np.array(fig.axes).reshape(len(ep.views), -1)
        expected = {
            "ap": {"left": "L", "right": "R", "top": "S", "bottom": "I"},  # seen from the posterior source
            "lat": {"left": "A", "right": "P", "top": "S", "bottom": "I"},  # seen from the patient's left
        }
        sid = ep.attrs["xspine"]["params"]["sim"]["sid_mm"]
        intrinsics = ep.intrinsics
        for v, name in enumerate(ep.views):
            for a in axs[v]:
                letters = _letters(a)
                assert letters == expected[name.split("-")[0]], f"{name}: Expected {expected}. Got {letters} instead."
                (bar,) = _gid(a, "scale-bar")
                (text,) = _gid(a, "scale-bar-text")
                mm = float(text.get_text().split()[0])
                pixel_mm = sid / intrinsics[v][0, 0]  # at the isocentre: source-isocentre / focal length (px)
                assert np.ptp(bar.get_xdata()) == pytest.approx(mm / pixel_mm, rel=1e-6)
                assert 0.1 <= mm / (48 * pixel_mm) <= 0.25  # a sensible share of the field
        drawn = [c for a in fig.axes for c in a.collections if isinstance(c, PathCollection)]
        assert {c.get_label() for c in _labelled(drawn)} == set(_legend_texts(fig)) == set(PHASE_LABELS)
        colours = {to_hex(rgba) for c in drawn for rgba in (*c.get_facecolors(), *c.get_edgecolors())}
        legend_colours = {
            to_hex(rgba) for h in fig.legends[0].legend_handles for rgba in (*h.get_facecolors(), *h.get_edgecolors())
        }
        assert colours == legend_colours, f"Expected the legend's colours {legend_colours}. Got {colours} drawn."
        assert "isocentre" in fig.get_suptitle()
        _legend_clear_of_axes(fig)
    finally:
        plt.close(fig)


def test_plan_figure_letters_scale_and_legend(tiny_store):
    fig = plan_plot(Store(str(tiny_store)), "tiny-01", "L1")
    try:
        axial, sagittal, en_face = fig.axes[:3]
        # the tiny phantom is aligned with the world axes: the body anterior, the right pedicle at +x
        want = {
            axial: {"left": "L", "right": "R", "top": "A", "bottom": "P"},
            sagittal: {"left": "P", "right": "A", "top": "S", "bottom": "I"},  # entry posterior
            en_face: {"left": "L", "right": "R", "top": "S", "bottom": "I"},
        }
        for ax, letters in want.items():
            got = _letters(ax)
            assert got == letters, f"{ax.get_title()}: Expected {letters}. Got {got} instead."
            (bar,) = _gid(ax, "scale-bar")
            (text,) = _gid(ax, "scale-bar-text")
            (image,) = ax.images
            x0, x1, _, _ = image.get_extent()
            mm_per_px = (x1 - x0) / image.get_array().shape[1]
            assert mm_per_px == pytest.approx(PIXEL_MM)
            assert text.get_text() == "20 mm" and np.ptp(bar.get_xdata()) / mm_per_px == pytest.approx(
                80.0  # 20 mm / 0.25 mm per pixel
            )
        texts = _legend_texts(fig)
        lines = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid() != "scale-bar"]
        assert {ln.get_label() for ln in _labelled(lines)} <= set(texts)
        style = lambda ln: (to_hex(ln.get_color()), ln.get_marker(), ln.get_linestyle())  # noqa: E731
        legend_styles = {style(h) for h in fig.legends[0].legend_handles}
        missing = {style(ln) for ln in lines} - legend_styles
        assert not missing, f"Expected every line and marker in the legend. Got {missing} missing."
        assert "vertebra outline (CT labels)" in texts and all(ax.collections for ax in (axial, sagittal, en_face))
        _legend_clear_of_axes(fig)
    finally:
        plt.close(fig)


def test_gif_is_small_labelled_and_decodes_to_its_frames(tiny_store, tiny_episode, tmp_path):
    out = tmp_path / "ep.gif"
    assert episode_gif(Store(str(tiny_store)), EPISODE, str(out), every=4) == str(out)
    assert out.stat().st_size <= GIF_MAX_BYTES == 2_000_000
    assert gif_steps(40, 4) == [0, 4, 8, 12, 16, 20, 24, 28, 32, 36, 39]
    im = Image.open(out)
    assert im.n_frames == 11 and im.info["duration"] == 200  # 4 steps at 20 fps
    frames = GifFrames(tiny_episode, 160)
    pal = np.array(gif_palette(), np.uint8).reshape(-1, 3)
    decoded = []
    for i, t in enumerate(gif_steps(40, 4)):
        im.seek(i)
        decoded.append(np.asarray(im.convert("RGB")))
        assert np.array_equal(decoded[-1], pal[frames(t)]), f"Expected frame {i} (step {t}) as rendered."
    label_rows = slice(16 + 160, 16 + 160 + 15)  # below the header and the tiles
    assert (decoded[0][:14] == 255).any() and (decoded[0][label_rows] != decoded[0][-1, -1]).any()
    assert not np.array_equal(decoded[0][label_rows], decoded[1][label_rows])  # the step label changes
    assert gif_label(tiny_episode, 4) == "tiny-01/L1/left/0   t = 4 / 39   navigation"
    assert gif_label(tiny_episode, 39).endswith("insertion")


def test_gif_skips_frames_to_stay_under_the_limit(tiny_episode, tmp_path):
    _, steps = write_episode_gif(tiny_episode, str(tmp_path / "full.gif"), every=1)
    size = (tmp_path / "full.gif").stat().st_size
    assert steps == list(range(40))
    limit = size // 2  # the first and last frames alone are a third of the full GIF (textured phantoms)
    out, fewer = write_episode_gif(tiny_episode, str(tmp_path / "small.gif"), every=1, max_bytes=limit)
    assert (tmp_path / "small.gif").stat().st_size <= limit and fewer[-1] == 39 and len(fewer) < 40
    stride = fewer[1] - fewer[0]
    im = Image.open(out)
    assert im.n_frames == len(fewer) == len(gif_steps(40, stride)) and im.info["duration"] == 50 * stride
