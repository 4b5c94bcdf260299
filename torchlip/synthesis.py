"""The one entry point from speech to lip motion: :class:`LipSynthesizer` and its result, :class:`Synthesis`.

Every trained model lives in a *model directory*::

    MODEL_DIR/model.json          {"format": "torchlip.model", "version": 1, "kind": "hmm" | "neural" | "joint" | "ensemble", ...}
    MODEL_DIR/*.safetensors       plain tensors (never pickles)

``LipSynthesizer.load(MODEL_DIR)`` reads ``model.json``, refuses anything it did not write, and hands the
directory to the class registered for its ``kind``. All kinds share one interface::

    synth = LipSynthesizer.load("models/default")
    out = synth.synth(waveform, sample_rate)              # waveform (samples,) or (channels, samples)
    outs = synth.synth([w1, w2], sample_rate)             # a batch: a list of results
    out.trajectory                                        # (T, D) static lip features at out.frame_rate
    out.units                                             # recognised units with times (Segment list)
    synth = LipSynthesizer.load("models/default", recognizer="pocketsphinx")   # another recogniser
    out = synth.synth(waveform, sample_rate, text="the birch canoe")           # a transcript to align
    out.phones                                            # the recogniser's phones, where it gives phones

No file I/O is needed; :meth:`LipSynthesizer.synth_file` is the convenience that reads audio.
"""

from __future__ import annotations

import importlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Union

import torch
from torch import Tensor

from torchlip.corpus.labels import Segment

__all__ = ["Synthesis", "LipSynthesizer", "FrameSynthesizer", "ModelFormatError", "MODEL_FORMAT", "MODEL_VERSION", "read_model_json", "save_module_files", "meta_field",
           "register_kind"]

MODEL_FORMAT = "torchlip.model"
MODEL_VERSION = 1

_KINDS = {
    "hmm": "torchlip.system.synthesizer:HMMLipSynthesizer",
    "neural": "torchlip.nn.synthesizer:NeuralLipSynthesizer",
    "joint": "torchlip.joint.synthesizer:JointLipSynthesizer",
    "ensemble": "torchlip.ensemble.synthesizer:EnsembleLipSynthesizer",
}


class ModelFormatError(ValueError):
    """A model directory that torchlip did not write (or a newer, unknown version)."""


def register_kind(kind: str, target: str) -> None:
    """Register ``"module:Class"`` as the loader of model directories of ``kind``."""
    _KINDS[kind] = target


@dataclass
class Synthesis:
    """The lip motion generated for one utterance.

    ``trajectory (T, D)``: static lip features (named ``lip_names``, in the training data's units: mm for
    EMA and VocalTractLab corpora) at ``frame_rate`` frames/s; frame ``t`` is centred at ``t / frame_rate`` s.
    ``units``: the recognised unit sequence with start/end times in seconds (empty for models without units).
    ``states (T,)``: the state alignment used for generation (HMM models), else ``None``.
    ``variance (T, D)``: per-frame variance of the generated trajectory where the model provides it.
    ``phones``: the recogniser's phones with times, of phone set ``phone_set`` (``"arpabet"`` for pocketsphinx),
    when its labels are phones rather than the model's units (empty and ``None`` otherwise); ``recognizer``:
    the name of the recogniser that gave the units (``"hmm"``, ``"pocketsphinx"``; empty for models without).
    """

    trajectory: Tensor
    lip_names: tuple
    frame_rate: float
    units: List[Segment] = field(default_factory=list)
    states: Optional[Tensor] = None
    variance: Optional[Tensor] = None
    log_likelihood: Optional[float] = None
    phones: List[Segment] = field(default_factory=list)
    phone_set: Optional[str] = None
    recognizer: str = ""

    @property
    def feature_names(self) -> tuple:
        return self.lip_names

    @property
    def n_frames(self) -> int:
        return int(self.trajectory.shape[0])


def save_module_files(model_dir: Union[str, os.PathLike], module, meta: dict, kind: str) -> None:
    """Write a single-module model directory atomically: ``model.safetensors`` (``module``'s state dict, plain
    tensors) and ``model.json`` (``meta``); the format of the ``neural`` and ``joint`` kinds."""
    import json

    from safetensors.torch import save_file

    from torchlip.io import atomic_path, atomic_write_text

    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().clone() for k, v in module.state_dict().items()}
    with atomic_path(model_dir / "model.safetensors") as tmp:
        save_file(tensors, str(tmp), metadata={"format": MODEL_FORMAT, "kind": kind})
    atomic_write_text(model_dir / "model.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")


def meta_field(meta: dict, key: str, typ, path, kind: str):
    """``meta[key]``, or :class:`ModelFormatError` naming ``path`` when it is missing or not of ``typ``."""
    if key not in meta:
        raise ModelFormatError(f"{path}: {kind} model without {key!r}")
    if not isinstance(meta[key], typ):
        raise ModelFormatError(f"{path}: {key!r} has the wrong type ({type(meta[key]).__name__})")
    return meta[key]


def read_model_json(model_dir: Union[str, os.PathLike]) -> dict:
    """``model.json`` of a model directory, checked: a torchlip model of a version this code reads."""
    model_dir = Path(model_dir)
    path = model_dir / "model.json"
    if not model_dir.is_dir():
        raise FileNotFoundError(f"{model_dir}: no such model directory")
    if not path.is_file():
        raise ModelFormatError(f"{model_dir}: not a torchlip model directory (no model.json)")
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelFormatError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT:
        raise ModelFormatError(f"{path}: not a torchlip model (format is {meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("version") != MODEL_VERSION:
        raise ModelFormatError(f"{path}: model version {meta.get('version')!r}; this torchlip reads version {MODEL_VERSION}")
    if meta.get("kind") not in _KINDS:
        raise ModelFormatError(f"{path}: unknown model kind {meta.get('kind')!r}; known kinds {sorted(_KINDS)}")
    return meta


def _as_waveform(w, i: int) -> Tensor:
    w = torch.as_tensor(w)
    if not w.dtype.is_floating_point:
        raise ValueError(f"waveform[{i}]: expected floating-point samples, got {w.dtype}")
    if w.dim() == 2:
        w = w.mean(0)
    if w.dim() != 1:
        raise ValueError(f"waveform[{i}]: expected shape (samples,) or (channels, samples), got {tuple(w.shape)}")
    if not bool(torch.isfinite(w).all()):
        raise ValueError(f"waveform[{i}]: contains NaN or inf")
    return w.float()


class LipSynthesizer:
    """Base class of trained speech → lip-motion models (see the module docstring).

    Subclasses implement :meth:`_load` (from a checked model directory) and :meth:`_synth_batch` (a list of
    mono float waveforms at one sample rate → a list of :class:`Synthesis`); those with ``accepts_text``
    take ``texts=`` (one transcript or ``None`` per waveform) too. ``load(dir, recognizer=...)`` picks the
    recogniser of kinds that recognise units (:mod:`torchlip.recognition`).
    """

    kind: str = ""
    lip_names: tuple = ()
    frame_rate: float = 100.0
    accepts_text: bool = False

    @classmethod
    def load(cls, model_dir: Union[str, os.PathLike], **kwargs) -> "LipSynthesizer":
        meta = read_model_json(model_dir)
        mod, _, name = _KINDS[meta["kind"]].partition(":")
        target = getattr(importlib.import_module(mod), name)
        if cls is not LipSynthesizer and not issubclass(target, cls):
            raise ModelFormatError(f"{model_dir}: a {meta['kind']!r} model, not a {cls.__name__}")
        return target._load(Path(model_dir), meta, **kwargs)

    @classmethod
    def _load(cls, model_dir: Path, meta: dict, **kwargs) -> "LipSynthesizer":  # pragma: no cover - abstract
        raise NotImplementedError

    def _synth_batch(self, waveforms: List[Tensor], sample_rate: int) -> List[Synthesis]:  # pragma: no cover
        raise NotImplementedError

    @torch.no_grad()
    def synth(self, waveform: Union[Tensor, Sequence[Tensor]], sample_rate: int,
              text: Union[None, str, Sequence[Optional[str]]] = None) -> Union[Synthesis, List[Synthesis]]:
        """Lip motion for one waveform (→ :class:`Synthesis`) or a list of them (→ a list).

        ``text``: the transcript (one string, or one per waveform of a list) for models whose recogniser aligns
        one (``LipSynthesizer.load(dir, recognizer="pocketsphinx")``)."""
        single = isinstance(waveform, Tensor) or (hasattr(waveform, "shape") and not isinstance(waveform, (list, tuple)))
        items = [waveform] if single else list(waveform)
        if not items:
            raise ValueError("waveform: empty list")
        if not isinstance(sample_rate, int) or sample_rate <= 0:
            raise ValueError(f"sample_rate: expected a positive integer, got {sample_rate!r}")
        waves = [_as_waveform(w, i) for i, w in enumerate(items)]
        if text is None:
            out = self._synth_batch(waves, sample_rate)
        else:
            texts = [text] if isinstance(text, str) else list(text)
            if len(texts) != len(waves) or not all(t is None or isinstance(t, str) for t in texts):
                raise ValueError(f"text: expected one string (or None) per waveform, got {len(texts)} for {len(waves)}")
            if not self.accepts_text:
                raise ValueError(f"text: a {self.kind!r} model does not use a transcript")
            out = self._synth_batch(waves, sample_rate, texts=texts)
        return out[0] if single else out

    def synth_file(self, path: Union[str, os.PathLike], text: Optional[str] = None) -> Synthesis:
        """Read ``path`` (any format soundfile reads) and :meth:`synth` it (with its transcript ``text``, if given)."""
        from torchlip.features.audio import load_audio

        audio = load_audio(path)
        return self.synth(audio.waveform, audio.sample_rate, text=text)

    # the operation's former names: synth (tensors) and synth_file (a file) are the two
    def __call__(self, *args, **kwargs):
        _renamed("LipSynthesizer(...)", "synth")
        return self.synth(*args, **kwargs)

    def synthesize_file(self, *args, **kwargs) -> Synthesis:
        _renamed("synthesize_file", "synth_file")
        return self.synth_file(*args, **kwargs)

    def synthesize(self, *args, **kwargs) -> Synthesis:
        _renamed("synthesize", "synth_file")
        return self.synth_file(*args, **kwargs)


class FrameSynthesizer(LipSynthesizer):
    """A :class:`LipSynthesizer` whose model maps the front end's speech streams straight to lips (the neural,
    joint and ensemble kinds): ``synth`` runs the shared front end (:func:`torchlip.corpus.waveform_features`) on
    each waveform with ``self.threads`` torch threads, cuts it into speech chunks
    (:func:`torchlip.functional.chunks.speech_chunks`: the voiced speech with ``speech_margin`` seconds on each
    side, split at pauses longer than ``max_pause`` seconds), runs ``self.synth_features(speech, lf0, voiced)``
    on the chunks as one batch and stitches their trajectories (:func:`~torchlip.functional.chunks.stitch_chunks`;
    the mouth held or interpolated outside them). Inputs shaped like the training utterances are one chunk,
    the whole input; set ``speech_margin = None`` to synthesise every input whole."""

    threads: int = 0
    speech_margin: Optional[float] = 1.0  # seconds of the input kept before the first and after the last voiced frame
    max_pause: float = 2.0  # seconds: longer pauses between voiced frames split the input into chunks

    def synth_features(self, speech: List[Tensor], lf0: List[Tensor], voiced: List[Tensor]) -> List[Synthesis]:
        raise NotImplementedError

    def _synth_batch(self, waveforms: List[Tensor], sample_rate: int) -> List[Synthesis]:
        from torchlip.corpus.cache import waveform_features
        from torchlip.functional.chunks import speech_chunks, stitch_chunks
        from torchlip.nn.model import torch_threads

        with torch_threads(self.threads):
            streams = [waveform_features(w, sample_rate, self.feature_config) for w in waveforms]
            if self.speech_margin is None:
                return self.synth_features([s.speech for s in streams], [s.lf0 for s in streams],
                                           [s.lf0_voiced for s in streams])
            rate = float(self.frame_rate)
            margin, pause = round(self.speech_margin * rate), round(self.max_pause * rate)
            chunks = [speech_chunks(s.lf0_voiced[:, 0], margin, pause) for s in streams]
            pieces = [(s, a, b) for s, cs in zip(streams, chunks) for a, b in cs]
            outs = iter(self.synth_features([s.speech[a:b] for s, a, b in pieces], [s.lf0[a:b] for s, a, b in pieces],
                                            [s.lf0_voiced[a:b] for s, a, b in pieces]))
            res = []
            for s, cs in zip(streams, chunks):
                parts = [next(outs) for _ in cs]
                T = s.speech.shape[0]
                if len(cs) == 1 and cs[0] == (0, T):
                    res.append(parts[0])
                    continue
                variance = None
                if all(p.variance is not None for p in parts):
                    variance = stitch_chunks([p.variance for p in parts], cs, T)
                res.append(Synthesis(trajectory=stitch_chunks([p.trajectory for p in parts], cs, T),
                                     lip_names=parts[0].lip_names, frame_rate=parts[0].frame_rate, variance=variance))
            return res


def _renamed(old: str, new: str) -> None:
    import warnings

    warnings.warn(f"LipSynthesizer.{old} is LipSynthesizer.{new}", DeprecationWarning, stacklevel=3)
