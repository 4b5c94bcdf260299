r"""The pitch tracker of :mod:`torchlip.features.f0`, run incrementally: F0 and voicing with a bounded lag.

The offline tracker (:func:`torchlip.features.f0.track_pitch`) has three parts, and each becomes a stage that
keeps only what the next frames need:

1. the high-pass (two cascaded biquads at 70 Hz) is a recursion: :func:`highpass_blocks` carries the filter
   state ``(x[n-1], x[n-2], y[n-1], y[n-2])`` of each section from one block to the next, so the filtered
   samples are those of the whole signal, bit for bit;
2. YIN and the candidate dips of frame ``t`` (centred at sample ``t·hop``) read the samples
   ``t·hop - W/2 .. t·hop - W/2 + 2W`` (``W = ceil(sr / f_min)``: 25 ms of future audio at the defaults); with
   an ``analysis`` budget shorter than that, the samples past ``t·hop + analysis`` are read as zeros (as past
   the end of an utterance);
3. the path: the local cost of frame ``t`` compares its loudness with the loudest frame so far — offline the
   loudest of the utterance, here of frames ``≤ t + loud_lag`` — and the Viterbi recursion is run one frame at
   a time; the state of frame ``t`` is read by tracing back from the best state of frame ``t + path_lag``
   (fixed-lag Viterbi; Viterbi's decision at ``t`` rarely changes once a few frames past it are in).

A frame's F0 is final ``loud_lag + path_lag`` frames after its candidates are: ``StreamingPitch.push``
returns exactly those. With both lags at least the utterance's length, everything waits for :meth:`flush`
and the result is :func:`~torchlip.features.f0.track_pitch`'s (a test compares them).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import List, Optional, Tuple

import numba
import numpy as np

from torchlip.features.f0 import _fft_size, _highpass_coefficients

__all__ = ["highpass_blocks", "frame_candidates", "path_step", "StreamingPitch"]


@numba.njit(cache=True)
def _biquad_state(x, coefs, state):  # pragma: no cover - compiled
    # x (N,) float64; coefs (S, 5) rows (b0, b1, b2, a1, a2); state (S, 4) rows (x1, x2, y1, y2), updated in place.
    # Section by section over the block, each output clamped to [-1, 1]: the ops of f0._biquad_cascade, in order.
    y = x.copy()
    for s in range(coefs.shape[0]):
        b0, b1, b2, a1, a2 = coefs[s, 0], coefs[s, 1], coefs[s, 2], coefs[s, 3], coefs[s, 4]
        x1, x2, y1, y2 = state[s, 0], state[s, 1], state[s, 2], state[s, 3]
        for n in range(y.shape[0]):
            x0 = y[n]
            v = b0 * x0 + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2
            x2, x1 = x1, x0
            y2, y1 = y1, v
            y[n] = min(max(v, -1.0), 1.0)
        state[s, 0], state[s, 1], state[s, 2], state[s, 3] = x1, x2, y1, y2
    return y


def highpass_blocks(block: np.ndarray, coefs: np.ndarray, state: np.ndarray) -> np.ndarray:
    """High-pass one block ``(N,)`` float64 of a longer signal with the cascaded biquads ``coefs (S, 5)``,
    continuing from ``state (S, 4)`` (zeros at the start; updated in place): the concatenated outputs of
    consecutive blocks equal :func:`~torchlip.features.f0.highpass_filter` of the whole signal."""
    return _biquad_state(np.ascontiguousarray(block, dtype=np.float64), coefs, state)


@lru_cache(maxsize=8)
def _fft_size_cached(L: int) -> int:
    return _fft_size(L)


def frame_candidates(frame: np.ndarray, W: int, tau_max: int, sample_rate: int, tau_min: int, n_candidates: int,
                     octave_cost: float):
    """YIN's cumulative mean normalised difference of one analysis frame ``(2W,)`` float64 and its candidate dips:
    ``(cval (K,), ctau (K,), cf0 (K,), rms)`` — the maths of ``f0._cmnd`` and ``f0._candidates`` for a single
    frame, in NumPy (a frame at a time, the per-call cost of tensor operations would dominate)."""
    L = frame.shape[0]
    n = _fft_size_cached(L)
    A = np.fft.rfft(frame[:W], n)
    B = np.fft.rfft(frame, n)
    r = np.fft.irfft(A.conj() * B, n)[: tau_max + 1]
    cs = np.concatenate([[0.0], np.cumsum(frame * frame)])
    taus = np.arange(tau_max + 1)
    e_tau = cs[taus + W] - cs[taus]
    e0 = e_tau[0]
    d = np.maximum(e0 + e_tau - 2 * r, 0.0)
    d[0] = 0.0
    cum = np.cumsum(d[1:])
    c = np.ones_like(d)
    ok = cum > 1e-12 * (e0 + 1e-30)
    c[1:] = np.where(ok, d[1:] * taus[1:] / np.maximum(cum, 1e-30), 1.0)
    rms = float(np.sqrt(e0 / W))
    left, mid, right = c[:-2], c[1:-1], c[2:]
    lag = np.arange(1, c.shape[0] - 1)
    is_min = (mid < left) & (mid <= right) & (lag >= tau_min)
    den = left - 2 * mid + right
    big = np.abs(den) > 1e-12
    shift = np.clip(np.where(big, 0.5 * (left - right) / np.where(big, den, 1.0), 0.0), -1, 1)
    val = np.maximum(mid - 0.25 * (left - right) * shift, 0.0)
    score = np.where(is_min, val, np.inf)
    K = min(n_candidates, score.shape[0])
    rank = score + octave_cost * np.log2(lag)
    cidx = np.argsort(rank, kind="stable")[:K]
    cval = score[cidx]
    ctau = (cidx + 1) + shift[cidx]
    return cval, ctau, sample_rate / ctau, rms


def path_step(acc: np.ndarray, logf_prev: np.ndarray, local: np.ndarray, logf: np.ndarray, K: int,
              jump_cost: float, switch_cost: float) -> Tuple[np.ndarray, np.ndarray]:
    """One step of the pitch path's Viterbi recursion (``f0._pitch_path``): states ``0..K-1`` voiced
    candidates, ``K`` unvoiced; ``acc (K+1,)`` the best costs at ``t-1``, ``local (K+1,)`` and ``logf (K,)``
    (log2 F0 of the candidates) at ``t``. Transition ``jump_cost |log2 f_i - log2 f_j|`` voiced→voiced, 0
    unvoiced→unvoiced, ``switch_cost`` otherwise. Returns ``(acc_t (K+1,), back_t (K+1,))``, ties to the
    lowest predecessor."""
    S = K + 1
    tr = np.full((S, S), switch_cost)
    tr[:K, :K] = jump_cost * np.abs(logf_prev[:, None] - logf[None, :])
    tr[K, K] = 0.0
    v = acc[:, None] + tr
    back = v.argmin(0)
    return v[back, np.arange(S)] + local, back


class StreamingPitch:
    """F0 and voicing of a signal pushed in blocks (see the module docstring).

    ``push(samples)`` (float32 ``(n,)`` at ``sample_rate``) → ``(f0 (m,) float32 Hz, voiced (m,) bool)``: the
    next ``m`` final frames; ``flush()`` → the rest (``1 + N // hop`` frames in all). ``kwargs``: those of
    :func:`~torchlip.features.f0.track_pitch`."""

    def __init__(self, sample_rate: int, *, frame_shift: float = 0.01, f_min: float = 60.0, f_max: float = 600.0,
                 analysis: Optional[int] = None, loud_lag: int = 0, path_lag: int = 0, n_candidates: int = 5,
                 voicing_threshold: float = 0.45, octave_cost: float = 0.1, jump_cost: float = 0.5,
                 switch_cost: float = 0.15, silence_threshold: float = 0.03, silence_cost: float = 1.0,
                 highpass: Optional[float] = 70.0, highpass_order: int = 4):
        if not (0 < f_min < f_max < sample_rate / 2):
            raise ValueError(f"pitch: need 0 < f_min < f_max < sample_rate / 2, got {f_min}, {f_max}, {sample_rate}")
        self.sr = int(sample_rate)
        self.hop = int(round(frame_shift * sample_rate))
        self.tau_max = int(math.ceil(sample_rate / f_min))
        self.W = self.tau_max
        self.L = 2 * self.W
        self.half = self.W // 2
        self.need = self.L - self.half  # samples from a frame's centre to the end of its analysis frame
        self.analysis = self.need if analysis is None else max(0, min(int(analysis), self.need))
        self.tau_min = max(2, int(math.floor(sample_rate / f_max)))
        self.loud_lag, self.path_lag = int(loud_lag), int(path_lag)
        self.n_candidates, self.voicing_threshold, self.octave_cost = n_candidates, voicing_threshold, octave_cost
        self.jump_cost, self.switch_cost = float(jump_cost), float(switch_cost)
        self.silence_threshold, self.silence_cost = silence_threshold, silence_cost
        self.coefs = None
        if highpass:
            self.coefs = np.array([_highpass_coefficients(self.sr, highpass)] * max(1, highpass_order // 2),
                                  dtype=np.float64)
        self.hp_state = np.zeros((0 if self.coefs is None else self.coefs.shape[0], 4))
        self.buf = np.zeros(self.half)  # filtered samples from absolute sample `buf_start` (left zero padding first)
        self.buf_start = -self.half
        self.n_samples = 0
        self.cands: List[tuple] = []  # per analysed frame (from frame `cand_start`): (cval, ctau, cf0, rms)
        self.cand_start = 0
        self.n_analysed = 0
        self.rms_max = 0.0
        self.n_forward = 0
        self.acc = None
        self.logf_prev = None
        self.backs: List[np.ndarray] = []  # back pointers of forwarded frames from `back_start`
        self.best: List[int] = []  # the best state of each forwarded frame (from `back_start`)
        self.back_start = 0
        self.n_decided = 0

    # ------------------------------------------------------------------------------------------------ analysis

    def _analyse(self, t0: int, t1: int, end: Optional[int]):
        """Candidates of frames ``t0 .. t1-1``; samples at or past ``end`` (absolute) read as zeros."""
        lo = t0 * self.hop - self.half
        hi = (t1 - 1) * self.hop - self.half + self.L
        seg = np.zeros(hi - lo)
        a, b = lo - self.buf_start, min(hi, self.buf_start + len(self.buf)) - self.buf_start
        seg[: b - a] = self.buf[a:b]
        if end is not None and end < hi:
            seg[max(0, end - lo):] = 0.0
        for i in range(t1 - t0):
            fr = seg[i * self.hop: i * self.hop + self.L]
            self.cands.append(frame_candidates(fr, self.W, self.tau_max, self.sr, self.tau_min, self.n_candidates,
                                               self.octave_cost))
        self.n_analysed = t1

    def _local(self, i: int, rms_max: float):
        cval, ctau, cf0, rms = self.cands[i - self.cand_start]
        finite = np.isfinite(cval)
        loud = rms >= self.silence_threshold * max(rms_max, 1e-30)
        good = finite & (cval < self.voicing_threshold)
        tau_ref = np.min(np.where(good, ctau, np.inf))
        tau_ref = np.where(np.isfinite(tau_ref), tau_ref, ctau)
        octave = np.maximum(np.log2(ctau / tau_ref), 0.0)
        vcost = cval + self.octave_cost * octave + (0.0 if loud else self.silence_cost)
        vcost = np.where(finite, vcost, np.inf)
        local = np.concatenate([vcost, [self.voicing_threshold]])
        logf = np.where(finite, np.log2(np.maximum(cf0, 1e-6)), 0.0)
        return local, logf

    def _forward(self, t: int, rms_max: float):
        local, logf = self._local(t, rms_max)
        K = len(logf)
        if self.acc is None:
            self.acc, back = local.copy(), np.zeros(K + 1, dtype=np.int64)
        else:
            self.acc, back = path_step(self.acc, self.logf_prev, local, logf, K, self.jump_cost, self.switch_cost)
        self.logf_prev = logf
        self.backs.append(back)
        self.best.append(int(np.argmin(self.acc)))
        self.n_forward = t + 1

    def _decide(self, t: int, at: int):
        """The state of frame ``t`` by tracing back from the best state of the last forwarded frame ``at``."""
        cur = self.best[at - self.back_start]
        for f in range(at, t, -1):
            cur = int(self.backs[f - self.back_start][cur])
        cval, ctau, cf0, rms = self.cands[t - self.cand_start]
        K = len(cf0)
        voiced = cur < K
        f0 = float(np.float32(cf0[min(cur, K - 1)])) if voiced else 0.0
        self.n_decided = t + 1
        return f0, voiced

    def _trim(self):
        keep = self.n_decided  # frames before it are no longer read (candidates, back pointers)
        drop = keep - self.cand_start
        if drop > 64:
            del self.cands[:drop]
            self.cand_start = keep
            db = keep - self.back_start
            del self.backs[:db]
            del self.best[:db]
            self.back_start = keep
        first = self.n_analysed * self.hop - self.half  # the first sample a future analysis frame reads
        cut = first - self.buf_start
        if cut > 4 * self.L:
            self.buf = self.buf[cut:]
            self.buf_start = first

    # ------------------------------------------------------------------------------------------------ stream

    def push(self, samples) -> Tuple[np.ndarray, np.ndarray]:
        x = np.asarray(samples, dtype=np.float64).reshape(-1)
        if x.size:
            y = highpass_blocks(x, self.coefs, self.hp_state) if self.coefs is not None else x
            self.buf = np.concatenate([self.buf, y])
            self.n_samples += x.size
        N = self.n_samples
        # frame t analysed once samples up to t*hop + analysis are in (t*hop + analysis <= N)
        t1 = max(0, (N - self.analysis) // self.hop + 1) if N >= self.analysis else 0
        t1 = min(t1, 1 + N // self.hop)
        if t1 > self.n_analysed:
            # zeros past t*hop + analysis when the budget is shorter than the frame
            if self.analysis < self.need:
                for t in range(self.n_analysed, t1):
                    self._analyse(t, t + 1, t * self.hop + self.analysis)
            else:
                self._analyse(self.n_analysed, t1, None)
        return self._advance(final=False)

    def _advance(self, final: bool):
        out_f, out_v = [], []
        n = self.n_analysed
        while self.n_forward < n and (final or self.n_forward + self.loud_lag < n):
            t = self.n_forward
            last = min(t + self.loud_lag, n - 1)
            self.rms_max = max(self.rms_max, max(self.cands[j - self.cand_start][3]
                                                 for j in range(max(self.cand_start, t), last + 1)))
            self._forward(t, self.rms_max)
        while self.n_decided < self.n_forward and (final or self.n_decided + self.path_lag < self.n_forward):
            t = self.n_decided
            f0, v = self._decide(t, min(t + self.path_lag, self.n_forward - 1))
            out_f.append(f0)
            out_v.append(v)
        self._trim()
        return np.array(out_f, dtype=np.float32), np.array(out_v, dtype=bool)

    def flush(self) -> Tuple[np.ndarray, np.ndarray]:
        N = self.n_samples
        if N == 0:
            raise ValueError("pitch: no samples")
        T = 1 + N // self.hop
        if T > self.n_analysed:
            self._analyse(self.n_analysed, T, N)
        return self._advance(final=True)
