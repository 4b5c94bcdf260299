"""TOML configs: validation, includes, overrides, and the front-end defaults shared with FeatureConfig."""

from pathlib import Path

import pytest

from torchlip.config import ConfigError, FeaturesSection, apply_overrides, config_from_dict, load_config
from torchlip.corpus import FeatureConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_features_section_is_the_front_end_config():
    # [features] is generated from FeatureConfig's fields (all but the windows), so the two cannot drift apart
    import dataclasses

    keys = {f.name for f in dataclasses.fields(FeaturesSection)}
    assert keys == {f.name for f in dataclasses.fields(FeatureConfig)} - {"windows"} | {"motion", "cache"}
    assert FeaturesSection().feature_config() == FeatureConfig()
    cfg = config_from_dict({"features": {"n_ceps": 16, "f0_max": 400.0, "pitch": {"threshold": 0.2},
                                         "markers": ["UL"]}})
    fc = cfg.features.feature_config()
    assert (fc.n_ceps, fc.f0_max, fc.pitch, fc.markers) == (16, 400.0, {"threshold": 0.2}, ("UL",))
    assert (fc.speech_dim, fc.energy_column) == (51, 16)
    assert FeatureConfig.from_dict(__import__("json").loads(fc.to_json())) == fc
    with pytest.raises(ConfigError, match="n_ceps: expected an integer"):
        config_from_dict({"features": {"n_ceps": "12"}})


def test_renamed_pitch_range_keys_still_read():
    with pytest.warns(DeprecationWarning, match="f_min is now called f0_min"):
        cfg = config_from_dict({"features": {"f_min": 70.0, "f_max": 500.0}})
    assert (cfg.features.f0_min, cfg.features.f0_max) == (70.0, 500.0)
    old = {"model_rate": 16000, "f_min": 75.0, "f_max": 450.0, "windows": [[0, 0, [1.0]]]}  # an old model.json
    fc = FeatureConfig.from_dict(old)
    assert (fc.f0_min, fc.f0_max, fc.windows) == (75.0, 450.0, ((0, 0, (1.0,)),))


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    assert cfg.units.inventory and cfg.model.kind in ("hmm", "neural", "joint", "ensemble")


def test_include_and_overrides(tmp_path):
    base = tmp_path / "base.toml"
    base.write_text('[units]\ninventory = "phone"\n[model]\nstates = 3\n')
    child = tmp_path / "child.toml"
    child.write_text('include = "base.toml"\n[model]\nstates = 4\n')
    cfg = load_config(child, ["model.mixtures.lips=2", "units.motion_units=7"])
    assert (cfg.units.inventory, cfg.model.states, cfg.model.mixtures["lips"], cfg.units.motion_units) == ("phone", 4, 2, 7)
    assert cfg.model.mixtures["speech"] == 2  # other mixture keys keep their defaults


@pytest.mark.parametrize("data, match", [
    ({"model": {"statez": 3}}, "statez"),
    ({"modle": {}}, "modle"),
    ({"model": {"states": "five"}}, "integer"),
    ({"units": {"inventory": "visemes"}}, "inventory"),
    ({"model": {"mixtures": {"speach": 2}}}, "speach"),
])
def test_bad_configs_name_the_problem(data, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(data)


def test_bad_override_syntax():
    with pytest.raises(ConfigError, match="SECTION.KEY=VALUE"):
        apply_overrides({}, ["states=3"])


def test_a_trained_models_config_round_trips(hmm_model, neural_model):
    import json

    from torchlip.config import Config, model_config

    for d in (hmm_model, neural_model):
        meta = json.loads((d / "model.json").read_text())
        cfg = model_config(meta, str(d))
        assert isinstance(cfg, Config) and cfg.to_dict() == meta["config"]
        from torchlip.features import FrontEnd

        assert FrontEnd.of_model(d).config == FeatureConfig.from_dict(meta["features"])
    assert model_config({}).units.inventory == Config().units.inventory  # nothing recorded: the defaults
    with pytest.raises(ConfigError, match="unknown key"):
        model_config({"config": {"units": {"inventory": "eVis", "bogus": 1}}})
