"""Each kind's recipe is its defaults: ACT's two presets against the sizes the study and the recipe
name, the removed switches read back from runs made before (and refused at any other value), and a
detector trained before the level conditioned it loaded as it was trained."""

import json

import pytest
import torch

from xspine_data.errors import ConfigError
from xspine_model.config import RunConfig
from xspine_model.policies.act import Config as ActConfig
from xspine_model.policies.act.config import REMOVED
from xspine_model.policies.landmarks import Config as LandmarkConfig
from xspine_model.policies.landmarks import Detector
from xspine_model.policies.landmarks.config import LEVELS
from xspine_model.policies.landmarks.detector import conditioning, with_level_film


def test_act_is_the_recipe_unless_told_the_study_and_each_preset_has_its_sizes():
    with pytest.raises(ConfigError, match=r'backbone.*preset = "study"'):
        ActConfig()  # the recipe reads a landmark run's detector
    recipe = ActConfig(backbone="runs/landmarks")
    assert recipe.recipe and recipe.geometry
    # the recipe's sizes and rollout settings (pipelines/act.toml's comment, docs/policies.md)
    assert (recipe.hidden, recipe.feedforward, recipe.heads, recipe.encoder_layers, recipe.vae_layers) == (
        128,
        512,
        4,
        2,
        2,
    )
    assert (recipe.ensemble_m, recipe.probe_mm, recipe.backbone_width) == (-0.3, 40.0, None)
    study = ActConfig(preset="study")
    # the study's ACT: ResNet18 (width 64), hidden 512, feedforward 3200, 8 heads, 4 + 1 + 4 layers,
    # latent 32, chunk 20, ACT's ensembler m = 0.01
    assert (study.backbone_width, study.hidden, study.feedforward, study.heads) == (64, 512, 3200, 8)
    assert (study.encoder_layers, study.decoder_layers, study.vae_layers, study.latent, study.chunk) == (
        4,
        1,
        4,
        32,
        20,
    )
    assert (study.ensemble_m, study.probe_mm, study.recipe, study.geometry) == (0.01, 0.0, False, False)
    assert ActConfig(preset="study", hidden=32, heads=4).hidden == 32  # a size given beats the preset's
    # one direction cannot be triangulated: the recipe's view ablation has no geometry token
    assert not ActConfig(backbone="runs/x", views=("ap", "ap-crop")).geometry
    for kwargs, needle in (
        (dict(preset="study", backbone="runs/x"), "no model backbone"),
        (dict(backbone="runs/x", backbone_width=16), "backbone_width"),
        (dict(preset="study", probe_mm=40.0), "probe_mm = 0"),
        (dict(preset="paper"), "preset"),
    ):
        with pytest.raises(ConfigError, match=needle):
            ActConfig(**kwargs)
    assert RunConfig.from_dict({"model": {"preset": "study"}}).model == study


def _legacy_recipe() -> dict:
    """The [model] record of a recipe run trained before the presets (runs/dagger's config.json)."""
    on = {k: True for k in REMOVED}
    return {"kind": "act", "views": ["ap", "lat", "ap-crop", "lat-crop"], "backbone": "runs/lm",
            "backbone_width": 64, "hidden": 128, "feedforward": 512, "heads": 4, "encoder_layers": 2,
            "decoder_layers": 1, "vae_layers": 2, "latent": 32, "chunk": 20, "dropout": 0.1, "action_dim": 11,
            "ensemble_m": -0.3, "probe_mm": 40.0, **on, "backbone_cache": False}  # fmt: skip


def test_runs_made_before_the_presets_load_as_trained_and_removed_variants_are_refused():
    cfg = RunConfig.from_dict({"model": _legacy_recipe()}, "runs/dagger/config.json").model
    assert cfg == ActConfig(backbone="runs/lm")  # every switch at the recipe's value
    study = {"kind": "act", "backbone": "", "backbone_width": 16, "hidden": 128, "heads": 4,
             **{k: False for k in REMOVED}}  # fmt: skip
    got = RunConfig.from_dict({"model": study}).model
    assert got.preset == "study" and got.backbone_width == 16 and got.ensemble_m == 0.01
    for key in ("geometry_actions", "motion_check", "freeze_backbone"):
        with pytest.raises(ConfigError, match=rf"old\.json: \[model\] {key} = false is a variant removed"):
            RunConfig.from_dict({"model": {**_legacy_recipe(), key: False}}, "old.json")
    with pytest.raises(ConfigError, match="camera_tokens = true is a variant removed"):
        RunConfig.from_dict({"model": {**study, "camera_tokens": True}})
    # an AP-only recipe had no geometry: its record says so and loads
    ap = {**_legacy_recipe(), "views": ["ap", "ap-crop"], **{k: False for k in REMOVED if k.startswith("geometry_")}}
    assert not RunConfig.from_dict({"model": ap}).model.geometry
    # the landmark policy: the level's FiLM and prior are always on
    lm = {"kind": "landmarks", "width": 4, "level_film": True, "level_prior": True}
    assert RunConfig.from_dict({"model": lm}).model == LandmarkConfig(width=4)
    with pytest.raises(ConfigError, match="level_film = false is a variant removed"):
        RunConfig.from_dict({"model": {**lm, "level_film": False}}, "lm.toml")
    assert json.loads(RunConfig.from_dict({"model": lm}).to_json())["model"].keys().isdisjoint({"level_film"})


def test_a_detector_trained_before_the_level_film_reads_as_trained():
    """A checkpoint without the (view, level) FiLM gets it at its start, zero: the detector then
    reads the same at every level, as the detector it was; once trained, levels read apart."""
    torch.manual_seed(0)
    det = Detector(LandmarkConfig(width=4, views=("ap", "lat")))
    old = {k: v for k, v in det.state_dict().items() if not k.startswith("level_")}
    with pytest.raises(RuntimeError, match="level_low"):
        Detector(LandmarkConfig(width=4, views=("ap", "lat"))).load_state_dict(old)
    fresh = Detector(LandmarkConfig(width=4, views=("ap", "lat")))
    fresh.level_low.weight.data.normal_()  # whatever it held before
    fresh.load_state_dict(with_level_film(old))
    assert fresh.level_low.weight.shape == (2 * len(LEVELS), 2 * 8 * 4) and not fresh.level_low.weight.any()
    x = torch.randn(2, 1, 64, 64)
    views, side = torch.arange(2), torch.tensor([1])
    with torch.no_grad():
        heats = [fresh(x, *conditioning(views, side, torch.tensor([lv])))[0] for lv in (0, 11, 16)]
        assert all(torch.equal(heats[0], h) for h in heats[1:])
        for emb in (fresh.level_low, fresh.level_high):  # each FiLM, at the bottleneck and the head, reads the level
            emb.weight.normal_()
            assert not torch.allclose(fresh(x, *conditioning(views, side, torch.tensor([11])))[0], heats[0])
            emb.weight.zero_()
    with pytest.raises(ValueError, match="treated level"):
        fresh(x, conditioning(views, side, None)[0], None)
