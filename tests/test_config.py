"""Pipeline configs: strict keys, validated and normalised values."""

import pytest

from xspine_data.config import ImportParams, load_pipeline, parse_pipeline
from xspine_data.errors import ConfigError


def test_default_pipeline_equals_dataclass_defaults():
    assert load_pipeline().import_ == ImportParams()


def test_ints_and_floats_hash_alike():
    assert ImportParams(margin_mm=15).to_dict() == ImportParams(margin_mm=15.0).to_dict()
    assert parse_pipeline("[import]\nmargin_mm = 15\n", "x").import_ == ImportParams()


@pytest.mark.parametrize(
    "text,needle",
    [
        ("[import]\nbone_above_hu = inf\n", "finite"),
        ("[import]\nspacing_mm = 'fine'\n", "finite"),
        ("[import]\nlevels = 5\n", "string"),
        ("[import]\nlevels = 'T1-X9'\n", "level"),
        ("[import]\nair_below_hu = 400.0\n", "air_below_hu < bone_above_hu"),
        ("name = 3\n", "string"),
        ("[import\n", "not valid TOML"),
    ],
)
def test_bad_values_are_refused_with_the_file_named(text, needle):
    with pytest.raises(ConfigError, match=needle) as e:
        parse_pipeline(text, "p.toml")
    assert "p.toml" in str(e.value)


def test_levels_are_canonical():
    assert ImportParams(levels="L1,T12").levels == ImportParams(levels="T12-L1").levels == "T12,L1"


def test_sim_table_is_validated_and_builds_the_simulator_parts():
    from xspine_data.config import parse_pipeline

    p = parse_pipeline("[sim]\nimage_px = 64\ncrop_px = 64\ncannula_length_mm = 100\n", "x.toml")
    assert p.sim.carm.image_px == 64 and p.sim.cannula.length_mm == 100.0
    assert p.sim.spectrum().energies_kev.max() < p.sim.kvp
    for text, needle in (
        ("[sim]\nimage_px = 0\n", "image_px"),
        ("[sim]\nsid_mm = 1100.0\n", "sid_mm < sdd_mm"),
        ("[sim]\nzoom = 2\n", "unknown key 'zoom'"),
    ):
        with pytest.raises(ConfigError, match=needle):
            parse_pipeline(text, "x.toml")


@pytest.mark.parametrize(
    "text, needle",
    [
        ("[episodes]\nsteps = 20\n", "steps >= 3 x min_phase_steps"),
        ("[sim]\nimage_px = 0\n", "image_px within"),
        ('[episodes]\nviews = ["ap", "top"]\n', "Expected views from"),
        ('[episodes]\ninit = "middle"\n', "init ="),
        ("[sim]\ncrop_px = 64\n", "image_px = crop_px"),
        ("[splits]\ntrain = 0.9\n", "train \\+ val \\+ test = 1"),
    ],
)
def test_bad_episode_configs_are_refused_before_any_work(text, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_pipeline(text, "x.toml")


def test_recipes_parse_and_the_demo_manifest_matches_the_embedded_one():
    from importlib import resources

    from helpers import REPO

    assert load_pipeline(REPO / "pipelines" / "paper.toml").splits.by == "episode"
    assert load_pipeline(REPO / "pipelines" / "paper.toml").episodes.steps == 200
    scale = load_pipeline(REPO / "pipelines" / "scale.toml")
    assert (scale.import_.spacing_mm, scale.sim.image_px, scale.episodes.steps) == (1.5, 256, 200)
    embedded = resources.files("xspine_data").joinpath("recipes/demo.csv").read_text()
    assert (REPO / "manifests" / "demo.csv").read_text() == embedded  # keep the two in step


def test_ablation_recipes_and_the_fractured_manifest_parse():
    from helpers import REPO

    from xspine_data.manifest import read_manifest
    from xspine_model.config import load_config
    from xspine_model.policies.act import Config as ActConfig

    views = {
        n: load_config(REPO / "pipelines" / f"act-paper-{n}.toml").model.views
        for n in ("ap-only", "lat-only", "no-crops")
    }
    assert views == {"ap-only": ("ap", "ap-crop"), "lat-only": ("lat", "lat-crop"), "no-crops": ("ap", "lat")}
    assert load_config(REPO / "pipelines" / "act-small.toml").model.hidden == 128
    act = load_config(REPO / "pipelines" / "act.toml").model
    assert act.recipe and act.geometry and act.backbone == "runs/landmarks"
    assert load_config(REPO / "pipelines" / "act-paper.toml").model == ActConfig(preset="study")
    assert load_pipeline(REPO / "pipelines" / "center.toml").episodes.init == "center"
    m = read_manifest(REPO / "manifests" / "fractures.csv")
    assert not m.errors and {s.dataset for s in m.subjects} == {"fractured"} and len(m.subjects) == 4
