"""The one entry point from speech to lip motion: :class:`LipSynthesizer` and its result, :class:`Synthesis`.

Every trained model lives in a *model directory*::

    MODEL_DIR/model.json          {"format": "torchlip.model", "version": 1, "kind": "hmm" | "neural" | "joint" | "ensemble", ...}
    MODEL_DIR/*.safetensors       plain tensors (never pickles)

(:mod:`torchlip.modeldir`). ``LipSynthesizer.load(MODEL_DIR)`` reads ``model.json``, refuses anything it did not
write, and hands the directory to the synthesizer of its ``kind`` (:mod:`torchlip.kinds`); ``synth.save(DIR)``
writes one. All kinds share one interface::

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

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Union

import torch
from torch import Tensor

from torchlip.corpus.labels import Segment
from torchlip.kinds import get_kind
from torchlip.modeldir import (MODEL_FORMAT, MODEL_VERSION, ModelFormatError, meta_field, read_model_json,
                               save_module_files)

__all__ = ["Synthesis", "LipSynthesizer", "FrameSynthesizer", "ModelFormatError", "MODEL_FORMAT", "MODEL_VERSION",
           "read_model_json", "save_module_files", "meta_field", "load_module_files"]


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
    ``lip_calibration``: the model speaker's ``{feature: {"closed", "rest", "open"}}`` (mm; ``model.json``'s, set
    by :meth:`LipSynthesizer.synth`), which :meth:`blendshapes` and :meth:`visemes` scale the trajectory by;
    ``unit_visemes``: ``{unit: OVR visemes}`` of a model whose units come from phones, for :meth:`visemes`.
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
    lip_calibration: Optional[dict] = None
    unit_visemes: Optional[dict] = None

    @property
    def feature_names(self) -> tuple:
        return self.lip_names

    def blendshapes(self, kind: str = "arkit", fps: Optional[float] = None):
        """``(values (T, K), names, fps)``: ARKit's 52 blendshape weights (``kind="arkit"``; ``"azure"``: Azure's
        55) of this trajectory at ``fps`` (default: ``frame_rate``); see :mod:`torchlip.animation.blendshapes`."""
        from torchlip.animation.visemes import synthesis_weights

        return synthesis_weights(self, kind, fps)

    def visemes(self, kind: str = "ovr", fps: Optional[float] = None):
        """``(values (T, K), names, fps)``: viseme weights (``"ovr"``: the 15 of OVR / OpenXR, ``"rpm"``: under
        Ready Player Me's morph names, ``"vrm"`` / ``"vrm0"``: VRM 1.0 / 0.x's five) from the trajectory and the
        recognised ARPAbet ``phones`` where there are any; see :mod:`torchlip.animation.visemes`."""
        from torchlip.animation.visemes import synthesis_weights

        return synthesis_weights(self, kind, fps)

    @property
    def n_frames(self) -> int:
        return int(self.trajectory.shape[0])


def load_module_files(model_dir: Union[str, os.PathLike], meta: dict, kind: str, build):
    """The ``(module, FeatureConfig)`` of a checked single-module model folder (what :func:`save_module_files` wrote).

    ``build(config, meta, feature_config) -> nn.Module`` makes the empty module from the kind's config section
    (``meta["config"][kind]``, rebuilt with its dataclass's ``from_dict``); its state dict is then read from
    ``model.safetensors`` strictly. Every failure is a :class:`ModelFormatError` naming the file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from torchlip.config import ConfigError
    from torchlip.features.frontend import FeatureConfig

    model_dir = Path(model_dir)
    js = model_dir / "model.json"
    cfg = meta_field(meta, "config", dict, js, kind)
    section = get_kind(kind).section or kind
    sec_d = meta_field(cfg, section, dict, js, kind)
    feats = meta_field(meta, "features", dict, js, kind)
    names = meta_field(meta, "lip_names", list, js, kind)
    meta_field(meta, "frame_rate", (int, float), js, kind)
    if not names or not all(isinstance(n, str) for n in names):
        raise ModelFormatError(f"{js}: 'lip_names' must be a non-empty list of names")
    try:
        sec = get_kind(kind).config_class().from_dict(sec_d, f"{js}: config.{section}")  # errors name the file
        fc = FeatureConfig.from_dict(feats)
    except ConfigError as e:
        raise ModelFormatError(str(e)) from None
    except (TypeError, ValueError) as e:
        raise ModelFormatError(f"{js}: {e}") from None
    wpath = model_dir / "model.safetensors"
    if not wpath.is_file():
        raise ModelFormatError(f"{model_dir}: {kind} model without model.safetensors")
    try:
        state = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError) as e:
        raise ModelFormatError(f"{wpath}: not a readable safetensors file ({e})") from None
    try:
        module = build(sec, meta, fc)
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFormatError(f"{js}: {e}") from None
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ModelFormatError(f"{wpath}: weights do not fit the model in model.json ({e})") from None
    return module, fc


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
    lip_calibration: Optional[dict] = None  # model.json's "lip_calibration"; set on every Synthesis of synth()
    unit_visemes: Optional[dict] = None  # {unit: OVR visemes} of a phone-based unit inventory; likewise
    # a model trained on several speakers (model.json corpus.speakers, torchlip.corpus.speakers.SpeakerNorm): the
    # input speech is normalised with `speaker`'s moments (None: the input audio's own, an unseen voice) and the
    # lips go to `lip_speaker`'s range (None: `speaker`'s, else the pooled one; "pooled": the pooled one)
    speakers = None
    speaker: Optional[str] = None
    lip_speaker: Optional[str] = None

    @classmethod
    def load(cls, model_dir: Union[str, os.PathLike], **kwargs) -> "LipSynthesizer":
        meta = read_model_json(model_dir)
        target = get_kind(meta["kind"]).synthesizer_class()
        if cls is not LipSynthesizer and not issubclass(target, cls):
            raise ModelFormatError(f"{model_dir}: a {meta['kind']!r} model, not a {cls.__name__}")
        speaker, lip_speaker = kwargs.pop("speaker", None), kwargs.pop("lip_speaker", None)
        synth = target._load(Path(model_dir), meta, **kwargs)
        if (meta.get("corpus") or {}).get("speakers") is not None:
            from torchlip.corpus.speakers import SpeakerNorm

            try:
                synth.speakers = SpeakerNorm.from_dict(meta["corpus"]["speakers"], f"{model_dir}/model.json corpus.speakers")
            except ValueError as e:
                raise ModelFormatError(str(e)) from None
        if speaker is not None or lip_speaker is not None:
            synth.set_speaker(speaker, lip_speaker)
        if synth.lip_calibration is None and isinstance(meta.get("lip_calibration"), dict):
            synth.lip_calibration = meta["lip_calibration"]
        inventory = ((meta.get("config") or {}).get("units") or {}).get("inventory")
        if synth.unit_visemes is None and inventory not in (None, "motion") and meta.get("phone_set"):
            from torchlip.animation.visemes import inventory_visemes

            try:
                synth.unit_visemes = inventory_visemes(inventory, meta["phone_set"], meta.get("silence") or "sil")
            except (KeyError, ValueError):  # an inventory or phone set this version does not know: no unit visemes
                synth.unit_visemes = None
        return synth

    def set_speaker(self, speaker: Optional[str] = None, lip_speaker: Optional[str] = None) -> None:
        """Whose voice the input is (a speaker the model was trained on, or ``None``: normalised from the input
        audio itself) and whose lip range the output takes (``None``: the speaker's, or the pooled range for
        an unseen voice; ``"pooled"``; a speaker's name). Only for models trained with per-speaker
        normalisation; an unknown name is a :class:`ValueError` listing the known ones."""
        if self.speakers is None:
            raise ValueError(f"speaker {speaker!r}: this model was not trained with per-speaker normalisation")
        self.speakers.stats(speaker)
        if lip_speaker not in (None, "pooled"):
            self.speakers.stats(lip_speaker, "lip_speaker")
        self.speaker, self.lip_speaker = speaker, lip_speaker

    @classmethod
    def _load(cls, model_dir: Path, meta: dict, **kwargs) -> "LipSynthesizer":  # pragma: no cover - abstract
        raise NotImplementedError

    def save(self, model_dir: Union[str, os.PathLike]) -> Path:  # pragma: no cover - abstract
        """Write this model as the model folder ``model_dir`` (what :meth:`load` reads back)."""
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
        for r in out:
            if r.lip_calibration is None:
                r.lip_calibration = self.lip_calibration
            if r.unit_visemes is None:
                r.unit_visemes = self.unit_visemes
        return out[0] if single else out

    def synth_file(self, path: Union[str, os.PathLike], text: Optional[str] = None) -> Synthesis:
        """Read ``path`` (any format soundfile reads) and :meth:`synth` it (with its transcript ``text``, if given)."""
        from torchlip.features.audio import load_audio

        audio = load_audio(path)
        return self.synth(audio.waveform, audio.sample_rate, text=text)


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

    def save(self, model_dir: Union[str, os.PathLike]) -> Path:
        """Write the model folder of a single-module kind: ``model.safetensors`` (``self.model``'s state dict) and
        ``model.json`` (``self.meta``), atomically (:func:`save_module_files`)."""
        save_module_files(model_dir, self.model, self.meta, self.kind)
        return Path(model_dir)

    def _synth_batch(self, waveforms: List[Tensor], sample_rate: int) -> List[Synthesis]:
        from torchlip.corpus.cache import waveform_features
        from torchlip.runtime import torch_threads

        with torch_threads(self.threads):
            streams = [waveform_features(w, sample_rate, self.feature_config) for w in waveforms]
            if self.speakers is not None:  # several speakers: normalise the voice, the lips back to a speaker's range
                from torchlip.corpus.speakers import synth_speaker_normalized

                return synth_speaker_normalized(self, streams, self._synth_streams)
            return self._synth_streams(streams)

    def _synth_streams(self, streams: List) -> List[Synthesis]:
        """:meth:`_synth_batch` of the front end's streams (one :class:`~torchlip.corpus.SpeechStreams` each)."""
        from torchlip.functional.chunks import speech_chunks, stitch_chunks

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
