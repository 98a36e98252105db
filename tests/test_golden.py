"""Pinned values: a change here means every existing store rebuilds (keys) or that
cached phantom imports are stale (phantom output). Both need a deliberate version bump.

- Keys: if `test_tiny_keys_are_pinned` (or the ssm/plan or episode one) fails, a default, the key recipe or a stage
  VERSION changed. If that was meant, update the pinned keys below.
- Phantom output: if `test_phantom_output_is_pinned` fails, the generator's output
  changed: bump PHANTOM_VERSION in xspine_data/anatomy/phantom.py and regenerate the
  numbers with the snippet in that test's docstring.
"""

import numpy as np
import pytest
from helpers import TINY_MANIFEST, TINY_PIPELINE

from xspine_data.anatomy.phantom import PHANTOM_VERSION, PhantomSpec, make_phantom
from xspine_data.config import load_pipeline
from xspine_data.manifest import read_manifest
from xspine_data.stages import import_ct
from xspine_data.store.hashing import DigestCache

PINNED_KEYS = {
    "tiny-01": "68848e6f30f9ff8c63308578d521beb05178e4109d514df399d57ee137fc226f",
    "tiny-02": "e50b40a000c0819a0e6873dda9bb05c102b5b6c02dbe46ed96262d680cc9fc74",
}


def test_tiny_keys_are_pinned():
    params = load_pipeline(TINY_PIPELINE).import_
    keys = {
        s.subject: import_ct.key_for(params, import_ct.unit_inputs(s, DigestCache()))
        for s in read_manifest(TINY_MANIFEST).subjects
    }
    assert keys == PINNED_KEYS


def test_tiny_ssm_and_plan_keys_are_pinned():
    """The L1 shape model of the tiny pipeline and tiny-01's L1 plan (keys only:
    the SSM holds the atlas seeds, PHANTOM_VERSION and the import params)."""
    from xspine_data import atlas
    from xspine_data.stages import plan, ssm

    p = load_pipeline(TINY_PIPELINE)
    key = ssm.key_for(p.ssm, atlas.inputs_for(p.ssm, p.import_, "L1", DigestCache()))
    assert key == "c303055c474a4c98d40ca6a2db43616b42ca7f74e0d22b178094d437fcea77c0"
    inputs = {"subject": "tiny-01", "level": "L1", "import": PINNED_KEYS["tiny-01"], "ssm": key}
    assert plan.key_for(p.plan, inputs) == "a8b6227fc7ecb30e0936e72f757f6b1c13d9b154f564803862b28d1a4fe81726"


def test_phantom_output_is_pinned():
    """Regenerate with:
    ph = make_phantom(PhantomSpec.from_uri("phantom:seed=11,levels=L1-L2,inplane=1.2"))
    print(ph.ct.shape, dict(zip(*np.unique(ph.labels, return_counts=True))), ph.ct.mean())
    Voxel counts get 0.5 % slack so that last-bit float differences between CPUs do not fail it.
    """
    assert PHANTOM_VERSION == "6"
    ph = make_phantom(PhantomSpec.from_uri("phantom:seed=11,levels=L1-L2,inplane=1.2"))
    assert ph.ct.shape == (272, 202, 107)
    counts = dict(zip(*np.unique(ph.labels, return_counts=True)))
    for label, n in {30: 11824, 31: 10656, 79: 7072}.items():
        assert counts[label] == pytest.approx(n, rel=0.005), label
    assert float(ph.ct.astype(np.float64).mean()) == pytest.approx(-363.087, abs=0.5)


def test_tiny_episode_key_is_pinned():
    """tiny-01's left L1 episode: the [episodes] and [sim] params, the plan and import keys, the repeat."""
    from xspine_data.stages import episodes

    p = load_pipeline(TINY_PIPELINE)
    inputs = {
        "trajectory": "tiny-01/L1/left",
        "plan": "a8b6227fc7ecb30e0936e72f757f6b1c13d9b154f564803862b28d1a4fe81726",
        "import": PINNED_KEYS["tiny-01"],
        "repeat": 0,
    }
    assert (
        episodes.key_for(p.episode_stage, inputs) == "419685e4b46167d15daf105718466ba13e3315b93fe81bcf3f34975a19e0a934"
    )
