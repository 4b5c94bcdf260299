"""System configuration: TOML files read with :mod:`tomllib` into typed, validated sections.

A config file has the sections below; every key is optional (defaults shown by the dataclasses) and an
unknown section or key is an error that names it. ``include = "other.toml"`` at the top level reads another
file first (relative to this one) and overrides it key by key, so per-inventory configs stay three lines.

``[corpus]``   where the data is and how to split it: ``root`` (a directory, or ``"demo"`` for the shipped
               VocalTractLab corpus), ``layout`` (reader; empty = guess), ``test_glob`` (held-out utterance ids);
               how imperfect utterances are screened (:mod:`torchlip.corpus.screen`): ``on_error``
               (exclude | fail), ``min_utterances``, ``min_duration``, ``warn_clipped``, ``max_clipped``,
               ``min_valid_motion``.
``[features]`` the front end (:class:`torchlip.corpus.FeatureConfig` fields) and ``motion``: which static motion
               features form the generated stream (names from the lip extractor, e.g. opening, protrusion).
``[units]``    the unit inventory (2vis, sVis, pbVis, eVis, phone; or ``motion`` for data-driven units with
               ``motion_units = K``), the phone set of the labels, the silence unit, the context.
``[model]``    ``kind`` (hmm | neural | joint | ensemble), states per unit, skips, mixtures per stream.
``[training]`` the HTS-style recipe's iteration counts, floors, batch size, seed.
``[clustering]`` decision-tree state clustering per stream: MDL or a likelihood-gain threshold.
``[recognition]`` bigram discount, LM scale, insertion penalty.
``[generation]`` MLPG: mixture handling, global variance.
``[refine]``   optional MGE / trajectory-likelihood refinement of the lip stream.
``[neural]``   the neural lip model (:mod:`torchlip.nn.config`).
``[joint]``    the joint-density GMM / ergodic joint HMM lip model (:mod:`torchlip.joint.config`).
``[ensemble]`` an ensemble of joint and neural models whose trajectories are fused (:mod:`torchlip.ensemble.config`).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import importlib
import warnings
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

from torchlip.features.frontend import RENAMED_KEYS, FeatureConfig

__all__ = ["ConfigError", "Config", "load_config", "config_from_dict", "model_config", "apply_overrides", "SECTIONS"]


class ConfigError(ValueError):
    """A config that cannot be used: unknown keys, wrong types, values out of range (named in the message)."""


@dataclass
class CorpusSection:
    root: str = "demo"
    layout: str = ""
    test_glob: list = field(default_factory=list)
    max_utterances: int = 0  # 0: all
    # per-utterance screening (torchlip.corpus.screen): an imperfect utterance is masked, warned about or excluded
    on_error: str = "exclude"  # exclude | fail (any exclusion is an error; train.py --strict)
    min_utterances: int = 2  # fewest usable training utterances
    min_duration: float = 0.3  # seconds of audio
    warn_clipped: float = 0.001  # fraction of clipped samples: used with a warning above this
    max_clipped: float = 0.25  # ... and excluded above this
    min_valid_motion: float = 0.5  # fraction of frames with valid lip features

    def screen_policy(self, tolerance: float = 0.1):
        """The :class:`~torchlip.corpus.screen.ScreenPolicy` of these keys (``tolerance``: ``[features]``'s)."""
        from torchlip.corpus.screen import ScreenPolicy

        return ScreenPolicy(self.on_error, self.min_utterances, self.min_duration, self.warn_clipped,
                            self.max_clipped, self.min_valid_motion, tolerance)


def _feature_config(self):
    """The front end's :class:`~torchlip.features.FeatureConfig` of this section (its shared fields)."""
    return FeatureConfig.from_dict({f.name: getattr(self, f.name) for f in dataclasses.fields(FeatureConfig)
                                    if hasattr(self, f.name)})


def _features_section():
    """``[features]``: every field of :class:`~torchlip.features.FeatureConfig` (one list of fields, so the two
    cannot drift; tuples become TOML lists) except ``windows`` (the models are built for the seed's Δ / Δ²
    windows), plus the system's own keys: ``motion`` (which static motion features form the generated stream)
    and ``cache`` (the feature cache folder)."""
    base = FeatureConfig()
    shared = []
    for f in dataclasses.fields(FeatureConfig):
        if f.name == "windows":
            continue
        v = getattr(base, f.name)
        v = list(v) if isinstance(v, tuple) else v
        shared.append((f.name, type(v), field(default_factory=functools.partial(copy.deepcopy, v))))
    own = [("motion", list, field(default_factory=lambda: ["opening", "protrusion"])),
           ("cache", str, field(default="out/cache"))]
    cls = dataclasses.make_dataclass("FeaturesSection", shared + own, namespace={"feature_config": _feature_config})
    cls.__module__ = __name__
    return cls


FeaturesSection = _features_section()


@dataclass
class UnitsSection:
    inventory: str = "eVis"
    phone_set: str = ""  # empty: the corpus's own (corpus.json phone_set), else arpabet
    silence: str = "sil"  # silence phones become this unit ("" keeps the inventory's own mapping)
    context: str = "triphone"  # triphone | none
    motion_units: int = 0  # K for inventory = "motion"
    labels: str = ""  # "": the corpus's own; "pocketsphinx": phones recognised by pocketsphinx where it has none


@dataclass
class ModelSection:
    kind: str = "hmm"
    states: int = 5
    max_skip: int = 0
    mixtures: dict = field(default_factory=lambda: {"speech": 2, "lf0": 1, "lips": 1})
    recognition_mixtures: dict = field(default_factory=lambda: {"speech": 4, "lf0": 1})


@dataclass
class TrainingSection:
    init_iterations: int = 4
    embedded_iterations: int = 4
    mixup_iterations: int = 2
    tied_iterations: int = 3
    variance_floor: float = 0.01
    batch_frames: int = 12000
    seed: int = 0
    lip_stream_weight: float = 1.0


@dataclass
class ClusteringSection:
    criterion: str = "mdl"  # mdl | threshold
    mdl_factor: float = 1.0
    threshold: float = 0.0
    min_occupancy: float = 10.0


@dataclass
class RecognitionSection:
    engine: str = "hmm"  # hmm | pocketsphinx | auto (see torchlip.recognition)
    # an external recogniser's units: realigned by the model's speech streams only when a transcript gave them
    # ("transcript"), always, or never (its spans kept, each unit's states spread evenly)
    realign: str = "transcript"
    fit_margin: float = 15.0  # auto: the own recogniser where speech is within this (nats/frame) of the training fit
    discount: float = -1.0  # < 0: estimated (n1 / (n1 + 2 n2))
    lm_scale: float = 5.0
    insertion_penalty: float = 0.0
    streams: list = field(default_factory=lambda: ["speech", "lf0"])


@dataclass
class GenerationSection:
    mixture: str = "em"  # em | best
    em_iterations: int = 5
    global_variance: bool = True
    gv_weight: float = 1.0
    gv_iterations: int = 20
    max_chunk_seconds: float = 30.0


@dataclass
class RefineSection:
    method: str = "none"  # none | mge | trajectory
    iterations: int = 50
    learning_rate: float = 0.01
    variances: bool = True


SECTIONS = {
    "corpus": CorpusSection,
    "features": FeaturesSection,
    "units": UnitsSection,
    "model": ModelSection,
    "training": TrainingSection,
    "clustering": ClusteringSection,
    "recognition": RecognitionSection,
    "generation": GenerationSection,
    "refine": RefineSection,
    "neural": "torchlip.nn.config:NeuralConfig",
    "joint": "torchlip.joint.config:JointConfig",
    "ensemble": "torchlip.ensemble.config:EnsembleConfig",
}

_CHOICES = {
    ("corpus", "on_error"): ("exclude", "fail"),
    ("units", "inventory"): ("2vis", "sVis", "pbVis", "eVis", "phone", "motion"),
    ("units", "context"): ("triphone", "none"),
    ("units", "labels"): ("", "pocketsphinx"),
    ("model", "kind"): ("hmm", "neural", "joint", "ensemble"),
    ("clustering", "criterion"): ("mdl", "threshold"),
    ("recognition", "engine"): ("hmm", "pocketsphinx", "auto"),
    ("recognition", "realign"): ("transcript", "always", "never"),
    ("generation", "mixture"): ("em", "best"),
    ("refine", "method"): ("none", "mge", "trajectory"),
}


def _section_class(name: str):
    target = SECTIONS[name]
    if isinstance(target, str):
        mod, _, cls = target.partition(":")
        target = getattr(importlib.import_module(mod), cls)
    return target


def _check_type(where: str, default: Any, value: Any) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        value = float(value)
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
    elif isinstance(default, list):
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
    elif isinstance(default, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
    return value


@dataclass
class Config:
    """A validated configuration; ``cfg.corpus.root``, ``cfg.model.states``, ... (see the module docstring)."""

    corpus: CorpusSection = field(default_factory=CorpusSection)
    features: FeaturesSection = field(default_factory=FeaturesSection)
    units: UnitsSection = field(default_factory=UnitsSection)
    model: ModelSection = field(default_factory=ModelSection)
    training: TrainingSection = field(default_factory=TrainingSection)
    clustering: ClusteringSection = field(default_factory=ClusteringSection)
    recognition: RecognitionSection = field(default_factory=RecognitionSection)
    generation: GenerationSection = field(default_factory=GenerationSection)
    refine: RefineSection = field(default_factory=RefineSection)
    neural: Any = None
    joint: Any = None
    ensemble: Any = None
    source: str = ""

    def to_dict(self) -> dict:
        out = {}
        for name in SECTIONS:
            sec = getattr(self, name)
            if sec is not None:
                out[name] = dataclasses.asdict(sec)
        return out


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k in SECTIONS:
            out[k] = {**out[k], **v}
        else:
            out[k] = v
    return out


def _read(path: Path, seen: tuple = ()) -> dict:
    if path in seen:
        raise ConfigError(f"{path}: include cycle")
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    inc = data.pop("include", None)
    if inc is not None:
        if not isinstance(inc, str):
            raise ConfigError(f"{path}: include: expected a file name")
        data = _merge(_read((path.parent / inc).resolve(), seen + (path,)), data)
    return data


def config_from_dict(data: dict, source: str = "<dict>") -> Config:
    """Validate a plain dict (TOML-shaped) into a :class:`Config`; errors name ``source`` and the key."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a table of sections")
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) {unknown}; known sections are {sorted(SECTIONS)}")
    cfg = Config(source=source)
    kind = (data.get("model") or {}).get("kind")
    own = {kind}
    if kind == "ensemble":  # an ensemble's member kinds have their sections too
        members = (data.get("ensemble") or {}).get("members", ["joint", "neural"])
        own |= set(members) if isinstance(members, list) and all(isinstance(m, str) for m in members) else set()
    for name in SECTIONS:
        raw = data.get(name)
        if raw is None and name in ("neural", "joint", "ensemble") and name not in own:
            continue  # a model kind's own section exists only for that kind (or where the file has one)
        raw = {} if raw is None else raw
        if not isinstance(raw, dict):
            raise ConfigError(f"{source}: [{name}] must be a table")
        if name == "features" and any(k in raw for k in RENAMED_KEYS):
            old = [k for k in RENAMED_KEYS if k in raw]
            warnings.warn(f"{source}: [features] " + ", ".join(f"{k} is now called {RENAMED_KEYS[k]}" for k in old),
                          DeprecationWarning, stacklevel=3)
            raw = {RENAMED_KEYS.get(k, k): v for k, v in raw.items()}
        cls = _section_class(name)
        defaults = cls()
        fields = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(raw) - fields)
        if bad:
            raise ConfigError(f"{source}: unknown key(s) {bad} in [{name}]; known keys are {sorted(fields)}")
        values = {}
        for k, v in raw.items():
            values[k] = _check_type(f"{source}: [{name}] {k}", getattr(defaults, k), v)
            choices = _CHOICES.get((name, k))
            if choices is not None and values[k] not in choices:
                raise ConfigError(f"{source}: [{name}] {k} = {values[k]!r}; expected one of {list(choices)}")
        if isinstance(getattr(defaults, "mixtures", None), dict) and "mixtures" in values:
            values["mixtures"] = {**defaults.mixtures, **values["mixtures"]}
        sec = cls(**values)
        check = getattr(sec, "validate", None)
        if callable(check):
            try:
                check()
            except ValueError as e:
                raise ConfigError(f"{source}: [{name}] {e}") from None
        setattr(cfg, name, sec)
    _validate(cfg, source)
    return cfg


def _validate(cfg: Config, source: str) -> None:
    def need(cond, msg):
        if not cond:
            raise ConfigError(f"{source}: {msg}")

    c = cfg.corpus
    need(c.min_utterances >= 1, "[corpus] min_utterances must be >= 1")
    need(c.min_duration >= 0, "[corpus] min_duration must be >= 0 (seconds)")
    need(0 <= c.warn_clipped <= c.max_clipped <= 1, "[corpus] need 0 <= warn_clipped <= max_clipped <= 1")
    need(0 <= c.min_valid_motion <= 1, "[corpus] min_valid_motion must be in [0, 1]")
    need(cfg.features.tolerance >= 0, "[features] tolerance must be >= 0 (seconds)")
    need(cfg.model.states >= 1, "[model] states must be >= 1")
    need(cfg.model.max_skip >= 0, "[model] max_skip must be >= 0")
    for key in ("mixtures", "recognition_mixtures"):
        for s, m in getattr(cfg.model, key).items():
            need(s in ("speech", "lf0", "lips"), f"[model] {key}: unknown stream {s!r} (speech, lf0, lips)")
            need(isinstance(m, int) and not isinstance(m, bool) and m >= 1, f"[model] {key}.{s} must be an integer >= 1")
    need(len(cfg.features.motion) >= 1, "[features] motion: name at least one motion feature")
    need(cfg.features.frame_shift > 0, "[features] frame_shift must be > 0")
    t = cfg.training
    for k in ("init_iterations", "embedded_iterations", "mixup_iterations", "tied_iterations"):
        need(getattr(t, k) >= 0, f"[training] {k} must be >= 0")
    need(0 < t.variance_floor < 1, "[training] variance_floor must be in (0, 1)")
    need(t.batch_frames >= 100, "[training] batch_frames must be >= 100")
    need(cfg.clustering.mdl_factor > 0, "[clustering] mdl_factor must be > 0")
    need(cfg.clustering.min_occupancy >= 0, "[clustering] min_occupancy must be >= 0")
    need(cfg.recognition.lm_scale >= 0, "[recognition] lm_scale must be >= 0")
    need(cfg.recognition.discount < 1, "[recognition] discount must be < 1 (negative: estimate it)")
    need(all(s in ("speech", "lf0") for s in cfg.recognition.streams) and cfg.recognition.streams,
         "[recognition] streams: a non-empty subset of ['speech', 'lf0']")
    need(cfg.generation.gv_iterations >= 0 and cfg.generation.em_iterations >= 0, "[generation] iterations must be >= 0")
    need(cfg.generation.max_chunk_seconds >= 1, "[generation] max_chunk_seconds must be >= 1")
    if cfg.units.inventory == "motion":
        need(cfg.units.motion_units >= 2, "[units] inventory = 'motion' needs motion_units >= 2")
        need(not cfg.units.labels, "[units] labels = 'pocketsphinx' gives phone labels: pick a phone-based inventory, not 'motion'")
    need(cfg.refine.iterations >= 0 and cfg.refine.learning_rate > 0, "[refine] iterations >= 0, learning_rate > 0")


def apply_overrides(data: dict, overrides, source: str = "--set") -> dict:
    """Apply ``"section.key=value"`` strings (value in TOML syntax; ``section.key.sub=value`` for tables)."""
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for item in overrides or ():
        path, eq, text = str(item).partition("=")
        keys = path.strip().split(".")
        if not eq or len(keys) < 2 or not all(keys):
            raise ConfigError(f"{source} {item!r}: expected SECTION.KEY=VALUE")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()  # a bare word: a string
        node = data.setdefault(keys[0], {})
        if not isinstance(node, dict):
            raise ConfigError(f"{source} {item!r}: [{keys[0]}] is not a table")
        for k in keys[1:-1]:
            node[k] = dict(node.get(k) or {})
            node = node[k]
        node[keys[-1]] = value
    return data


def load_config(path: Union[str, os.PathLike, None] = None, overrides=()) -> Config:
    """Read and validate a TOML config (``None``: the built-in defaults, i.e. ``configs/default.toml``'s).

    ``overrides``: ``"section.key=value"`` strings applied on top (see :func:`apply_overrides`).
    """
    if path is None:
        return config_from_dict(apply_overrides({}, overrides), "<defaults>")
    path = Path(path).resolve()
    return config_from_dict(apply_overrides(_read(path), overrides), str(path))


def model_config(meta: dict, source: str = "model.json") -> Config:
    """The typed :class:`Config` a model was trained with, rebuilt from its ``model.json`` (``meta["config"]``)
    and validated as a TOML config is; keys the model does not record (older versions) take their defaults,
    renamed keys are read under their new names."""
    data = meta.get("config") if isinstance(meta, dict) else None
    if data is None:
        data = {}
    return config_from_dict(data, f"{source} config")
