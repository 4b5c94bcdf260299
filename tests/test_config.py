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


def test_no_argument_is_the_default_recipe_and_the_dataclasses_agree_with_it():
    import tomllib

    from torchlip.config import Config, recipe_path

    default = load_config("default")
    assert load_config(None).to_dict() == default.to_dict() == load_config(CONFIGS / "default.toml").to_dict()
    # every key the default recipe writes down is the dataclass default, but the demo corpus's held-out split
    written = tomllib.loads(recipe_path("default").read_text())
    plain = Config().to_dict()
    differ = {(sec, k) for sec, keys in written.items() for k, v in keys.items() if plain[sec][k] != default.to_dict()[sec][k]}
    assert differ == {("corpus", "test_glob")}


def test_recipes_resolve_by_name_and_unknown_names_list_them(tmp_path, monkeypatch):
    from torchlip.config import recipe_names

    names = recipe_names()
    assert {"default", "stem-e2va", "generic", "neural", "bilstm"} <= set(names)
    monkeypatch.chdir(tmp_path)  # no configs/ folder here: names resolve inside the package
    assert load_config("stem-e2va").model.kind == "ensemble"
    assert load_config("neural.toml").model.kind == "neural"
    with pytest.raises(ConfigError, match=r"no such config file or recipe.*'stem-e2va'"):
        load_config("stem-e2va-nosuch")
    with pytest.raises(ConfigError, match="config file not found"):
        load_config("elsewhere/mine.toml")
    (tmp_path / "stem-e2va").write_text('[model]\nkind = "joint"\n')  # an existing file wins over a recipe name
    assert load_config("stem-e2va").model.kind == "joint"


def test_a_bad_override_is_blamed_on_the_override_not_the_file():
    with pytest.raises(ConfigError) as e:
        load_config("default", overrides=["units.bogus=1"])
    assert str(e.value).startswith("--set 'units.bogus=1': unknown key 'bogus' in [units]")
    with pytest.raises(ConfigError, match=r"^--set 'nosuch.x=1': unknown section \[nosuch\]"):
        load_config("default", overrides=["nosuch.x=1"])
    with pytest.raises(ConfigError, match=r"with --set model.states=\"five\".*\[model\] states: expected an integer"):
        load_config("default", overrides=['model.states="five"'])


def test_every_section_is_read_by_one_typed_reader():
    from torchlip.config import Config, Section, sections
    from torchlip.joint.config import JointConfig
    from torchlip.nn.config import NeuralConfig

    assert all(issubclass(cls, Section) for cls in sections().values())
    with pytest.raises(ConfigError, match=r"\[neural\] hidden: expected an integer"):
        config_from_dict({"model": {"kind": "neural"}, "neural": {"hidden": 1.5}})
    with pytest.raises(ConfigError, match="model.json: epochs: expected an integer"):
        NeuralConfig.from_dict({"epochs": "80"}, "model.json:")
    cfg = config_from_dict({"model": {"kind": "neural"}})
    assert isinstance(cfg.neural, NeuralConfig) and cfg.joint is None and cfg.to_dict()["neural"] == NeuralConfig().to_dict()
    with pytest.raises(TypeError, match="expected a NeuralConfig"):
        cfg.neural = JointConfig()
    cfg.neural = None
    assert "neural" not in cfg.to_dict() and isinstance(Config().kind_section("joint"), JointConfig)
    with pytest.raises(ConfigError, match=r"\[model\] kind = 'nosuch'; expected one of \['hmm', 'neural', 'joint', 'ensemble'"):
        config_from_dict({"model": {"kind": "nosuch"}})


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    assert cfg.units.inventory and cfg.model.kind in ("hmm", "neural", "joint", "ensemble")
    assert load_config(path.stem).to_dict() == cfg.to_dict()  # the same recipe by name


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


@pytest.mark.slow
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
