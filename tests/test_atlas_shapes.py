"""The phantom atlas's shapes are pinned (``atlas.ATLAS_VERSION``), apart from the phantoms' rendering.

The default pipeline plans a real CT with shape models built from phantom vertebrae. If a phantom
change moved those vertebrae, every real CT's plans would move with it, silently (the chest CT's
accepted pedicles went from 28 to 24 of 30 that way between phantom v1 and v7). These tests fail
when a change moves them. Then, deliberately: bump ``ATLAS_VERSION`` in ``xspine_data/atlas.py``,
re-package the shape models (``python -m xspine_data.package_models``), check both real CTs'
acceptance per level (``python benchmarks/bench_plan.py``) and update the values below (the
snippets are in the docstrings).
"""

import hashlib

import numpy as np
import pytest
import trimesh

from xspine_data import atlas
from xspine_data.anatomy.levels import PROCEDURE_LEVELS
from xspine_data.anatomy.phantom import vertebra_shapes
from xspine_data.config import load_pipeline

#: the default pipeline's 8 members x 17 levels, their signed distance on a 5 mm grid (local mm)
SHAPES_DIGEST = "d33fe5bbaa8817016c5026e62da2a93c1279d0d7b745f8573b866964db2b29e4"


def _grid() -> np.ndarray:
    axes = np.arange(-45, 46, 5.0), np.arange(-80, 41, 5.0), np.arange(-30, 31, 5.0)
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def shapes_digest() -> str:
    """sha256 of every default-atlas member's vertebra SDF, rounded to 1 um, on ``_grid``."""
    p = load_pipeline("default")
    g, h = _grid(), hashlib.sha256()
    for level in PROCEDURE_LEVELS:
        for spec in atlas.phantom_specs(p.ssm, level):
            h.update((np.round(vertebra_shapes(spec)[level].sdf(g), 3) + 0.0).tobytes())
    return h.hexdigest()


def test_atlas_vertebrae_are_pinned():
    """Regenerate with ``print(shapes_digest())``."""
    assert atlas.ATLAS_VERSION == "7"
    assert shapes_digest() == SHAPES_DIGEST, (
        "a phantom change moved the atlas's vertebrae: bump atlas.ATLAS_VERSION and re-package (this file's docstring)"
    )


def test_an_atlas_member_mesh_is_pinned():
    """The mesh one member becomes (the phantom's mask painted, imported at 0.5 mm): the path the
    digest above does not cover. Regenerate with
    ``m = atlas.phantom_member(atlas.phantom_specs(p.ssm, "T4")[0], "T4", p.import_)``, its volume
    and area, and ``m.landmarks``. 0.1 % slack for last-bit float differences between CPUs."""
    p = load_pipeline("default")
    m = atlas.phantom_member(atlas.phantom_specs(p.ssm, "T4")[0], "T4", p.import_)
    mesh = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert mesh.volume == pytest.approx(18929.0, rel=1e-3)
    assert mesh.area == pytest.approx(7626.0, rel=1e-3)
    np.testing.assert_allclose(m.landmarks[:2], [[-14.834, -32.619, 5.564], [-6.227, 3.771, -3.702]], atol=2e-3)


def test_the_rendering_does_not_enter_the_atlas(monkeypatch):
    """A second formulation of 'atlas shapes do not depend on the rendering': a member made with
    other disc and CSF HU and no ribs (the rib painter also draws from the phantom's generator)
    has the same mesh."""
    from xspine_data.anatomy import phantom

    p = load_pipeline("default")
    spec = atlas.phantom_specs(p.ssm, "T4")[0]
    before = atlas.phantom_member(spec, "T4", p.import_)
    monkeypatch.setattr(phantom, "HU_DISC", phantom.HU_DISC + 200.0)
    monkeypatch.setattr(phantom, "HU_CSF", phantom.HU_CSF + 200.0)
    monkeypatch.setattr(phantom, "_ribs", lambda *a, **k: None)
    after = atlas.phantom_member(spec, "T4", p.import_)
    np.testing.assert_array_equal(before.vertices, after.vertices)
