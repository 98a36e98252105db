"""The structures-out benchmark's variants on a hand-built CT (benchmarks/bench_ct_ablation.py): a
body with a lung, an aorta, a vertebra and a scapula, and a couch under it apart from the body."""

import importlib.util

import numpy as np
import pytest
from helpers import REPO

from xspine_data.sim.materials import AIR, BONE, SOFT_TISSUE


@pytest.fixture(scope="module")
def bench():
    import sys

    sys.path.insert(0, str(REPO / "benchmarks"))  # it imports its sibling frames.py
    try:
        spec = importlib.util.spec_from_file_location("bench_ct_ablation", REPO / "benchmarks" / "bench_ct_ablation.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    return mod


@pytest.fixture(scope="module")
def ct():
    hu = np.full((48, 40, 8), -1000.0, np.float32)
    seg = np.zeros(hu.shape, np.int16)
    hu[4:44, 4:30] = 40.0  # the body
    hu[12:20, 10:18] = -850.0  # a lung inside it
    hu[24:30, 10:14], seg[24:30, 10:14] = 400.0, 52  # the aorta, with contrast
    hu[22:32, 20:26], seg[22:32, 20:26] = 300.0, 31  # L1
    hu[34:40, 20:26], seg[34:40, 20:26] = 500.0, 72  # the right scapula
    hu[2:46, 33:36] = 250.0  # the couch, apart from the body
    mats = np.where(hu < -500, AIR, np.where(hu >= 200, BONE, SOFT_TISSUE)).astype(np.uint8)
    return hu, mats, seg


def test_the_body_holds_its_lung_and_not_the_couch(bench, ct):
    hu, _, _ = ct
    body = bench.body_mask(hu)
    assert body[12:20, 10:18].all()  # the lung, filled in, in every slice to the volume's ends
    assert body[24:30, 10:14].all() and body[22:32, 20:26].all()
    assert not body[2:46, 33:36].any()


def test_each_variant_takes_out_its_structures_only(bench, ct):
    hu, mats, seg = ct
    body = bench.body_mask(hu)
    couch, aorta, l1, scapula = (slice(2, 46), slice(33, 36)), seg == 52, seg == 31, seg == 72

    h, m = bench.variant("table", hu, mats, seg, body)
    assert (h[couch] == -1000).all() and (m[couch] == AIR).all()
    assert np.array_equal(h[body], hu[body])

    h, m = bench.variant("contrast", hu, mats, seg, body)
    assert (h[aorta] == 40).all() and (m[aorta] == SOFT_TISSUE).all()
    assert np.array_equal(h[~aorta], hu[~aorta])

    h, m = bench.variant("spine", hu, mats, seg, body)
    assert np.array_equal(h[l1], hu[l1]) and (m[l1] == BONE).all()
    assert (h[aorta] == 40).all() and (h[scapula] == 40).all() and (h[couch] == -1000).all()
    assert (h[body & ~l1] == 40).all()  # the lung too: the vertebrae alone, in water

    h, m = bench.variant("all", hu, mats, seg, body)
    assert (h[aorta] == 40).all() and (h[scapula] == 40).all() and (h[couch] == -1000).all()
    assert np.array_equal(h[l1], hu[l1]) and (h[12:20, 10:18] == -850).all()

    h, _ = bench.variant("none", hu, mats, seg, body)
    assert np.array_equal(h, hu)
    with pytest.raises(SystemExit, match="unknown group"):
        bench.variant("heart", hu, mats, seg, body)
