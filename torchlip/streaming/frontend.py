r"""The speech front end (:func:`torchlip.features.frontend.waveform_features`) frame by frame.

:class:`StreamingCepstrum` computes the mel-cepstra and log energy of :func:`~torchlip.features.speech.mel_cepstrum`
for each frame as soon as its window is complete: frame ``t`` (centred at sample ``t·hop``) reads the
pre-emphasised samples ``t·hop - win/2 .. t·hop + win/2`` (12.5 ms of future audio at the defaults; the
``n_fft`` frame of ``torch.stft`` is zero outside the Hann window, and a shift only changes the phase of the
spectrum, so the power spectrum of the window alone is the same). The first frames read the reflected start
as ``torch.stft`` pads it (``reflect``); :meth:`~StreamingCepstrum.flush` adds the reflected end and gives the
last frames. :class:`StreamingFrontEnd` pairs it with :class:`~torchlip.streaming.pitch.StreamingPitch` and
returns, frame by frame, what the frame-level models read of the front end::

    ceps    (n, n_ceps + 1) float32   the static columns of the ``speech`` stream (cepstra, log energy)
    f0      (n,) float32              Hz, 0 where unvoiced
    voiced  (n,) bool

Where a frame's window is complete these are :func:`~torchlip.features.frontend.waveform_features`'s numbers
(to float rounding; a test compares them). Input at another rate than the model's goes through
:class:`~torchlip.streaming.resample.StreamingResampler` first.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import numpy as np
import torch
import torchaudio

from torchlip.features.frontend import FeatureConfig
from torchlip.streaming.pitch import StreamingPitch

__all__ = ["StaticFrames", "StreamingCepstrum", "StreamingFrontEnd"]


class StaticFrames(NamedTuple):
    """Consecutive front-end frames (NumPy): ``ceps (n, C)`` float32, ``f0 (n,)`` float32 Hz, ``voiced (n,)`` bool."""

    ceps: np.ndarray
    f0: np.ndarray
    voiced: np.ndarray

    def __len__(self) -> int:
        return int(self.ceps.shape[0])


class StreamingCepstrum:
    """Mel-cepstra + log energy (:func:`~torchlip.features.speech.mel_cepstrum`) of a signal pushed in blocks.

    ``push(x (n,) float32)`` → ``(m, n_ceps + 1)`` float32, the next final frames; ``flush()`` → the rest
    (``1 + N // hop`` frames in all)."""

    def __init__(self, sample_rate: int, *, n_ceps: int = 12, n_mels: int = 26, frame_shift: float = 0.01,
                 frame_length: float = 0.025, preemphasis: float = 0.97, lifter: float = 22.0, floor: float = 1e-10):
        self.sr = int(sample_rate)
        self.kw = dict(n_ceps=n_ceps, n_mels=n_mels, frame_shift=frame_shift, frame_length=frame_length,
                       preemphasis=preemphasis, lifter=lifter, floor=floor)
        self.hop = int(round(frame_shift * sample_rate))
        self.win = int(round(frame_length * sample_rate))
        if self.hop <= 0 or self.win <= 0:
            raise ValueError(f"frame_shift={frame_shift}, frame_length={frame_length}: less than one sample")
        self.n_fft = 1 << (self.win - 1).bit_length()
        self.pad = self.n_fft // 2
        self.lead = (self.n_fft - self.win) // 2  # torch.stft centres the window in the n_fft frame
        self.a, self.floor, self.n_ceps = float(preemphasis), float(floor), int(n_ceps)
        self.window = torch.hann_window(self.win, periodic=True, dtype=torch.float32).numpy()
        self.fb = torchaudio.functional.melscale_fbanks(self.n_fft // 2 + 1, 0.0, sample_rate / 2, n_mels, sample_rate,
                                                        norm=None, mel_scale="htk").float().numpy()
        self.dct = torchaudio.functional.create_dct(n_ceps + 1, n_mels, norm="ortho").float().numpy()
        i = torch.arange(1, n_ceps + 1, dtype=torch.float32)
        self.lift = (1 + lifter / 2 * torch.sin(math.pi * i / lifter)).numpy() if lifter else None
        self.x = np.zeros(0, dtype=np.float32)  # raw samples from absolute index x_start
        self.xe = np.zeros(0, dtype=np.float32)  # pre-emphasised samples, same indices
        self.x_start = 0
        self.n = 0
        self.last = None  # the previous raw sample (pre-emphasis)
        self.done = 0  # frames given out
        self._grids = {}

    def _grid(self, n: int) -> np.ndarray:
        """``(n, win)`` indices of ``n`` consecutive frames into a segment starting at the first one's window."""
        if n not in self._grids:
            self._grids[n] = np.arange(n)[:, None] * self.hop + np.arange(self.win)[None, :]
        return self._grids[n]

    def _span(self, t: int):
        """The samples ``[s, e)`` that frame ``t``'s window weights."""
        s = t * self.hop - self.pad + self.lead
        return s, s + self.win

    def _frames(self, t0: int, t1: int, total: Optional[int]) -> np.ndarray:
        """Frames ``t0 .. t1-1``; ``total``: the signal's length when it is known (the reflected end). NumPy,
        float32, as the offline tensors (a frame at a time, tensor operations would cost more than the maths)."""
        s0, _ = self._span(t0)
        idx = np.arange(s0, self._span(t1 - 1)[1])
        if total is not None:  # reflect about the last sample (torch.stft's reflect padding)
            idx = np.where(idx >= total, 2 * (total - 1) - idx, idx)
        idx = np.abs(idx)  # reflect about the first sample
        xe = self.xe[idx - self.x_start]
        frames = xe[self._grid(t1 - t0)]
        spec = np.abs(np.fft.rfft(frames * self.window, n=self.n_fft)).astype(np.float32) ** 2
        mel = spec @ self.fb
        ceps = (np.log(mel + np.float32(self.floor)) @ self.dct)[:, 1:]
        if self.lift is not None:
            ceps = ceps * self.lift
        # HTK log energy of the raw, rectangular frame t*hop - win/2 .. t*hop + win/2 (zeros outside the signal)
        h = self.win // 2
        ridx = np.arange(t0 * self.hop - h, (t1 - 1) * self.hop - h + self.win)
        ok = (ridx >= 0) & (ridx < (total if total is not None else self.n))
        raw = np.where(ok, self.x[np.clip(ridx - self.x_start, 0, self.x.shape[0] - 1)], np.float32(0.0))
        fr = raw[self._grid(t1 - t0)]
        e = (fr * fr).sum(-1)
        out = np.concatenate([ceps, np.log(e + np.float32(self.floor))[:, None]], axis=1).astype(np.float32)
        return out

    def push(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32).reshape(-1)
        if x.size:
            prev = np.float32(self.last) if self.last is not None else None
            xe = np.empty_like(x)
            if prev is None:
                xe[0] = x[0] * np.float32(1 - self.a)
            else:
                xe[0] = x[0] - np.float32(self.a) * prev
            xe[1:] = x[1:] - np.float32(self.a) * x[:-1]
            self.last = x[-1]
            self.x = np.concatenate([self.x, x])
            self.xe = np.concatenate([self.xe, xe])
            self.n += x.size
        # frame t is final when its window is in, and once the signal is longer than pad (torch.stft reflects
        # then; shorter signals are padded with zeros, which only flush can know)
        if self.n <= self.pad:
            return np.zeros((0, self.n_ceps + 1), dtype=np.float32)
        t1 = min((self.n - self._span(0)[1]) // self.hop + 1, 1 + self.n // self.hop)
        out = self._take(t1, None)
        return out

    def _take(self, t1: int, total: Optional[int]) -> np.ndarray:
        if t1 <= self.done:
            return np.zeros((0, self.n_ceps + 1), dtype=np.float32)
        out = self._frames(self.done, t1, total)
        self.done = t1
        keep = min(self._span(self.done)[0], self.done * self.hop - self.win // 2) - self.x_start
        if keep > 8 * self.n_fft:
            self.x, self.xe = self.x[keep:], self.xe[keep:]
            self.x_start += keep
        return out

    def flush(self) -> np.ndarray:
        if self.n == 0:
            raise ValueError("cepstrum: no samples")
        T = 1 + self.n // self.hop
        if self.n <= self.pad:  # mel_cepstrum pads such short signals with zeros: the whole signal at once
            from torchlip.features.speech import mel_cepstrum

            self.done = T
            return mel_cepstrum(torch.from_numpy(self.x), self.sr, **self.kw).numpy()
        return self._take(T, self.n)


class StreamingFrontEnd:
    """The front end of a model (its :class:`~torchlip.features.FeatureConfig`) on audio pushed in blocks at
    the model rate: ``push(x) → StaticFrames`` (the frames final on every stream), ``flush() → StaticFrames``.

    ``analysis``: samples of future audio the pitch analysis may read past a frame's centre (default all it
    needs, ``W + W/2`` at ``f_min``); ``loud_lag``, ``path_lag``: the pitch path's lags in frames
    (:class:`~torchlip.streaming.pitch.StreamingPitch`)."""

    def __init__(self, config: FeatureConfig, *, analysis: Optional[int] = None, loud_lag: int = 0, path_lag: int = 0):
        c = config
        self.config = c
        sr = c.model_rate
        self.cepstrum = StreamingCepstrum(sr, n_ceps=c.n_ceps, n_mels=c.n_mels, frame_shift=c.frame_shift,
                                          frame_length=c.frame_length, preemphasis=c.preemphasis, lifter=c.lifter)
        self.pitch = StreamingPitch(sr, frame_shift=c.frame_shift, f_min=c.f0_min, f_max=c.f0_max, analysis=analysis,
                                    loud_lag=loud_lag, path_lag=path_lag, **c.pitch)
        self.hop = self.cepstrum.hop
        self._ceps = np.zeros((0, c.n_ceps + 1), dtype=np.float32)
        self._f0 = np.zeros(0, dtype=np.float32)
        self._v = np.zeros(0, dtype=bool)

    @property
    def lag_samples(self) -> int:
        """Samples past a frame's centre that must be in before the frame comes out."""
        p = self.pitch
        cep = self.cepstrum._span(0)[1]
        return max(cep, self.cepstrum.pad + 1, p.analysis + (p.loud_lag + p.path_lag) * p.hop)

    def _pair(self, ceps: np.ndarray, f0: np.ndarray, v: np.ndarray) -> StaticFrames:
        self._ceps = np.concatenate([self._ceps, ceps])
        self._f0 = np.concatenate([self._f0, f0])
        self._v = np.concatenate([self._v, v])
        n = min(self._ceps.shape[0], self._f0.shape[0])
        out = StaticFrames(self._ceps[:n], self._f0[:n], self._v[:n])
        self._ceps, self._f0, self._v = self._ceps[n:], self._f0[n:], self._v[n:]
        return out

    def push(self, x) -> StaticFrames:
        x = np.asarray(x, dtype=np.float32).reshape(-1)
        ceps = self.cepstrum.push(x)
        f0, v = self.pitch.push(x)
        return self._pair(ceps, f0, v)

    def flush(self) -> StaticFrames:
        ceps = self.cepstrum.flush()
        f0, v = self.pitch.flush()
        out = self._pair(ceps, f0, v)
        if self._ceps.shape[0] or self._f0.shape[0]:
            raise AssertionError("front end: the streams disagree on the number of frames")
        return out
