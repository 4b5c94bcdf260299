"""TOML configs: validation, includes, overrides, and the front-end defaults shared with FeatureConfig."""

from pathlib import Path

import pytest

from torchlip.config import ConfigError, FeaturesSection, apply_overrides, config_from_dict, load_config
from torchlip.corpus import FeatureConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_features_section_defaults_are_the_front_end_defaults():
    # the [features] keys mirror FeatureConfig so the TOML stays flat; their defaults must not drift apart
    assert FeaturesSection().feature_config() == FeatureConfig()


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    cfg = load_config(path)
    assert cfg.units.inventory and cfg.model.kind in ("hmm", "neural")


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
