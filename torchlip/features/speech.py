"""Mel-cepstral speech features: 12 mel-cepstral coefficients + log energy per frame, with deltas.

Maths (per frame ``t``, frame centred at sample ``t * hop``):

* pre-emphasis ``x'_n = x_n - a x_{n-1}`` (``a = 0.97``),
* Hann-windowed power spectrum ``P_t(k) = |STFT(x')_t(k)|^2`` (torch.stft through
  :func:`torchaudio.functional.spectrogram`),
* mel filterbank energies ``M_t(m) = sum_k F(m, k) P_t(k)`` with HTK-scale triangular filters
  (:func:`torchaudio.functional.melscale_fbanks`),
* cepstrum ``c_t(i) = sum_m DCT(i, m) log(M_t(m) + floor)``, orthonormal DCT-II
  (:func:`torchaudio.functional.create_dct`), keeping ``c_1 .. c_12`` (``c_0`` dropped),
* HTK sinusoidal liftering ``c(i) *= 1 + L/2 sin(pi i / L)`` (``L = 22``),
* log energy ``e_t = log(sum_n x_{t,n}^2 + floor)`` of the un-emphasised, un-windowed frame (HTK's ``_E``).

Why torchaudio's mel filterbank + DCT and not :class:`torchaudio.transforms.MFCC`: the transform returns
``c_0`` instead of frame energy, has no liftering, and its default dB scaling clamps at ``top_db`` below
the maximum over the whole *batch*, so an utterance's features would depend on what it is batched with.
The pieces it is built from (spectrogram, mel filterbank, DCT) are used directly instead.

Frames: ``T = 1 + samples // hop`` (centred frames, reflect padding), frame ``t`` describes time
``t * frame_shift`` seconds, the convention every stream of torchlip follows.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
import torchaudio

from torchlip.windows import DELTA_WINDOWS, apply_windows

from torchlip.features.audio import MODEL_SAMPLE_RATE, resample

__all__ = [
    "frame_count",
    "frame_energy",
    "mel_cepstrum",
    "speech_features",
    "SpeechFeatures",
    "MEL_CEPSTRUM_NAMES",
]

MEL_CEPSTRUM_NAMES = tuple(f"c{i}" for i in range(1, 13)) + ("logE",)


def _hop_and_window(sample_rate: int, frame_shift: float, frame_length: float) -> tuple[int, int]:
    hop = int(round(frame_shift * sample_rate))
    win = int(round(frame_length * sample_rate))
    if hop <= 0 or win <= 0:
        raise ValueError(f"frame_shift={frame_shift}, frame_length={frame_length}: less than one sample at {sample_rate} Hz")
    return hop, win


def frame_count(samples: int, sample_rate: int, frame_shift: float = 0.01) -> int:
    """Number of centred frames ``1 + samples // hop`` for a signal of ``samples`` samples."""
    hop = int(round(frame_shift * sample_rate))
    return 1 + int(samples) // hop


def frame_energy(
    waveform: torch.Tensor,
    sample_rate: int,
    frame_shift: float = 0.01,
    frame_length: float = 0.025,
    floor: float = 1e-10,
) -> torch.Tensor:
    """Log energy ``log(sum_n x_{t,n}^2 + floor)`` of centred rectangular frames.

    Args:
        waveform: ``(..., samples)``.
    Returns:
        ``(..., T)`` with ``T = 1 + samples // hop``.
    """
    hop, win = _hop_and_window(sample_rate, frame_shift, frame_length)
    N = waveform.shape[-1]
    T = 1 + N // hop
    lead = waveform.shape[:-1]
    x = waveform.reshape(-1, N)
    half = win // 2
    x = torch.nn.functional.pad(x[:, None], (half, half + win), mode="constant")[:, 0]
    frames = x.unfold(-1, win, hop)[:, :T]
    e = frames.pow(2).sum(-1)
    return torch.log(e + floor).reshape(*lead, T)


def mel_cepstrum(
    waveform: torch.Tensor,
    sample_rate: int = MODEL_SAMPLE_RATE,
    *,
    n_ceps: int = 12,
    n_mels: int = 26,
    frame_shift: float = 0.01,
    frame_length: float = 0.025,
    preemphasis: float = 0.97,
    lifter: float = 22.0,
    f_min: float = 0.0,
    f_max: Optional[float] = None,
    energy: bool = True,
    floor: float = 1e-10,
) -> torch.Tensor:
    """Mel-cepstral coefficients ``c_1..c_n`` (+ log energy), see the module docstring for the maths.

    Args:
        waveform: ``(..., samples)`` float, any leading batch dims.
        sample_rate: rate of ``waveform`` (Hz); no resampling here (see :class:`SpeechFeatures`).

    Returns:
        ``(..., T, n_ceps + energy)`` with ``T = 1 + samples // hop``; last column is ``logE`` if ``energy``.
    """
    if waveform.shape[-1] == 0:
        raise ValueError("mel_cepstrum: empty waveform")
    hop, win = _hop_and_window(sample_rate, frame_shift, frame_length)
    n_fft = 1 << (win - 1).bit_length()
    lead = waveform.shape[:-1]
    N = waveform.shape[-1]
    T = 1 + N // hop
    x = waveform.reshape(-1, N).to(torch.float32 if not waveform.dtype.is_floating_point else waveform.dtype)
    xe = x
    if preemphasis:
        xe = torch.cat([x[:, :1] * (1 - preemphasis), x[:, 1:] - preemphasis * x[:, :-1]], dim=-1)
    window = torch.hann_window(win, periodic=True, dtype=x.dtype, device=x.device)
    pad_mode = "reflect" if N > n_fft // 2 else "constant"
    spec = torchaudio.functional.spectrogram(
        xe, pad=0, window=window, n_fft=n_fft, hop_length=hop, win_length=win,
        power=2.0, normalized=False, center=True, pad_mode=pad_mode,
    )  # (B, F, T)
    fb = torchaudio.functional.melscale_fbanks(
        n_fft // 2 + 1, f_min, f_max if f_max is not None else sample_rate / 2, n_mels, sample_rate,
        norm=None, mel_scale="htk",
    ).to(dtype=x.dtype, device=x.device)  # (F, n_mels)
    mel = torch.matmul(spec.transpose(-1, -2), fb)  # (B, T, n_mels)
    dct = torchaudio.functional.create_dct(n_ceps + 1, n_mels, norm="ortho").to(dtype=x.dtype, device=x.device)
    ceps = torch.log(mel + floor) @ dct  # (B, T, n_ceps+1)
    ceps = ceps[..., 1:]
    if lifter:
        i = torch.arange(1, n_ceps + 1, dtype=x.dtype, device=x.device)
        ceps = ceps * (1 + lifter / 2 * torch.sin(math.pi * i / lifter))
    ceps = ceps[:, :T]
    if ceps.shape[1] < T:  # very short inputs
        ceps = torch.nn.functional.pad(ceps, (0, 0, 0, T - ceps.shape[1]), mode="replicate")
    if energy:
        e = frame_energy(x, sample_rate, frame_shift, frame_length, floor)
        ceps = torch.cat([ceps, e[..., None]], dim=-1)
    return ceps.reshape(*lead, T, ceps.shape[-1])


def speech_features(
    waveform: torch.Tensor,
    sample_rate: int = MODEL_SAMPLE_RATE,
    *,
    windows: Sequence = DELTA_WINDOWS,
    **kwargs,
) -> torch.Tensor:
    """:func:`mel_cepstrum` followed by :func:`torchlip.windows.apply_windows` (static, delta, delta-delta).

    Returns ``(..., T, len(windows) * 13)``: ``[c1..c12, logE | deltas | delta-deltas]``.
    """
    return apply_windows(mel_cepstrum(waveform, sample_rate, **kwargs), windows, dim=-2)


class SpeechFeatures(torch.nn.Module):
    """Waveform at any rate -> ``(..., T, 39)`` mel-cepstral features with deltas at the model rate.

    ``forward(waveform (..., samples)) -> (..., T, D)``; the input is resampled from ``input_rate`` to
    ``model_rate`` (16 kHz) with torchaudio, then :func:`speech_features` is applied.  Normalisation is a
    separate module (:class:`torchlip.features.MeanVarianceNorm`).
    """

    def __init__(
        self,
        input_rate: int = MODEL_SAMPLE_RATE,
        model_rate: int = MODEL_SAMPLE_RATE,
        *,
        n_ceps: int = 12,
        n_mels: int = 26,
        frame_shift: float = 0.01,
        frame_length: float = 0.025,
        preemphasis: float = 0.97,
        lifter: float = 22.0,
        f_min: float = 0.0,
        f_max: Optional[float] = None,
        energy: bool = True,
        windows: Sequence = DELTA_WINDOWS,
    ):
        super().__init__()
        self.input_rate, self.model_rate = int(input_rate), int(model_rate)
        self.windows = tuple(windows) if windows is not None else None
        self.kwargs = dict(
            n_ceps=n_ceps, n_mels=n_mels, frame_shift=frame_shift, frame_length=frame_length,
            preemphasis=preemphasis, lifter=lifter, f_min=f_min, f_max=f_max, energy=energy,
        )

    @property
    def frame_shift(self) -> float:
        return self.kwargs["frame_shift"]

    def config(self) -> dict:
        return dict(self.kwargs, input_rate=self.input_rate, model_rate=self.model_rate,
                    windows=[[w[0], w[1], list(w[2])] for w in self.windows] if self.windows else None)

    def feature_names(self) -> list[str]:
        names = [f"c{i}" for i in range(1, self.kwargs["n_ceps"] + 1)] + (["logE"] if self.kwargs["energy"] else [])
        if not self.windows:
            return names
        prefixes = ["", "d_", "dd_"] + [f"w{k}_" for k in range(3, len(self.windows))]
        return [p + n for p in prefixes[: len(self.windows)] for n in names]

    def forward(self, waveform: torch.Tensor) -> torch.Tensor:
        x = resample(waveform, self.input_rate, self.model_rate)
        c = mel_cepstrum(x, self.model_rate, **self.kwargs)
        return apply_windows(c, self.windows, dim=-2) if self.windows else c
