"""The speech front end of every model: one configuration, one function from a waveform to the speech streams.

:class:`FeatureConfig` is everything the features depend on besides the recordings (it is part of the
feature cache's key and of every model's ``model.json``); :func:`waveform_features` is the speech side of
the front end, which training (:func:`torchlip.corpus.extract_features`) and synthesis both call, so a model
always sees the features it was trained on::

    speech  (T, K (n_ceps + 1))   n_ceps mel-cepstra + log energy, then each window (Δ, Δ²): K = 3 → 39
    lf0     (T, K)                 log F0 with its Δ, Δ² (0 where the window touches an unvoiced frame)
    voiced  (T, K) bool            the MSD space of each of those columns

Frame ``t`` is centred at ``t · frame_shift`` seconds (``T = 1 + samples // hop`` at ``model_rate``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from torchlip.features.audio import MODEL_SAMPLE_RATE, resample
from torchlip.features.f0 import f0_msd_streams, track_pitch
from torchlip.features.speech import mel_cepstrum
from torchlip.windows import DELTA_WINDOWS, apply_windows

__all__ = ["FeatureConfig", "SpeechStreams", "waveform_features", "FrontEnd"]

"""Old names of :class:`FeatureConfig` fields (read from old ``model.json`` files and configs)."""


@dataclass(frozen=True)
class FeatureConfig:
    """Everything the features depend on besides the files (part of the cache key).

    ``f0_min``/``f0_max`` are the pitch tracker's search range (Hz); ``n_mels`` mel filters span 0 to the
    Nyquist frequency of ``model_rate``. ``tolerance`` (s) is the audio/motion length difference that is
    cropped or padded without a word (beyond it, :mod:`torchlip.corpus.screen` reports the masking).
    """

    model_rate: int = MODEL_SAMPLE_RATE
    frame_shift: float = 0.01
    frame_length: float = 0.025
    n_ceps: int = 12
    n_mels: int = 26
    preemphasis: float = 0.97
    lifter: float = 22.0
    f0_min: float = 60.0
    f0_max: float = 600.0
    max_gap: float = 0.1
    tolerance: float = 0.1
    windows: tuple = tuple((w.left, w.right, tuple(w.coefficients)) for w in DELTA_WINDOWS)
    pitch: dict = field(default_factory=dict)  # extra keyword arguments for track_pitch
    markers: tuple = ()  # raw marker coordinates appended to the motion features ("*": every marker)

    @property
    def speech_dim(self) -> int:
        """Columns of the ``speech`` stream: ``K (n_ceps + 1)`` (39 for the defaults)."""
        return len(self.windows) * (self.n_ceps + 1)

    @property
    def energy_column(self) -> int:
        """The column of the static log energy in ``speech`` (after the ``n_ceps`` cepstra)."""
        return self.n_ceps

    @property
    def lf0_dim(self) -> int:
        """Columns of ``lf0`` (and of its voicing flags): one per window."""
        return len(self.windows)

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureConfig":
        """The inverse of ``json.loads(config.to_json())``: lists back to tuples, keys of other sections ignored."""
        names = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in dict(d).items() if k in names}
        if "windows" in d:
            d["windows"] = tuple((int(l), int(r), tuple(float(x) for x in c)) for l, r, c in d["windows"])
        d["markers"] = tuple(d.get("markers", ()))
        if "pitch" in d:
            d["pitch"] = dict(d["pitch"])
        return cls(**d)

    def to_json(self) -> str:
        d = dataclasses.asdict(self)
        d["windows"] = [[l, r, list(c)] for l, r, c in self.windows]
        if self.markers:  # (left out when empty: configurations without markers keep their cache keys)
            d["markers"] = list(self.markers)
        else:
            d.pop("markers")
        return json.dumps(d, sort_keys=True)


class SpeechStreams(NamedTuple):
    """The speech-side streams of one waveform on the feature frame grid (``T`` frames)."""

    speech: torch.Tensor  # (T, speech_dim) float32
    lf0: torch.Tensor  # (T, lf0_dim) float32 (0 where unvoiced)
    lf0_voiced: torch.Tensor  # (T, lf0_dim) bool


def waveform_features(waveform: torch.Tensor, sample_rate: int, config: FeatureConfig = FeatureConfig()) -> SpeechStreams:
    """Speech streams of a mono waveform ``(samples,)`` (any rate: resampled to ``config.model_rate``).

    This is the whole speech front end: training (:func:`torchlip.corpus.extract_features`) and synthesis
    call it, so a model always sees the features it was trained on.
    """
    if waveform.dim() != 1:
        raise ValueError(f"waveform: expected shape (samples,), got {tuple(waveform.shape)}")
    x = resample(waveform.float(), int(sample_rate), config.model_rate)
    ceps = mel_cepstrum(x, config.model_rate, n_ceps=config.n_ceps, n_mels=config.n_mels,
                        frame_shift=config.frame_shift, frame_length=config.frame_length,
                        preemphasis=config.preemphasis, lifter=config.lifter)
    speech = apply_windows(ceps, config.windows)
    p = track_pitch(x, config.model_rate, frame_shift=config.frame_shift, f_min=config.f0_min, f_max=config.f0_max,
                    **config.pitch)
    msd = f0_msd_streams(p.f0, p.voiced, config.windows)
    T = speech.shape[0]
    if msd.values.shape[0] != T:
        raise AssertionError(f"F0 frames {msd.values.shape[0]} != speech frames {T}")
    return SpeechStreams(speech.float(), msd.values.float(), msd.voiced)


class FrontEnd(torch.nn.Module):
    """The system's speech front end as a Module: ``FrontEnd(config)(waveform (samples,), sample_rate)`` →
    :class:`SpeechStreams`, exactly :func:`waveform_features` (what training and synthesis compute).

    ``FrontEnd.of_model(model_dir)`` is the front end a trained model was trained with. The building-block
    Modules (:class:`~torchlip.features.SpeechFeatures`, :class:`~torchlip.features.PitchTracker`) compute the
    pieces; :meth:`speech_module` returns the one that gives this front end's ``speech`` stream.
    """

    def __init__(self, config: FeatureConfig = FeatureConfig()):
        super().__init__()
        self.config = config

    @classmethod
    def of_model(cls, model_dir) -> "FrontEnd":
        from torchlip.modeldir import read_model_json

        return cls(FeatureConfig.from_dict(read_model_json(model_dir).get("features") or {}))

    def speech_module(self, input_rate: int):
        """The :class:`~torchlip.features.SpeechFeatures` giving this front end's ``speech`` stream from audio at
        ``input_rate`` (the ``speech`` column of :meth:`forward`, to float rounding)."""
        from torchlip.features.speech import SpeechFeatures

        c = self.config
        return SpeechFeatures(input_rate, c.model_rate, n_ceps=c.n_ceps, n_mels=c.n_mels, frame_shift=c.frame_shift,
                              frame_length=c.frame_length, preemphasis=c.preemphasis, lifter=c.lifter,
                              windows=c.windows)

    def forward(self, waveform: torch.Tensor, sample_rate: int) -> SpeechStreams:
        return waveform_features(waveform, sample_rate, self.config)

    def extra_repr(self) -> str:
        c = self.config
        return f"n_ceps={c.n_ceps}, model_rate={c.model_rate}, frame_shift={c.frame_shift}, f0=[{c.f0_min}, {c.f0_max}] Hz"
