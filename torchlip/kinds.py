"""The model-kind registry: every kind of trained model is one :class:`ModelKind` entry.

Training (:func:`torchlip.train`, ``train.py``), the config loader (:func:`torchlip.config.load_config`), loading
(:meth:`torchlip.LipSynthesizer.load`) and the ensemble never branch on the kind: they look it up here. An entry
names four things::

    name          the value of ``[model] kind`` and of ``model.json``'s ``"kind"``
    section       the kind's own config section (``[neural]``, ``[joint]``, ``[ensemble]``), or ``None`` for a kind
                  that reads the shared sections only (the HMM system: ``[units]``, ``[training]``, ...)
    config        the dataclass of that section (a :class:`torchlip.config.Section`)
    train         ``train(cfg, out, *, resume=False, log=print, progress=True, splits=None) -> Path``: the
                  config's corpus → the model folder ``out`` (written atomically; checkpoints beside it until
                  then; ``splits``, a :class:`torchlip.corpus.Splits` the caller already screened)
    synthesizer   the :class:`~torchlip.synthesis.LipSynthesizer` subclass that reads (``_load``) and writes
                  (``save``) the kind's model folders

``frame_level`` marks the kinds that map the front end's speech streams to lips frame by frame with no
recognition (:class:`~torchlip.synthesis.FrameSynthesizer`): those can be ensemble members and have an
estimator-style ``fit`` on tensors (:func:`torchlip.fit`). ``distributed`` marks the kinds whose trainer
splits its work over ``torchrun`` processes.

Targets are ``"module:attribute"`` strings, imported when first used (so this module imports no kind), or the
objects themselves (a kind registered at run time, e.g. from a test)::

    register_kind(ModelKind("mine", train=my_train, synthesizer=MySynthesizer, section="mine", config=MyConfig,
                            frame_level=True))
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Union

__all__ = ["ModelKind", "UnknownKindError", "register_kind", "unregister_kind", "get_kind", "kind_names",
           "kinds", "kind_sections"]

Target = Union[str, Any]


class UnknownKindError(ValueError):
    """A kind name that no registered :class:`ModelKind` has."""


def _resolve(target: Target, what: str) -> Any:
    if not isinstance(target, str):
        return target
    mod, sep, attr = target.partition(":")
    if not sep:
        raise ValueError(f"{what}: expected 'module:attribute', got {target!r}")
    return getattr(importlib.import_module(mod), attr)


@dataclass(frozen=True)
class ModelKind:
    """One kind of trained model (see the module docstring)."""

    name: str
    train: Target  # None: a kind whose model folders are made by other means (it can be loaded, not trained)
    synthesizer: Target
    section: Optional[str] = None
    config: Target = None
    frame_level: bool = False
    distributed: bool = False
    description: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]*", self.name):
            raise ValueError(f"model kind name {self.name!r}: expected letters, digits, '_' and '-'")
        if (self.section is None) != (self.config is None):
            raise ValueError(f"model kind {self.name!r}: give both section and config, or neither")

    def trainer(self) -> Callable:
        """The training function ``train(cfg, out, *, resume, log, progress, splits) -> Path``."""
        if self.train is None:
            raise ValueError(f"model kind {self.name!r} cannot be trained here (it has no trainer)")
        return _resolve(self.train, f"kind {self.name!r} train")

    def synthesizer_class(self):
        """The :class:`~torchlip.synthesis.LipSynthesizer` subclass of this kind's model folders."""
        return _resolve(self.synthesizer, f"kind {self.name!r} synthesizer")

    def config_class(self):
        """The dataclass of the kind's own config section (``None`` when it has none)."""
        return None if self.config is None else _resolve(self.config, f"kind {self.name!r} config")


_REGISTRY: Dict[str, ModelKind] = {}


def register_kind(kind: ModelKind, *, replace: bool = False) -> ModelKind:
    """Add ``kind`` to the registry (``replace=True`` to redefine a name); returns it."""
    if not isinstance(kind, ModelKind):
        raise TypeError(f"register_kind: expected a ModelKind, got {type(kind).__name__}")
    if kind.name in _REGISTRY and not replace:
        raise ValueError(f"model kind {kind.name!r} is already registered")
    taken = {k.section: k.name for k in _REGISTRY.values() if k.section and k.name != kind.name}
    if kind.section in taken:
        raise ValueError(f"model kind {kind.name!r}: section [{kind.section}] belongs to kind {taken[kind.section]!r}")
    _REGISTRY[kind.name] = kind
    return kind


def unregister_kind(name: str) -> None:
    """Remove a kind registered at run time."""
    _REGISTRY.pop(name, None)


def get_kind(name: str) -> ModelKind:
    """The registered kind ``name``, or :class:`UnknownKindError` listing the known ones."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise UnknownKindError(f"unknown model kind {name!r}; known kinds are {kind_names()}") from None


def kind_names() -> List[str]:
    """The registered kinds' names, in registration order."""
    return list(_REGISTRY)


def kinds(*, frame_level: Optional[bool] = None) -> List[ModelKind]:
    """The registered kinds (only the frame-level ones, or only the others, when ``frame_level`` is given)."""
    return [k for k in _REGISTRY.values() if frame_level is None or k.frame_level == frame_level]


def kind_sections() -> Dict[str, ModelKind]:
    """``section name -> kind`` of the kinds that have their own config section."""
    return {k.section: k for k in _REGISTRY.values() if k.section}


register_kind(ModelKind(
    "hmm", train="torchlip.system.recipe:train_hmm", synthesizer="torchlip.system.synthesizer:HMMLipSynthesizer",
    distributed=True,
    description="the seed's context-dependent multi-stream HMMs: units recognised from speech, MLPG along them"))
register_kind(ModelKind(
    "neural", train="torchlip.nn.train:train_neural", synthesizer="torchlip.nn.synthesizer:NeuralLipSynthesizer",
    section="neural", config="torchlip.nn.config:NeuralConfig", frame_level=True,
    distributed=True,
    description="a recurrent or conformer network over the speech streams with an MLPG or regression head"))
register_kind(ModelKind(
    "joint", train="torchlip.joint.train:train_joint", synthesizer="torchlip.joint.synthesizer:JointLipSynthesizer",
    section="joint", config="torchlip.joint.config:JointConfig", frame_level=True,
    distributed=True,
    description="a joint-density GMM / ergodic trajectory HMM over [speech context; lips], MLPG of the conditionals"))
register_kind(ModelKind(
    "ensemble", train="torchlip.ensemble.train:train_ensemble",
    synthesizer="torchlip.ensemble.synthesizer:EnsembleLipSynthesizer", section="ensemble",
    config="torchlip.ensemble.config:EnsembleConfig", frame_level=True,
    distributed=True,
    description="frame-level models of several kinds and seeds, their trajectories fused"))
