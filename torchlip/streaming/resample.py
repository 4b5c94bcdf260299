r"""The front end's resampler (:func:`torchlip.features.audio.resample`) on audio pushed in blocks.

:func:`torchaudio.functional.resample` is a polyphase FIR filter: with the rates reduced by their gcd to
``o → n``, the input zero-padded by ``width`` samples in front, block ``j`` of ``n`` output samples is the
kernel ``(n, 2 width + o)`` applied to input samples ``j·o - width .. j·o + width + o - 1``. So a block is
final once those samples are in, ``(width + o) / orig_freq`` s after its time (2 ms from 48 kHz to 16 kHz
with :data:`~torchlip.features.audio.RESAMPLE_OPTIONS`); :meth:`StreamingResampler.flush` pads the end with
zeros and cuts the output at ``ceil(n · N / o)`` samples, as the offline call does. The kernel is torchaudio's
own (``_get_sinc_resample_kernel``), so the output equals the offline resampling to float rounding.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchlip.features.audio import RESAMPLE_OPTIONS

__all__ = ["StreamingResampler"]


class StreamingResampler:
    """``push(x (m,)) → (k,)`` resampled samples final so far; ``flush() → `` the rest (module docstring)."""

    def __init__(self, orig_freq: int, new_freq: int):
        from torchaudio.functional.functional import _get_sinc_resample_kernel

        self.orig, self.new = int(orig_freq), int(new_freq)
        g = math.gcd(self.orig, self.new)
        self.o, self.n = self.orig // g, self.new // g
        opts = dict(RESAMPLE_OPTIONS)
        self.kernel, self.width = _get_sinc_resample_kernel(self.orig, self.new, g, opts["lowpass_filter_width"],
                                                            opts["rolloff"], opts["resampling_method"], opts["beta"],
                                                            torch.device("cpu"), torch.float32)
        self.K = self.kernel.shape[-1]
        self.taps = self.kernel[:, 0, :].numpy().T.copy()  # (K, n): block j = x[j o - width ...] @ taps
        self.x = np.zeros(0, dtype=np.float32)
        self.x_start = 0  # absolute index of self.x[0]
        self.N = 0
        self.blocks = 0  # output blocks given out

    @property
    def latency(self) -> float:
        """Seconds of input past an output sample's time that must be in before it comes out."""
        return (self.width + self.o) / self.orig

    def _blocks(self, j0: int, j1: int) -> np.ndarray:
        """Output blocks ``j0 .. j1-1`` (``conv1d`` with stride ``o`` as one product of strided windows)."""
        lo, hi = j0 * self.o - self.width, (j1 - 1) * self.o - self.width + self.K
        seg = np.zeros(hi - lo, dtype=np.float32)
        a, b = max(lo, self.x_start), min(hi, self.x_start + self.x.shape[0])
        if b > a:
            seg[a - lo: b - lo] = self.x[a - self.x_start: b - self.x_start]
        win = np.lib.stride_tricks.as_strided(seg, (j1 - j0, self.K), (self.o * seg.strides[0], seg.strides[0]))
        return (win @ self.taps).reshape(-1)

    def _trim(self):
        first = self.blocks * self.o - self.width  # the first sample a later block reads
        drop = first - self.x_start
        if drop > 4 * self.K:
            self.x = self.x[drop:]
            self.x_start += drop

    def push(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32).reshape(-1)
        self.x = np.concatenate([self.x, x])
        self.N += x.size
        j1 = (self.N - self.width - self.o) // self.o + 1 if self.N >= self.width + self.o else 0
        if j1 <= self.blocks:
            return np.zeros(0, dtype=np.float32)
        y = self._blocks(self.blocks, j1)
        self.blocks = j1
        self._trim()
        return y

    def flush(self) -> torch.Tensor:
        total = math.ceil(self.n * self.N / self.o)
        jt = -(-total // self.n)
        y = self._blocks(self.blocks, jt) if jt > self.blocks else np.zeros(0, dtype=np.float32)
        done = self.blocks * self.n
        self.blocks = jt
        return y[: max(0, total - done)]
