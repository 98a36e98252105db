"""Training augmentation, checked against hand-computed values and the loaders' seeding."""

import numpy as np
import pytest

from xspine_data.errors import ConfigError
from xspine_model.datasets.augment import (
    FWHM_PER_SD,
    AugmentConfig,
    augment_view,
    augment_views,
    move_labels,
    scanner_axes,
    scanner_blur,
    shift,
)


def _rng(k=0):
    return np.random.default_rng(k)


def test_off_changes_nothing():
    x = _rng().uniform(0, 5, (3, 16, 16)).astype(np.float32)
    out, shifts = augment_views(x, AugmentConfig(), _rng())
    assert out is x and not shifts.any() and not AugmentConfig().on


def test_gain_and_gamma_against_hand_values():
    x = np.array([[0.0, 1.0, 4.0, 12.0]])
    y, _ = augment_view(x, AugmentConfig(gain=(2.0, 2.0)), _rng())
    assert np.allclose(y, [[0.0, 2.0, 8.0, 16.0]])  # 24 clips at the stored maximum, 16
    y, _ = augment_view(x, AugmentConfig(gamma=(2.0, 2.0)), _rng())
    assert np.allclose(y, [[0.0, 1 / 16, 1.0, 9.0]])  # 16 (x / 16)^2


def test_quantum_noise_keeps_the_mean_intensity_and_vanishes_at_high_dose():
    x = np.full((200, 200), 1.0)
    y, _ = augment_view(x, AugmentConfig(photons=(1000.0, 1000.0)), _rng(1))
    intensity = np.exp(-y.astype(np.float64))
    assert abs(intensity.mean() - np.exp(-1)) < 3 * np.sqrt(np.exp(-1) / 1000 / x.size)
    assert abs(intensity.std() - np.sqrt(np.exp(-1) / 1000)) < 0.002  # Poisson: var = N I / N^2
    y, _ = augment_view(x, AugmentConfig(photons=(1e9, 1e9)), _rng(1))
    assert np.abs(y - 1.0).max() < 1e-3


def test_tissue_adds_a_water_layer_thicker_on_one_side():
    """30 mm of water at 0.0206 /mm adds 0.618 on average, as a plane that varies by at most 25 %."""
    x = np.full((64, 48), 2.0)
    y, _ = augment_view(x, AugmentConfig(tissue_mm=(30.0, 30.0)), _rng(3))
    added = y.astype(np.float64) - 2.0
    assert added.mean() == pytest.approx(30 * 0.0206, rel=1e-4)
    assert added.min() >= 0.618 * 0.75 - 1e-5 and added.max() <= 0.618 * 1.25 + 1e-5
    assert added.max() - added.min() > 0.05  # not uniform: a gradient
    assert np.abs(np.diff(added, 2, axis=0)).max() < 1e-5 and np.abs(np.diff(added, 2, axis=1)).max() < 1e-5


def test_a_distractor_is_one_thin_tube_of_the_given_peak():
    """On an empty view: a tube's projection, 0 to its peak, one connected band, a small share of the view,
    whose width across (pixels above half the peak) is about 2 sqrt(3)/2 r."""
    from scipy import ndimage

    for seed in range(5):
        cfg = AugmentConfig(distractors=(1.0, 1.0), distractor_peak=(0.8, 0.8), distractor_px=(3.0, 3.0))
        y, _ = augment_view(np.zeros((96, 96)), cfg, _rng(seed))
        assert y.min() >= 0.0 and 0.75 <= y.max() <= 0.8 + 1e-6
        band = y > 0.4
        if band.sum() < 20:  # the arc may leave the view almost at once
            continue
        assert ndimage.label(band)[1] == 1 and (y > 0).mean() < 0.2
        # width across: twice the largest distance inside the band to its outside
        dist = ndimage.distance_transform_edt(np.pad(band, 1))
        assert 2 * dist.max() == pytest.approx(2 * 3.0 * np.sqrt(3) / 2, abs=1.6)


def test_a_density_is_an_ellipsoids_projection_of_the_given_peak():
    """On an empty view, where the ellipse lies inside it: 0 to its peak, over an elliptic support whose
    area is pi a b for the semi-axes a, b its second moments give (a^2 / 4, b^2 / 4), holding 2/3 of
    peak x area (the integral of sqrt(1 - r^2) over the unit disc is 2 pi / 3)."""
    inside = 0
    for seed in range(40):
        cfg = AugmentConfig(densities=(1.0, 1.0), density_peak=(0.6, 0.6), density_px=(5.0, 14.0))
        y, _ = augment_view(np.zeros((120, 120)), cfg, _rng(seed))
        support = y > 0
        if not support.any() or support[[0, -1]].any() or support[:, [0, -1]].any():
            continue  # centred outside, or cut by the view's edge
        inside += 1
        assert 0.55 <= y.max() <= 0.6 + 1e-6
        rc = np.argwhere(support).astype(np.float64)
        lam = np.linalg.eigvalsh(np.cov(rc.T))
        a, b = 2 * np.sqrt(lam)
        assert 5.0 - 0.7 <= a <= b <= 14.0 + 0.7
        assert support.sum() == pytest.approx(np.pi * a * b, rel=0.06)
        assert y.sum() == pytest.approx(2 / 3 * 0.6 * support.sum(), rel=0.04)
    assert inside >= 5
    # a less dense body takes away what it displaces, never below no attenuation
    cfg = AugmentConfig(densities=(2.0, 2.0), density_peak=(-3.0, -3.0), density_px=(30.0, 40.0))
    y, _ = augment_view(np.full((64, 64), 1.0), cfg, _rng(2))
    assert y.min() == 0.0 and y.max() == pytest.approx(1.0) and (y < 1.0).any()


def test_bone_contrast_scales_detail_and_leaves_flat_images_alone():
    flat = np.full((40, 40), 1.5)
    y, _ = augment_view(flat, AugmentConfig(bone_contrast=(2.0, 2.0)), _rng())
    assert np.allclose(y, 1.5, atol=1e-6)
    x = flat.copy()
    x[18:22, 18:22] += 1.0  # a small bone on even tissue
    for k in (0.5, 2.0):
        y, _ = augment_view(x, AugmentConfig(bone_contrast=(k, k)), _rng())
        assert y[20, 20] - y[2, 2] == pytest.approx(k * (x[20, 20] - x[2, 2]), rel=0.15)


def test_texture_is_multiplicative_noise_of_the_given_spread():
    x = np.full((128, 128), 2.0)
    y, _ = augment_view(x, AugmentConfig(texture=(0.1, 0.1)), _rng(5))
    assert y.std() / 2.0 == pytest.approx(0.1, rel=1e-3) and abs(y.mean() - 2.0) < 0.02
    neighbours = np.corrcoef(y[:, :-1].ravel(), y[:, 1:].ravel())[0, 1]
    assert neighbours > 0.5  # correlated, not white


def test_configs_without_anatomy_keep_their_dict():
    assert set(AugmentConfig(gain=(0.9, 1.1)).to_dict()) == {"gain", "gamma", "photons", "blur_px", "shift_px"}
    assert "tissue_mm" in AugmentConfig(tissue_mm=(0.0, 10.0)).to_dict()
    assert "densities" not in AugmentConfig(tissue_mm=(0.0, 10.0)).to_dict()  # an earlier anatomy run's keys
    assert AugmentConfig(densities=(0.0, 2.0)).to_dict()["density_px"] == [8.0, 60.0]


def test_blur_keeps_the_sum_and_spreads_by_sigma():
    x = np.zeros((41, 41))
    x[20, 20] = 10.0
    y, _ = augment_view(x, AugmentConfig(blur_px=(2.0, 2.0)), _rng())
    assert y.sum() == pytest.approx(10.0, rel=1e-4)
    r2 = ((np.arange(41) - 20.0)[:, None] ** 2 + (np.arange(41) - 20.0)[None, :] ** 2) * y / y.sum()
    assert r2.sum() == pytest.approx(2 * 2.0**2, rel=0.02)  # second moment of a 2-D Gaussian: 2 sigma^2


def test_shifts_move_the_image_and_the_labels_together():
    img = np.zeros((10, 12))
    img[3, 4] = 7.0
    moved = shift(img, 2, -1)  # two columns right, one row up
    assert moved[2, 6] == 7.0 and moved.sum() == 7.0 and not moved[-1:].any()
    images = np.stack([img, img])
    out, shifts = augment_views(images, AugmentConfig(shift_px=3), _rng(5))
    for v in range(2):
        (r, c) = np.argwhere(out[v] == 7.0)[0]
        assert (c - 4, r - 3) == tuple(shifts[v])
    uv = np.array([[[4.0, 3.0], [11.0, 9.0]]] * 2)
    vis = np.ones((2, 2), bool)
    uv2, vis2 = move_labels(uv, vis, np.array([[2, -1], [1, 0]]), (10, 12))
    assert np.allclose(uv2[0, 0], [6.0, 2.0]) and vis2[0, 0]
    assert not vis2[1, 1]  # column 12 is outside a 12-wide view


@pytest.mark.parametrize(
    "bad",
    [
        {"gain": [2.0, 1.0]},
        {"photons": [0.5, 10.0]},
        {"shift_px": -1},
        {"blur_px": [0, float("nan")]},
        {"densities": [0.5, 2]},
    ],
)
def test_bad_ranges_are_config_errors(bad):
    with pytest.raises(ConfigError, match="augment"):
        AugmentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in bad.items()})


def test_the_run_config_reads_augment_and_suggests_typos():
    from xspine_model.config import RunConfig

    cfg = RunConfig.from_dict({"model": {"preset": "study"}, "augment": {"gain": [0.8, 1.2], "shift_px": 4}}, "r.toml")
    assert cfg.augment.gain == (0.8, 1.2) and cfg.augment.shift_px == 4 and cfg.augment.on
    assert not RunConfig.from_dict({"model": {"preset": "study"}}, "r.toml").augment.on  # off unless asked
    with pytest.raises(ConfigError, match="Did you mean 'shift_px'"):
        RunConfig.from_dict({"model": {"preset": "study"}, "augment": {"shift": 4}}, "r.toml")


def test_loaders_augment_deterministically_and_keep_the_windows(tiny_store):
    from xspine_model.config import RunConfig
    from xspine_model.policies import landmarks

    base = RunConfig.from_dict({"model": {"kind": "landmarks", "width": 4}}, "r.toml")
    aug = RunConfig.from_dict(
        {"model": {"kind": "landmarks", "width": 4}, "augment": {"shift_px": 6, "gain": [0.5, 1.5]}}, "r.toml"
    )
    stats = landmarks.train_stats(_episodes(tiny_store), base)

    def make(cfg, augment):
        return landmarks.dataset(str(tiny_store), "train", cfg, stats, 8, 3, None, training=augment)

    plain, a, b = make(base, True), make(aug, True), make(aug, True)
    off = make(aug, False)  # validation data: never augmented
    gains = []
    for i in range(8):
        p, x, y, o = plain[i], a[i], b[i], off[i]
        assert all(np.array_equal(x[k], y[k]) for k in x)  # the same sample, every time
        assert np.array_equal(o["images"], p["images"]) and np.array_equal(o["uv"], p["uv"])
        assert int(x["side"]) == int(p["side"])  # the same (episode, t)
        moved = (x["uv"] - p["uv"]).numpy()
        assert np.allclose(moved, moved[:, :1])  # one shift per view moves every landmark of it
        assert np.abs(moved).max() <= 6 + 1e-4  # float32 pixels
        assert not np.array_equal(x["images"], p["images"])  # augmented: the sample differs
        # each view is the plain one moved by its labels' shift and scaled by one gain in [0.5, 1.5],
        # rebuilt here by hand from the raw line integrals (no call into the augmentation code)
        raw_p = p["images"].numpy() * stats.image_std + stats.image_mean
        raw_x = x["images"].numpy() * stats.image_std + stats.image_mean
        h, w = raw_p.shape[-2:]
        for v in range(raw_p.shape[0]):
            du, dv = np.rint(moved[v, 0]).astype(int)
            want = np.zeros((h, w))
            want[max(dv, 0) : h + min(dv, 0), max(du, 0) : w + min(du, 0)] = raw_p[
                v, max(-dv, 0) : h + min(-dv, 0), max(-du, 0) : w + min(-du, 0)
            ]
            ok = (want > 0.2) & (raw_x[v] < 15.9)  # off the uncovered border and below the clip
            g = np.median(raw_x[v][ok] / want[ok])
            assert 0.5 - 1e-4 <= g <= 1.5 + 1e-4
            np.testing.assert_allclose(raw_x[v][ok], g * want[ok], rtol=2e-3, atol=2e-3)
            gains.append(g)
    assert np.std(gains) > 0.05  # a gain drawn per view, not one fixed factor
    assert any(np.abs(moved).max() > 0 for moved in [(a[i]["uv"] - plain[i]["uv"]).numpy() for i in range(8)])


def _moments(y):
    """The (2, 2) covariance in pixels (u column, v row) of an image taken as a distribution."""
    h, w = y.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    p = y / y.sum()
    mu, mv = (p * u).sum(), (p * v).sum()
    du, dv = u - mu, v - mv
    return np.array([[(p * du * du).sum(), (p * du * dv).sum()], [(p * du * dv).sum(), (p * dv * dv).sum()]])


def _delta(n=61, value=10.0):
    x = np.zeros((n, n))
    x[n // 2, n // 2] = value
    return x


def test_scanner_blur_is_a_gaussian_of_the_slice_and_kernel_along_their_axes():
    # 2 px per mm along the body's axis (rows), 1.5 along the in-plane axis (columns); sd 1 and 0.5 mm
    axes = np.array([[0.0, 2.0], [1.5, 0.0]])
    y = scanner_blur(_delta(), axes, np.array([1.0, 0.5]))
    assert y.sum() == pytest.approx(10.0, rel=1e-6)  # a blur moves line integral, it adds none
    np.testing.assert_allclose(_moments(y), [[0.25 * 2.25 + 1 / 12, 0.0], [0.0, 4.0 + 1 / 12]], atol=0.01)
    # a body axis tilted 30 deg in the view: the covariance turns with it
    a = 2.0 * np.array([np.sin(np.radians(30)), np.cos(np.radians(30))])
    y = scanner_blur(_delta(), np.array([a, [0.0, 0.0]]), np.array([1.5, 0.0]))
    np.testing.assert_allclose(_moments(y), 2.25 * np.outer(a, a) + np.eye(2) / 12, atol=0.02)
    # no blur: the pixel's own 1/12 px^2 leaves a point nearly a point
    assert scanner_blur(_delta(), axes, np.zeros(2))[30, 30] > 9.9


def test_scanner_axes_of_a_hand_built_pinhole():
    # a camera 500 mm in front of the origin looking along +y, columns along +x, rows along -z, f = 1000 px
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    centre = np.array([0.0, -500.0, 0.0])
    K = np.array([[1000.0, 0.0, 64.0], [0.0, 1000.0, 64.0], [0.0, 0.0, 1.0]])
    P = K @ np.hstack([R, (-R @ centre)[:, None]])
    axes = scanner_axes(P[None], np.zeros(3))
    # 1 mm superior: 2 px up the rows; across the ray in the axial plane (z x y = -x): 2 px to the left
    np.testing.assert_allclose(axes[0], [[0.0, -2.0], [-2.0, 0.0]], atol=1e-9)
    far = scanner_axes(P[None], np.array([0.0, 500.0, 0.0]))  # twice the distance: half the pixels
    np.testing.assert_allclose(np.abs(far[0]).max(axis=1), [1.0, 1.0], atol=1e-9)


def test_one_scanner_per_sample_blurs_every_view_at_its_own_scale():
    cfg = AugmentConfig(slice_mm=(1.0, 3.0))
    views = np.stack([_delta(), _delta()])
    axes = np.array([[[0.0, 2.0], [2.0, 0.0]], [[0.0, 4.0], [4.0, 0.0]]])  # the second view magnified twice
    out, _ = augment_views(views, cfg, _rng(3), axes)
    var = [_moments(v.astype(np.float64))[1, 1] - 1 / 12 for v in out]
    assert var[1] == pytest.approx(4 * var[0], rel=0.02)  # one slice thickness, seen at two scales
    fwhm = np.sqrt(var[0]) / 2.0 * FWHM_PER_SD  # mm at 2 px per mm
    assert 1.0 <= fwhm <= 3.0
    assert _moments(out[0].astype(np.float64))[0, 0] < 0.1  # no kernel blur across: a pixel's own at most
    with pytest.raises(ConfigError, match="scanner axes"):
        augment_views(views, cfg, _rng(3))
    assert "slice_mm" not in AugmentConfig(densities=(0.0, 2.0)).to_dict()  # an earlier run's keys
    assert AugmentConfig(kernel_mm=(0.0, 1.0)).to_dict()["slice_mm"] == [0.0, 0.0]


def test_the_loader_blurs_with_the_episodes_own_cameras(tiny_store):
    from xspine_model.config import RunConfig
    from xspine_model.policies import landmarks

    base = RunConfig.from_dict({"model": {"kind": "landmarks", "width": 4}}, "r.toml")
    aug = RunConfig.from_dict({"model": {"kind": "landmarks", "width": 4}, "augment": {"slice_mm": [3, 3]}}, "r.toml")
    stats = landmarks.train_stats(_episodes(tiny_store), base)
    plain, a, b = (
        landmarks.dataset(str(tiny_store), "train", c, stats, 4, 3, None, training=True) for c in (base, aug, aug)
    )
    for i in range(4):
        p, x = plain[i]["images"].numpy(), a[i]["images"].numpy()
        assert np.array_equal(x, b[i]["images"].numpy()) and np.array_equal(a[i]["uv"], plain[i]["uv"])
        raw_p, raw_x = (z * stats.image_std + stats.image_mean for z in (p, x))
        for v in range(len(p)):  # smoother along the rows (the body's axis), the line integral kept
            assert np.abs(np.diff(raw_x[v], axis=0)).mean() < np.abs(np.diff(raw_p[v], axis=0)).mean()
            assert raw_x[v].sum() == pytest.approx(raw_p[v].sum(), rel=0.01)


def _episodes(root):
    from xspine_data.dataset import Episodes

    return Episodes(root, split="train")
