"""The organs round a phantom's column, measured on its CT at points placed from the vertebrae's
ground truth: lungs in the paravertebral gutters and not in the mediastinum, the costodiaphragmatic
recess, the descending aorta, the trachea, the superior vena cava and the heart's enhancement."""

import numpy as np
import pytest
from scipy import ndimage

from xspine_data.anatomy.phantom import PhantomSpec, make_phantom


def _hu_at(ph, p, radius=3.0):
    """Median HU within ``radius`` mm of world point ``p``."""
    inv = np.linalg.inv(ph.affine)
    c = p @ inv[:3, :3].T + inv[:3, 3]
    step = np.abs(np.diag(ph.affine)[:3])
    r = np.maximum(np.ceil(radius / step), 1).astype(int)
    lo, hi = np.maximum(np.rint(c).astype(int) - r, 0), np.rint(c).astype(int) + r + 1
    return float(np.median(ph.ct[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]))


def _frame(ph, level):
    info = ph.truth["column"][level]
    axes = np.array(info["axes"])
    W, D, _ = info["body_mm"]
    return np.array(info["centre"]), axes[:, 0], axes[:, 1], W, D


def _slice_world(ph, z):
    """(HU slice, world x, world y) of the axial slice nearest height z."""
    k = int(np.rint((z - ph.affine[2, 3]) / ph.affine[2, 2]))
    i, j = np.meshgrid(np.arange(ph.ct.shape[0]), np.arange(ph.ct.shape[1]), indexing="ij")
    x = ph.affine[0, 0] * i + ph.affine[0, 3]
    y = ph.affine[1, 1] * j + ph.affine[1, 3]
    return ph.ct[:, :, k].astype(float), x, y


def _region(ph, where, x, y):
    """(radius mm, centre x, centre y) of the largest connected region of ``where`` in an axial slice."""
    parts, n = ndimage.label(where)
    assert n >= 1
    sizes = ndimage.sum(np.ones(where.shape), parts, range(1, n + 1))
    k = int(np.argmax(sizes)) + 1
    radius = np.sqrt(sizes[k - 1] * abs(ph.affine[0, 0] * ph.affine[1, 1]) / np.pi)
    return float(radius), float(x[parts == k].mean()), float(y[parts == k].mean())


@pytest.fixture(scope="module")
def chest():
    return make_phantom(PhantomSpec(seed=21, levels=("T6", "T7"), inplane_mm=1.5, slice_mm=2.0))


def test_lungs_fill_the_paravertebral_gutters_not_the_mediastinum(chest):
    """Beside T7's body, 10 mm behind its centre on both sides and at its mid-depth on the right
    (the aorta lies at the left's), is lung;
    15 mm in front of the body on the midline (the posterior mediastinum) is soft tissue; beside a
    lumbar body there is no lung."""
    c, ex, ey, W, D = _frame(chest, "T7")
    for side, back in ((-1.0, -10.0), (1.0, -10.0), (1.0, 0.0)):
        assert _hu_at(chest, c + side * (W / 2 + 10.0) * ex + back * ey) < -600, (side, back)
    assert _hu_at(chest, c + (D / 2 + 15.0) * ey) > -200
    lumbar = make_phantom(PhantomSpec(seed=21, levels=("L3", "L4"), inplane_mm=1.5, slice_mm=2.0))
    c, ex, ey, W, D = _frame(lumbar, "L3")
    for side in (-1.0, 1.0):
        assert _hu_at(lumbar, c + side * (W / 2 + 10.0) * ex) > -200


def test_the_lungs_reach_down_behind_the_diaphragm():
    """At T12 the lung is only in the posterior recess: beside and behind the body, not in front
    of it (under the dome: liver, stomach)."""
    ph = make_phantom(PhantomSpec(seed=22, levels=("T11", "T12"), inplane_mm=1.5, slice_mm=2.0))
    c, ex, ey, W, D = _frame(ph, "T12")
    hu = {side: _hu_at(ph, c + side * (W / 2 + 25.0) * ex - 8.0 * ey) for side in (-1.0, 1.0)}
    assert max(hu.values()) < -600, hu
    for side in (-1.0, 1.0):
        assert _hu_at(ph, c + side * (W / 2 + 25.0) * ex + (D + 40.0) * ey, 4.0) > -200


def test_the_descending_aorta_runs_left_of_the_body_at_its_size():
    """With contrast, the T8 slice holds a round blood-dense section left of the body (patient
    left is -x), of 11-14 mm radius, touching the body's side (in a subject whose heart enhances
    less than its aorta, so that the two differ)."""
    for seed in range(30, 60):
        ph = make_phantom(PhantomSpec(seed=seed, levels=("T8", "T9"), inplane_mm=1.0, slice_mm=2.0))
        blood = ph.truth["subject"]["contrast_hu"]
        if blood is not None and ph.truth["subject"]["heart_share"] < 0.8:
            break
    c, ex, ey, W, D = _frame(ph, "T8")
    hu, x, y = _slice_world(ph, c[2])
    near = np.hypot(x - c[0], y - c[1]) < W / 2 + 40.0
    # the heart holds under 0.8 of the aorta's enhancement: keep within half that difference (noise filtered)
    hu = ndimage.median_filter(hu, 3)
    radius, cx, cy = _region(ph, (np.abs(hu - blood) < 0.1 * (blood - 40.0)) & near, x, y)
    assert 10.0 <= radius <= 15.0, radius
    assert cx < c[0] - W / 2  # left of the body
    assert np.hypot(cx - c[0], cy - c[1]) < W / 2 + 2 * 15.0


def test_the_trachea_is_an_air_tube_in_front_of_the_upper_column(chest):
    """Air in the midline in front of T4's body (the trachea, above the carina at T4-T5); none
    there at T7 (below it, where the airway has split into the bronchi and the midline is the
    mediastinum)."""
    ph = make_phantom(PhantomSpec(seed=23, levels=("T3", "T4"), inplane_mm=1.0, slice_mm=2.0))
    c, ex, ey, W, D = _frame(ph, "T3")
    hu, x, y = _slice_world(ph, c[2])
    air = (hu < -800) & (np.abs(x - c[0]) < 15.0) & (y > c[1] + D / 2) & (y < c[1] + D / 2 + 45.0)
    radius = _region(ph, air, x, y)[0]
    assert 5.5 <= radius <= 9.5, radius
    c, ex, ey, W, D = _frame(chest, "T7")
    assert _hu_at(chest, c + (D / 2 + 26.0) * ey) > -200


def test_the_superior_vena_cava_holds_the_injected_arms_bolus():
    """In a scan whose injected arm still holds undiluted contrast, T4's slice shows the superior
    vena cava at the bolus HU (far over any blood): round, 9-11 mm in radius, right
    of the body (+x) and in front of it."""
    for seed in range(100, 160):
        ph = make_phantom(PhantomSpec(seed=seed, levels=("T4", "T5"), inplane_mm=1.0, slice_mm=2.0))
        bolus = ph.truth["subject"]["bolus_hu"]
        if bolus is not None:
            break
    c, ex, ey, W, D = _frame(ph, "T4")
    hu, x, y = _slice_world(ph, c[2])
    hu = ndimage.median_filter(hu, 3)
    front = (y > c[1] + D / 2) & (np.abs(x - c[0]) < 80.0)
    radius, cx, cy = _region(ph, front & (np.abs(hu - bolus) < 0.15 * bolus), x, y)
    assert 8.0 <= radius <= 12.0, radius
    assert cx > c[0] + W / 2 and cy > c[1] + D / 2 + 20.0, (cx - c[0], cy - c[1])


def test_the_heart_enhances_by_its_share_of_the_aortas_contrast():
    """In front of T7-T8, 62 mm before the body and 17 mm left of it (inside any drawn heart), the
    HU is plain blood plus the subject's heart share of the aorta's excess: the truth's numbers."""
    seen = 0
    for seed in range(60, 90):
        ph = make_phantom(PhantomSpec(seed=seed, levels=("T7", "T8"), inplane_mm=1.5, slice_mm=2.0))
        truth = ph.truth["subject"]
        if truth["contrast_hu"] is None:
            continue
        c7, ex, ey, W, D = _frame(ph, "T7")
        c8 = _frame(ph, "T8")[0]
        p = (c7 + c8) / 2 + (D / 2 + 62.0) * ey - 17.0 * ex
        want = 40.0 + truth["heart_share"] * (truth["contrast_hu"] - 40.0)
        assert abs(_hu_at(ph, p, 4.0) - want) < 15.0, (seed, want)
        seen += 1
        if seen == 2:
            break
    assert seen == 2
