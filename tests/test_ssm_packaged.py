"""The shape models that ship with the package: one per level of the packaged pipelines, keyed as
a build keys them, verified on load, and not used once the code or the atlas moves the key."""

import numpy as np
import pytest
from helpers import TINY_PIPELINE

from xspine_data.anatomy.levels import parse_levels
from xspine_data.config import load_pipeline
from xspine_data.package_models import PACKAGED_LEVELS
from xspine_data.stages import ssm


@pytest.mark.parametrize("name", sorted(PACKAGED_LEVELS))
def test_every_level_of_the_packaged_pipelines_has_its_model(name):
    """Fails when a change moves a packaged pipeline's keys (the phantom, the import, the SSM code
    or params) until ``python -m xspine_data.package_models`` is run: a release would otherwise ship
    stale models and its first build would silently take minutes again."""
    pipeline = load_pipeline(name)
    for level in parse_levels(PACKAGED_LEVELS[name]):
        path = ssm.PACKAGED / f"ssm-{ssm.level_key(pipeline, level)}.npz"
        assert path.is_file(), (
            f"{name} {level}: no packaged model {path.name} (run python -m xspine_data.package_models)"
        )
        model, _ = ssm.read_model(path, level)
        assert model.level == level and len(model.members) == pipeline.ssm.atlas_subjects


def test_a_packaged_model_is_the_model_a_build_makes_and_a_damaged_one_is_not_read(tmp_path, monkeypatch):
    from xspine_data import atlas
    from xspine_data.geometry.ssm import build_ssm
    from xspine_data.store.hashing import DigestCache

    pipeline = load_pipeline(str(TINY_PIPELINE))
    ((level, key, built),) = ssm.package(pipeline, ["L1"], tmp_path)
    assert built and ssm.package(pipeline, ["L1"], tmp_path) == [(level, key, False)]  # kept the second time
    p = pipeline.ssm
    members, _ = atlas.members_for(p, atlas.inputs_for(p, pipeline.import_, "L1", DigestCache()))
    fresh = build_ssm("L1", members, p.template_spacing_mm, p.variance_kept).to_arrays()
    monkeypatch.setattr(ssm, "PACKAGED", tmp_path)
    found, _ = ssm._from_cache("L1", key)
    for k, a in found.to_arrays().items():
        np.testing.assert_array_equal(a, fresh[k])
    # a file whose arrays do not match its recorded digest is not used (the level is built instead)
    path = tmp_path / f"ssm-{key}.npz"
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["mean"] = arrays["mean"] + 0.5
    np.savez(path, **arrays)
    monkeypatch.delenv(ssm.CACHE_ENV, raising=False)  # the session's atlas cache holds this level too
    assert ssm.read_model(path, "L1") is None and ssm._from_cache("L1", key) is None
    path.write_bytes(b"not a zip")
    assert ssm.read_model(path, "L1") is None
    # the atlas's shape version is in the key: a new one misses the packaged model
    monkeypatch.setattr(atlas, "ATLAS_VERSION", "a-new-one")
    assert ssm.level_key(pipeline, "L1") != key
