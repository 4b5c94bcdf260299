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

The last three are the model kinds' own sections: a kind registered in :mod:`torchlip.kinds` brings its section,
read only for that kind (and an ensemble's member kinds) unless the file has it. Every section is a
:class:`Section` dataclass and is read by the one :meth:`Section.from_dict`. Each kind keeps its own generation
(``global_variance``, ``gv_weight``, ``gv_iterations``), ``seed`` and ``threads`` keys instead of sharing
``[generation]``: an ensemble trains members of several kinds from one file, and they need different values
(the joint members generate with global variance, the BiLSTM members without; each member's seed is its kind's
``seed`` plus its index).

A config is a *recipe*: a TOML file, or the name of one shipped inside the package (``"default"``,
``"stem-e2va"``, ...: :func:`recipe_names`, :func:`recipe_path`). ``load_config(None)`` is the ``default`` recipe,
and the dataclass defaults equal its values except ``[corpus] test_glob`` (the demo corpus's held-out split).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Dict, List, Optional, Union

from torchlip.features.frontend import FeatureConfig
from torchlip.kinds import get_kind, kind_names, kind_sections

__all__ = ["ConfigError", "Config", "Section", "load_config", "config_from_dict", "model_config", "apply_overrides",
           "sections", "recipe_names", "recipe_path"]


class ConfigError(ValueError):
    """A config that cannot be used: unknown keys, wrong types, values out of range (named in the message)."""


def _check_type(where: str, default: Any, value: Any) -> Any:
    """``value`` checked against the type of the field's ``default`` (ints accepted for floats, a string for a
    one-element list); :class:`ConfigError` naming ``where`` otherwise."""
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


class Section:
    """Base of every config section (a dataclass): one reader for all of them.

    ``CHOICES``: ``key -> allowed values``; ``MERGED``: table keys whose given entries are merged into the default
    table (``[model] mixtures = { lips = 2 }`` keeps the other streams' counts); :meth:`validate` checks values.
    """

    CHOICES: ClassVar[Dict[str, tuple]] = {}
    MERGED: ClassVar[tuple] = ()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the key of a value out of range (the section's own rules)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = ""):
        """The section of a TOML-shaped table ``d``, checked: unknown keys, types (against the defaults), choices and
        :meth:`validate`; every error is a :class:`ConfigError` naming ``source`` and the key."""
        where = source or cls.__name__
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: expected a table, got {type(d).__name__}")
        defaults = cls()
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(d) - names)
        if bad:
            raise ConfigError(f"{where}: unknown key(s) {bad}; known keys are {sorted(names)}")
        values = {}
        for k, v in d.items():
            values[k] = _check_type(f"{where} {k}", getattr(defaults, k), v)
            choices = cls.CHOICES.get(k)
            if choices is not None and values[k] not in choices:
                raise ConfigError(f"{where} {k} = {values[k]!r}; expected one of {list(choices)}")
            if k in cls.MERGED:
                values[k] = {**getattr(defaults, k), **values[k]}
        sec = cls(**values)
        try:
            sec.validate()
        except ValueError as e:
            raise ConfigError(f"{where} {e}") from None
        return sec


@dataclass
class CorpusSection(Section):
    CHOICES: ClassVar[Dict[str, tuple]] = {"on_error": ("exclude", "fail"), "speaker_norm": ("auto", "speaker", "none")}

    root: str = "demo"
    roots: list = field(default_factory=list)  # several corpus folders pooled (train.py --data A --data B); root unread
    layout: str = ""
    # per-speaker normalisation of the speech and lip features (torchlip.corpus.speakers): "speaker", "none", or
    # "auto" (per speaker when the training split holds more than one speaker)
    speaker_norm: str = "auto"
    test_glob: list = field(default_factory=list)
    max_utterances: int = 0  # 0: all (per folder of roots)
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
    cls = dataclasses.make_dataclass("FeaturesSection", shared + own, bases=(Section,),
                                     namespace={"feature_config": _feature_config})
    cls.__module__ = __name__
    return cls


FeaturesSection = _features_section()


@dataclass
class UnitsSection(Section):
    CHOICES: ClassVar[Dict[str, tuple]] = {"inventory": ("2vis", "sVis", "pbVis", "eVis", "phone", "motion"),
                                           "context": ("triphone", "none"), "labels": ("", "pocketsphinx")}
    inventory: str = "eVis"
    phone_set: str = ""  # empty: the corpus's own (corpus.json phone_set), else arpabet
    silence: str = "sil"  # silence phones become this unit ("" keeps the inventory's own mapping)
    context: str = "triphone"  # triphone | none
    motion_units: int = 0  # K for inventory = "motion"
    labels: str = ""  # "": the corpus's own; "pocketsphinx": phones recognised by pocketsphinx where it has none


@dataclass
class ModelSection(Section):
    MERGED: ClassVar[tuple] = ("mixtures",)
    kind: str = "hmm"  # a registered kind (torchlip.kinds)
    states: int = 5
    max_skip: int = 1
    mixtures: dict = field(default_factory=lambda: {"speech": 2, "lf0": 1, "lips": 1})
    recognition_mixtures: dict = field(default_factory=lambda: {"speech": 4, "lf0": 1})

    def validate(self) -> None:
        if self.kind not in kind_names():
            raise ValueError(f"kind = {self.kind!r}; expected one of {kind_names()}")


@dataclass
class TrainingSection(Section):
    init_iterations: int = 3
    embedded_iterations: int = 4
    mixup_iterations: int = 2
    tied_iterations: int = 3
    variance_floor: float = 0.01
    batch_frames: int = 12000
    seed: int = 0
    lip_stream_weight: float = 1.0


@dataclass
class ClusteringSection(Section):
    CHOICES: ClassVar[Dict[str, tuple]] = {"criterion": ("mdl", "threshold")}
    criterion: str = "mdl"  # mdl | threshold
    mdl_factor: float = 1.0
    threshold: float = 0.0
    min_occupancy: float = 10.0


@dataclass
class RecognitionSection(Section):
    CHOICES: ClassVar[Dict[str, tuple]] = {"engine": ("hmm", "pocketsphinx", "auto"),
                                           "realign": ("transcript", "always", "never")}
    engine: str = "auto"  # hmm | pocketsphinx | auto (see torchlip.recognition)
    # an external recogniser's units: realigned by the model's speech streams only when a transcript gave them
    # ("transcript"), always, or never (its spans kept, each unit's states spread evenly)
    realign: str = "transcript"
    fit_margin: float = 15.0  # auto: the own recogniser where speech is within this (nats/frame) of the training fit
    discount: float = -1.0  # < 0: estimated (n1 / (n1 + 2 n2))
    lm_scale: float = 5.0
    insertion_penalty: float = 0.0
    streams: list = field(default_factory=lambda: ["speech", "lf0"])


@dataclass
class GenerationSection(Section):
    CHOICES: ClassVar[Dict[str, tuple]] = {"mixture": ("em", "best")}
    mixture: str = "em"  # em | best
    em_iterations: int = 5
    global_variance: bool = True
    gv_weight: float = 1.0
    gv_iterations: int = 20
    max_chunk_seconds: float = 30.0


@dataclass
class RefineSection(Section):
    CHOICES: ClassVar[Dict[str, tuple]] = {"method": ("none", "mge", "trajectory")}
    method: str = "none"  # none | mge | trajectory
    iterations: int = 50
    learning_rate: float = 0.01
    variances: bool = True


CORE_SECTIONS = {
    "corpus": CorpusSection,
    "features": FeaturesSection,
    "units": UnitsSection,
    "model": ModelSection,
    "training": TrainingSection,
    "clustering": ClusteringSection,
    "recognition": RecognitionSection,
    "generation": GenerationSection,
    "refine": RefineSection,
}


def sections() -> Dict[str, type]:
    """``name -> Section class`` of every section a config may have: the core ones, then each registered kind's."""
    return {**CORE_SECTIONS, **{name: k.config_class() for name, k in kind_sections().items()}}


@dataclass
class Config:
    """A validated configuration; ``cfg.corpus.root``, ``cfg.model.states``, ... (see the module docstring).

    The kinds' own sections live in ``kinds`` (``section name -> Section``; only those the config has) and read
    as attributes: ``cfg.neural`` (a :class:`~torchlip.nn.config.NeuralConfig`), ``cfg.joint``
    (:class:`~torchlip.joint.config.JointConfig`), ``cfg.ensemble`` (:class:`~torchlip.ensemble.config.EnsembleConfig`)
    are ``cfg.kinds.get(name)``, ``None`` when absent; assigning ``None`` drops one, assigning another type is an error.
    """

    corpus: CorpusSection = field(default_factory=CorpusSection)
    features: FeaturesSection = field(default_factory=FeaturesSection)
    units: UnitsSection = field(default_factory=UnitsSection)
    model: ModelSection = field(default_factory=ModelSection)
    training: TrainingSection = field(default_factory=TrainingSection)
    clustering: ClusteringSection = field(default_factory=ClusteringSection)
    recognition: RecognitionSection = field(default_factory=RecognitionSection)
    generation: GenerationSection = field(default_factory=GenerationSection)
    refine: RefineSection = field(default_factory=RefineSection)
    kinds: Dict[str, Section] = field(default_factory=dict)
    source: str = ""

    def __getattr__(self, name: str):  # only for names that are not fields: the kinds' sections
        if not name.startswith("__") and name in kind_sections():
            return self.__dict__.get("kinds", {}).get(name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __setattr__(self, name: str, value) -> None:
        if name in kind_sections() and name not in CORE_SECTIONS:
            expected = kind_sections()[name].config_class()
            if value is None:
                self.kinds.pop(name, None)
            elif not isinstance(value, expected):
                raise TypeError(f"Config.{name}: expected a {expected.__name__}, got {type(value).__name__}")
            else:
                self.kinds[name] = value
            return
        object.__setattr__(self, name, value)

    def section(self, name: str) -> Optional[Section]:
        """The section ``name`` (a core one, or a kind's; ``None`` for a kind section the config does not have)."""
        return self.kinds.get(name) if name not in CORE_SECTIONS else getattr(self, name)

    def kind_section(self, kind: Optional[str] = None) -> Optional[Section]:
        """The own section of ``kind`` (default: ``[model] kind``), or its defaults when the config has none;
        ``None`` for a kind without a section."""
        k = get_kind(kind or self.model.kind)
        if k.section is None:
            return None
        sec = self.kinds.get(k.section)
        return sec if sec is not None else k.config_class()()

    def to_dict(self) -> dict:
        out = {name: getattr(self, name).to_dict() for name in CORE_SECTIONS}
        for name in sections():
            if name in self.kinds:
                out[name] = self.kinds[name].to_dict()
        return out


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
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


def _own_sections(data: dict) -> set:
    """The kind sections a config dict uses: its kind's, and an ensemble's member kinds'."""
    kind = (data.get("model") or {}).get("kind", ModelSection.kind)
    own = set()
    try:
        k = get_kind(kind)
    except ValueError:
        return own
    if k.section:
        own.add(k.section)
    members = (data.get(k.section) or {}).get("members") if k.section else None
    if isinstance(members, list):
        for m in members:
            try:
                mk = get_kind(m) if isinstance(m, str) else None
            except ValueError:
                continue  # the section's own validation names it
            if mk is not None and mk.section:
                own.add(mk.section)
    elif k.section:
        default_members = getattr(k.config_class()(), "members", None)
        for m in default_members or ():
            own.add(get_kind(m).section)
    return own


def config_from_dict(data: dict, source: str = "<dict>") -> Config:
    """Validate a plain dict (TOML-shaped) into a :class:`Config`; errors name ``source`` and the key."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a table of sections")
    known = sections()
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) {unknown}; known sections are {sorted(known)}")
    cfg = Config(source=source)
    own = _own_sections(data)
    for name, cls in known.items():
        raw = data.get(name)
        if raw is None and name not in CORE_SECTIONS and name not in own:
            continue  # a model kind's own section exists only for that kind (or where the file has one)
        if raw is not None and not isinstance(raw, dict):
            raise ConfigError(f"{source}: [{name}] must be a table")
        sec = cls.from_dict({} if raw is None else raw, f"{source}: [{name}]")
        if name in CORE_SECTIONS:
            setattr(cfg, name, sec)
        else:
            cfg.kinds[name] = sec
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


def recipe_names() -> List[str]:
    """The recipes shipped inside the package (``torchlip/recipes/*.toml``), by name."""
    from importlib import resources

    return sorted(p.name[:-5] for p in resources.files("torchlip.recipes").iterdir() if p.name.endswith(".toml"))


def recipe_path(name: str) -> Path:
    """The file of the shipped recipe ``name`` (``"default"``, ``"stem-e2va"``, ...); :class:`ConfigError` listing
    the recipes when there is none of that name."""
    from importlib import resources

    if name.endswith(".toml"):
        name = name[:-5]
    path = Path(str(resources.files("torchlip.recipes") / f"{name}.toml"))
    if not name or "/" in name or "\\" in name or not path.is_file():
        raise ConfigError(f"{name!r}: no such config file or recipe; the recipes are {recipe_names()}")
    return path


def _config_path(config: Union[str, os.PathLike]) -> Path:
    """A config argument as a file: an existing path, else (a bare name) the shipped recipe of that name."""
    path = Path(config)
    if path.is_file():
        return path.resolve()
    if len(path.parts) == 1:
        return recipe_path(path.name)
    raise ConfigError(f"{path}: config file not found (a shipped recipe is named without a folder, e.g. "
                      f"'stem-e2va'; the recipes are {recipe_names()})")


def load_config(path: Union[str, os.PathLike, None] = None, overrides=()) -> Config:
    """Read and validate a config: a TOML file, or the name of a shipped recipe (``"default"``, ``"stem-e2va"``:
    :func:`recipe_names`); ``None`` is the ``default`` recipe.

    ``overrides``: ``"section.key=value"`` strings applied on top (see :func:`apply_overrides`); an error in one
    names the override, not the file.
    """
    path = _config_path("default" if path is None else path)
    data = _read(path)
    if overrides:
        source = f"{path} with --set {' '.join(str(o) for o in overrides)}"
        data = apply_overrides(data, overrides)
        _check_overrides(data, overrides)
    else:
        source = str(path)
    return config_from_dict(data, source)


def _check_overrides(data: dict, overrides) -> None:
    """An override that names an unknown section or key is an error naming the override (not the file)."""
    known = sections()
    for item in overrides:
        keys = str(item).partition("=")[0].strip().split(".")
        if keys[0] not in known:
            raise ConfigError(f"--set {item!r}: unknown section [{keys[0]}]; known sections are {sorted(known)}")
        names = {f.name for f in dataclasses.fields(known[keys[0]])}
        if keys[1] not in names:
            raise ConfigError(f"--set {item!r}: unknown key {keys[1]!r} in [{keys[0]}]; known keys are {sorted(names)}")


def model_config(meta: dict, source: str = "model.json") -> Config:
    """The typed :class:`Config` a model was trained with, rebuilt from its ``model.json`` (``meta["config"]``)
    and validated as a TOML config is; keys the model does not record take their defaults."""
    data = meta.get("config") if isinstance(meta, dict) else None
    if data is None:
        data = {}
    return config_from_dict(data, f"{source} config")
