"""Shared fixtures: tiny seeded phantoms, stores, the real example CT."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from xspine_data.anatomy import totalseg
from xspine_data.anatomy.phantom import PhantomSpec, make_phantom


@pytest.fixture(scope="session", autouse=True)
def _atlas_cache(tmp_path_factory):
    """One phantom atlas per test session: every store the tests build takes its shape models from
    a session cache (``XSPINE_ATLAS_CACHE``) once one build has made them; the cache's own test
    checks that they equal models built from scratch. ``XSPINE_TEST_ATLAS_CACHE`` names a folder
    that outlives the session instead (``benchmarks/bench_mutants.py``: one atlas for its many runs)."""
    from xspine_data.stages.ssm import CACHE_ENV

    old = os.environ.get(CACHE_ENV)
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")  # the workers of one run share it (writes are atomic)
    base = tmp_path_factory.getbasetemp()
    shared = os.environ.get("XSPINE_TEST_ATLAS_CACHE")
    os.environ[CACHE_ENV] = shared or str(base.parent / f"atlas-cache-{run}" if run else base / "atlas-cache")
    yield
    if old is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = old


@pytest.fixture(scope="session")
def small_phantom():
    """Two lumbar levels at a coarse clinical-like spacing (fast)."""
    return make_phantom(PhantomSpec(seed=7, levels=("L1", "L2"), inplane_mm=1.0, slice_mm=2.5))


@pytest.fixture
def write_subject(tmp_path):
    """Write a CT and a multilabel seg to tmp_path/<name>/ and return their paths."""

    def _write(name, ct, labels, affine, seg_affine=None, with_table=True):
        d = tmp_path / name
        d.mkdir(parents=True, exist_ok=True)
        totalseg.write_ct(d / "ct.nii.gz", ct, affine)
        totalseg.write_multilabel(
            d / "seg.nii.gz", labels, affine if seg_affine is None else seg_affine, with_table=with_table
        )
        return d / "ct.nii.gz", d / "seg.nii.gz"

    return _write


@pytest.fixture(scope="session")
def example_ct(tmp_path_factory):
    """The real diffdrr CT + TotalSegmentator mask (downloaded once per machine)."""
    from xspine_data.example import fetch_example_ct

    dest = Path(os.environ.get("XSPINE_EXAMPLE_DIR", Path.home() / ".cache" / "xspine" / "example-ct"))
    return fetch_example_ct(dest)


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory):
    """The tiny manifest built through every stage once (read-only for tests: copy to modify)."""
    from helpers import TINY_MANIFEST, TINY_PIPELINE

    from xspine_data.pipeline import build

    root = tmp_path_factory.mktemp("tiny") / "store"
    res = build(str(TINY_MANIFEST), str(TINY_PIPELINE), str(root), workers=1)
    assert res.ok, res.record
    return root
