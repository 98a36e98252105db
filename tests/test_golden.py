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
    "tiny-01": "b5e684b48b146992ca437d3ff21936b5a757f150698622b331c5ac748807a458",
    "tiny-02": "1873d239ee56de8405a9ed820bc2be829dd555bee42b9748a46a992f08afba8e",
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
    the SSM holds the atlas seeds, ATLAS_VERSION and the import params)."""
    from xspine_data import atlas
    from xspine_data.stages import plan, ssm

    p = load_pipeline(TINY_PIPELINE)
    key = ssm.key_for(p.ssm, atlas.inputs_for(p.ssm, p.import_, "L1", DigestCache()))
    assert key == "dc810609821a1877c6e1c74728c8193684b49704843a42c92081db7d09615358"
    inputs = {"subject": "tiny-01", "level": "L1", "import": PINNED_KEYS["tiny-01"], "ssm": key}
    assert plan.key_for(p.plan, inputs) == "2f9847ec58f052b00d21dd54794de5d527e68141c3e875fa170e76611e1ead14"


def test_phantom_output_is_pinned():
    """Regenerate with:
    ph = make_phantom(PhantomSpec.from_uri("phantom:seed=11,levels=L1-L2,inplane=1.2"))
    print(ph.ct.shape, dict(zip(*np.unique(ph.labels, return_counts=True))), ph.ct.mean())
    Voxel counts get 0.5 % slack so that last-bit float differences between CPUs do not fail it.
    """
    assert PHANTOM_VERSION == "7"
    ph = make_phantom(PhantomSpec.from_uri("phantom:seed=11,levels=L1-L2,inplane=1.2"))
    assert ph.ct.shape == (272, 202, 107)
    counts = dict(zip(*np.unique(ph.labels, return_counts=True)))
    for label, n in {30: 11824, 31: 10656, 79: 7072}.items():
        assert counts[label] == pytest.approx(n, rel=0.005), label
    assert float(ph.ct.astype(np.float64).mean()) == pytest.approx(-363.964, abs=0.5)


def test_tiny_episode_key_is_pinned():
    """tiny-01's left L1 episode: the [episodes] and [sim] params, the plan and import keys, the repeat."""
    from xspine_data.stages import episodes

    p = load_pipeline(TINY_PIPELINE)
    inputs = {
        "trajectory": "tiny-01/L1/left",
        "plan": "2f9847ec58f052b00d21dd54794de5d527e68141c3e875fa170e76611e1ead14",
        "import": PINNED_KEYS["tiny-01"],
        "repeat": 0,
    }
    assert (
        episodes.key_for(p.episode_stage, inputs) == "76c4f40622e1d36861f1dad3cb2e321c4b3d193a348e13dc8ef9a1002fe6481c"
    )
