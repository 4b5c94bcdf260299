"""F0 tracking (YIN candidates + Viterbi path) and the three MSD log-F0 streams.

torchaudio's :func:`~torchaudio.functional.detect_pitch_frequency` picks one normalised-cross-correlation
peak per frame with no path constraint and reports sub-harmonics (220 Hz for a 440 Hz sine), and it makes
no voicing decision, so the tracker is written here, in torch, batched over leading dims:

0. a high-pass (4th order at 70 Hz: two cascaded biquads, the RBJ/SoX design of
   :func:`torchaudio.functional.highpass_biquad`, Q = 0.707) removes DC and 50/60 Hz mains hum, which is
   periodic and would otherwise be tracked as a 60 Hz "voice". On CPU the recursion runs compiled
   (:func:`highpass_filter`: ``y[n] = b0 x[n] + b1 x[n-1] + b2 x[n-2] - a1 y[n-1] - a2 y[n-2]`` with ``a0 = 1``,
   each section's output clamped to [-1, 1] as torchaudio's ``lfilter`` does), nine times faster than
   ``lfilter``'s loop and equal to it to rounding; elsewhere torchaudio's is used;
1. **YIN** (de Cheveigné & Kawahara 2002) per frame ``t`` (centred at ``t * hop``), integration window
   ``W = ceil(sr / f_min)``, lags ``tau in [sr / f_max, sr / f_min]``:
   ``d_t(tau) = sum_{j<W} (x_j - x_{j+tau})^2 = E_0 + E_tau - 2 r(tau)`` (``r`` by FFT) and the cumulative
   mean normalised difference ``d'_t(tau) = d_t(tau) tau / sum_{k=1}^{tau} d_t(k)``.
2. **Candidates**: the ``K`` local minima of ``d'_t`` with the lowest ``d' + octave_cost * log2(tau)``
   (parabolic interpolation of lag and value).
3. **Path** (as pYIN / Praat's path finder): a Viterbi search over ``K`` voiced states + one unvoiced state
   per frame. Local costs: voiced ``d'(tau) + octave_cost * log2(tau / tau_ref)`` with ``tau_ref`` the
   shortest candidate lag of the frame whose ``d'`` is below ``voicing_threshold`` (prefers the shortest
   period among equally good dips, YIN's "first dip" rule), plus ``silence_cost`` where the frame RMS is
   below ``silence_threshold`` of the utterance's loudest frame; unvoiced ``voicing_threshold``.
   Transition costs: ``jump_cost * |log2(f_t / f_{t-1})|`` between voiced frames, ``switch_cost`` for a
   voiced/unvoiced change.

:func:`f0_msd_streams` turns ``(log F0, voiced)`` into the three multi-space streams (static, delta,
delta-delta) with the windows of :mod:`torchlip.windows`; a dynamic stream is voiced only where every
frame its window touches is voiced.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import numba
import numpy as np
import torch
import torchaudio

from torchlip.windows import DELTA_WINDOWS, apply_windows, as_windows, window_mask

from torchlip.features.audio import MODEL_SAMPLE_RATE, resample

__all__ = ["Pitch", "yin_difference", "highpass_filter", "track_pitch", "PitchTracker", "f0_msd_streams", "MSDStreams",
           "gross_pitch_error", "voicing_decision_error"]


class Pitch(NamedTuple):
    f0: torch.Tensor  # (..., T) Hz, 0 where unvoiced
    voiced: torch.Tensor  # (..., T) bool
    aperiodicity: torch.Tensor  # (..., T) d' at the chosen lag (1 where unvoiced)


_BLOCK_FRAMES = 2048  # frames per block of the per-frame analysis (bounds memory on long input)


def _yin_frames(waveform: torch.Tensor, sample_rate: int, frame_shift: float, f_min: float):
    """Centred analysis frames ``(B, T, W + tau_max)`` as a view of the padded signal, and ``(W, tau_max)``."""
    hop = int(round(frame_shift * sample_rate))
    tau_max = int(math.ceil(sample_rate / f_min))
    W = tau_max
    N = waveform.shape[-1]
    T = 1 + N // hop
    x = waveform.reshape(-1, N)
    L = W + tau_max
    x = torch.nn.functional.pad(x, (W // 2, L + hop))
    return x.unfold(-1, L, hop)[:, :T], W, tau_max


def _fft_size(L: int) -> int:
    """The smallest ``2^a 3^b 5^c >= L``: a circular correlation of that size holds every lag ``<= L - W``
    without wrapping, and pocketfft transforms such sizes 2-2.5x faster than the next power of two."""
    best = 1 << (L - 1).bit_length()
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            n = p35
            while n < L:
                n *= 2
            best = min(best, n)
            p35 *= 3
        p5 *= 5
    return best


def _cmnd(frames: torch.Tensor, W: int, tau_max: int) -> tuple[torch.Tensor, torch.Tensor]:
    """YIN's cumulative mean normalised difference of a block of frames ``(B, t, L)`` (see :func:`yin_difference`)."""
    L = frames.shape[-1]
    n = _fft_size(L)
    A = torch.fft.rfft(frames[..., :W], n=n)
    Bf = torch.fft.rfft(frames, n=n)
    r = torch.fft.irfft(A.conj() * Bf, n=n)[..., : tau_max + 1]
    sq = frames.pow(2)
    cs = torch.nn.functional.pad(sq.cumsum(-1), (1, 0))
    taus = torch.arange(tau_max + 1, device=frames.device)
    e_tau = cs[..., taus + W] - cs[..., taus]
    e0 = e_tau[..., :1]
    d = (e0 + e_tau - 2 * r).clamp_min(0)
    d[..., 0] = 0
    cum = d[..., 1:].cumsum(-1)
    cmnd = torch.ones_like(d)
    ok = cum > 1e-12 * (e0 + 1e-30)
    cmnd[..., 1:] = torch.where(ok, d[..., 1:] * taus[1:].to(d.dtype) / cum.clamp_min(1e-30), torch.ones_like(cum))
    rms = (e0[..., 0] / W).sqrt()
    return cmnd, rms


def yin_difference(
    waveform: torch.Tensor, sample_rate: int, frame_shift: float = 0.01, f_min: float = 60.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """YIN cumulative mean normalised difference of centred frames.

    ``d_t(tau) = sum_{j<W} (x_{t+j} - x_{t+j+tau})^2`` from one FFT cross-correlation per frame and running
    sums of squares, ``cmnd_t(tau) = d_t(tau) tau / sum_{k<=tau} d_t(k)`` (de Cheveigné & Kawahara 2002).

    Args:
        waveform: ``(..., samples)``.
    Returns:
        ``(cmnd (..., T, tau_max + 1), rms (..., T))`` with ``T = 1 + samples // hop``,
        ``tau_max = ceil(sample_rate / f_min)``, ``cmnd[..., 0] = 1`` and ``rms`` the frame RMS over ``W``.
    """
    lead = waveform.shape[:-1]
    frames, W, tau_max = _yin_frames(waveform, sample_rate, frame_shift, f_min)
    T = frames.shape[1]
    parts = [_cmnd(frames[:, a : a + _BLOCK_FRAMES], W, tau_max) for a in range(0, T, _BLOCK_FRAMES)]
    cmnd = torch.cat([p[0] for p in parts], 1)
    rms = torch.cat([p[1] for p in parts], 1)
    return cmnd.reshape(*lead, T, tau_max + 1), rms.reshape(*lead, T)


def _candidates(c: torch.Tensor, sample_rate: int, tau_min: int, n_candidates: int, octave_cost: float):
    """Up to ``n_candidates`` dips of ``cmnd (B, t, L)`` per frame: ``(value, lag, f0)`` each ``(B, t, K)``."""
    L = c.shape[-1]
    left, mid, right = c[..., :-2], c[..., 1:-1], c[..., 2:]
    is_min = (mid < left) & (mid <= right)
    lag = torch.arange(1, L - 1, device=c.device)
    is_min &= (lag >= tau_min)[None, None]
    den = left - 2 * mid + right
    shift = torch.where(den.abs() > 1e-12, 0.5 * (left - right) / den, torch.zeros_like(den)).clamp(-1, 1)
    val = (mid - 0.25 * (left - right) * shift).clamp_min(0)
    score = torch.where(is_min, val, torch.full_like(val, math.inf))
    K = min(n_candidates, score.shape[-1])
    # rank the dips with the octave preference so that the true period stays among the candidates even
    # when its multiples are deeper (a pure tone has dips at every multiple of the period)
    rank = score + octave_cost * torch.log2(lag.to(score.dtype))[None, None]
    _, cidx = rank.topk(K, dim=-1, largest=False)  # (B, t, K)
    cval = score.gather(-1, cidx)
    ctau = (cidx + 1).to(c.dtype) + shift.gather(-1, cidx)
    return cval, ctau, sample_rate / ctau


def _highpass_coefficients(sample_rate: int, cutoff: float, Q: float = 0.707):
    """``(b0, b1, b2, a1, a2)`` of the RBJ high-pass biquad, normalised by ``a0`` (torchaudio's design)."""
    w0 = 2 * math.pi * cutoff / sample_rate
    alpha = math.sin(w0) / 2.0 / Q
    a0 = 1 + alpha
    b0 = (1 + math.cos(w0)) / 2
    return b0 / a0, (-1 - math.cos(w0)) / a0, b0 / a0, -2 * math.cos(w0) / a0, (1 - alpha) / a0


@numba.njit(cache=True)
def _biquad_cascade(x, coefs):  # pragma: no cover - compiled
    # x (B, N) float64, coefs (S, 5) rows (b0, b1, b2, a1, a2); direct form I per section, then clamp
    B, N = x.shape
    y = np.empty_like(x)
    for b in range(B):
        for n in range(N):
            y[b, n] = x[b, n]
        for s in range(coefs.shape[0]):
            b0, b1, b2, a1, a2 = coefs[s, 0], coefs[s, 1], coefs[s, 2], coefs[s, 3], coefs[s, 4]
            x1 = x2 = y1 = y2 = 0.0
            for n in range(N):
                x0 = y[b, n]
                v = b0 * x0 + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2
                x2, x1 = x1, x0
                y2, y1 = y1, v
                y[b, n] = min(max(v, -1.0), 1.0)
    return y


def highpass_filter(waveform: torch.Tensor, sample_rate: int, cutoff: float, order: int = 4) -> torch.Tensor:
    """``order // 2`` cascaded high-pass biquads at ``cutoff`` Hz of ``waveform (B, N)`` (see the module docstring)."""
    sections = max(1, order // 2)
    if waveform.device.type != "cpu":
        for _ in range(sections):
            waveform = torchaudio.functional.highpass_biquad(waveform, sample_rate, cutoff)
        return waveform
    coefs = np.array([_highpass_coefficients(sample_rate, cutoff)] * sections, dtype=np.float64)
    x = np.ascontiguousarray(waveform.detach().to(torch.float64).numpy())
    return torch.from_numpy(_biquad_cascade(x, coefs)).to(waveform.dtype)


def track_pitch(
    waveform: torch.Tensor,
    sample_rate: int = MODEL_SAMPLE_RATE,
    *,
    frame_shift: float = 0.01,
    f_min: float = 60.0,
    f_max: float = 600.0,
    n_candidates: int = 5,
    voicing_threshold: float = 0.45,
    octave_cost: float = 0.1,
    jump_cost: float = 0.5,
    switch_cost: float = 0.15,
    silence_threshold: float = 0.03,
    silence_cost: float = 1.0,
    highpass: Optional[float] = 70.0,
    highpass_order: int = 4,
) -> Pitch:
    """Track F0 of ``waveform`` ``(..., samples)``; see the module docstring for the algorithm.

    Returns:
        :class:`Pitch` with ``f0 (..., T)`` in Hz (0 where unvoiced), ``voiced (..., T)`` and
        ``aperiodicity (..., T)``; ``T = 1 + samples // hop``, frame ``t`` at ``t * frame_shift`` s.
    """
    if waveform.shape[-1] == 0:
        raise ValueError("track_pitch: empty waveform")
    if not (0 < f_min < f_max < sample_rate / 2):
        raise ValueError(f"track_pitch: need 0 < f_min < f_max < sample_rate / 2, got {f_min}, {f_max}, {sample_rate}")
    lead = waveform.shape[:-1]
    x = waveform.reshape(-1, waveform.shape[-1]).to(torch.float64)
    if highpass:  # cascaded biquads: removes DC, breath noise and 50/60 Hz mains hum
        x = highpass_filter(x, sample_rate, highpass, highpass_order)
    # per-frame analysis (difference function, dips) in blocks of frames: memory O(block x lags), then the
    # global part (loudness relative to the utterance, the Viterbi path) on the (B, T, K) candidates
    frames, W, tau_max = _yin_frames(x, sample_rate, frame_shift, f_min)
    T = frames.shape[1]
    tau_min = max(2, int(math.floor(sample_rate / f_max)))
    parts = []
    for a in range(0, T, _BLOCK_FRAMES):
        cm, rm = _cmnd(frames[:, a : a + _BLOCK_FRAMES], W, tau_max)
        parts.append((*_candidates(cm, sample_rate, tau_min, n_candidates, octave_cost), rm))
    cval, ctau, cf0, rms = (torch.cat([p[i] for p in parts], 1) for i in range(4))
    K = cval.shape[-1]
    c = cval
    finite = torch.isfinite(cval)
    # local costs: K voiced states + unvoiced
    loud = rms >= silence_threshold * rms.amax(-1, keepdim=True).clamp_min(1e-30)
    good = finite & (cval < voicing_threshold)
    tau_ref = torch.where(good, ctau, torch.full_like(ctau, math.inf)).amin(-1, keepdim=True)
    tau_ref = torch.where(torch.isfinite(tau_ref), tau_ref, ctau)
    octave = torch.log2(ctau / tau_ref).clamp_min(0)
    vcost = cval + octave_cost * octave + torch.where(loud, 0.0, silence_cost)[..., None]
    vcost = torch.where(finite, vcost, torch.full_like(vcost, math.inf))
    local = torch.cat([vcost, torch.full_like(vcost[..., :1], voicing_threshold)], dim=-1)  # (B, T, K+1)
    logf = torch.where(finite, torch.log2(cf0.clamp_min(1e-6)), torch.zeros_like(cf0))
    # Viterbi over K voiced candidates + unvoiced (sequential in t: numba on CPU, O(T K^2))
    state = torch.from_numpy(
        _pitch_path(local.detach().cpu().numpy(), logf.detach().cpu().numpy(), float(jump_cost), float(switch_cost))
    ).to(c.device)
    voiced = state < K
    pick = state.clamp_max(K - 1)[..., None]
    f0 = torch.where(voiced, cf0.gather(-1, pick)[..., 0], torch.zeros(()).to(x))
    ap = torch.where(voiced, cval.gather(-1, pick)[..., 0], torch.ones(()).to(x))
    dt = waveform.dtype if waveform.dtype.is_floating_point else torch.float32
    return Pitch(f0.to(dt).reshape(*lead, T), voiced.reshape(*lead, T), ap.to(dt).reshape(*lead, T))


@numba.njit(cache=True)
def _pitch_path(local, logf, jump_cost, switch_cost):  # pragma: no cover - compiled
    B, T, S = local.shape
    K = S - 1
    state = np.empty((B, T), dtype=np.int64)
    back = np.empty((T, S), dtype=np.int64)
    acc = np.empty(S)
    new = np.empty(S)
    for b in range(B):
        for j in range(S):
            acc[j] = local[b, 0, j]
        for t in range(1, T):
            for j in range(S):
                best = np.inf
                arg = 0
                for i in range(S):
                    if i < K and j < K:
                        tr = jump_cost * abs(logf[b, t - 1, i] - logf[b, t, j])
                    elif i == K and j == K:
                        tr = 0.0
                    else:
                        tr = switch_cost
                    v = acc[i] + tr
                    if v < best:
                        best = v
                        arg = i
                back[t, j] = arg
                new[j] = best + local[b, t, j]
            for j in range(S):
                acc[j] = new[j]
        cur = 0
        for j in range(S):
            if acc[j] < acc[cur]:
                cur = j
        for t in range(T - 1, -1, -1):
            state[b, t] = cur
            cur = back[t, cur]
    return state


class PitchTracker(torch.nn.Module):
    """Module form of :func:`track_pitch`; resamples ``input_rate`` -> ``model_rate`` first.

    ``forward(waveform (..., samples)) -> Pitch`` with ``(..., T)`` tensors.
    """

    def __init__(self, input_rate: int = MODEL_SAMPLE_RATE, model_rate: int = MODEL_SAMPLE_RATE, **kwargs):
        super().__init__()
        self.input_rate, self.model_rate = int(input_rate), int(model_rate)
        self.kwargs = kwargs

    def config(self) -> dict:
        return dict(self.kwargs, input_rate=self.input_rate, model_rate=self.model_rate)

    def forward(self, waveform: torch.Tensor) -> Pitch:
        return track_pitch(resample(waveform, self.input_rate, self.model_rate), self.model_rate, **self.kwargs)


class MSDStreams(NamedTuple):
    values: torch.Tensor  # (..., T, K): static, delta, delta-delta of log F0 (0 where unvoiced)
    voiced: torch.Tensor  # (..., T, K) bool: the voiced (continuous) space of each stream


def f0_msd_streams(f0: torch.Tensor, voiced: torch.Tensor, windows: Sequence = DELTA_WINDOWS) -> MSDStreams:
    """Multi-space log-F0 streams.

    Args:
        f0: ``(..., T)`` F0 in Hz (any value where unvoiced).
        voiced: ``(..., T)`` bool.
        windows: the regression windows (default static, delta, delta-delta).

    Returns:
        :class:`MSDStreams` ``(values (..., T, K), voiced (..., T, K))``: ``values[..., k]`` is window ``k``
        applied to ``log F0``; stream ``k`` is voiced at ``t`` iff every frame ``t + j`` with a non-zero
        coefficient of window ``k`` is voiced (edge frames replicated, as :func:`apply_windows`).
        Unvoiced entries are exactly 0; no NaN for any input.
    """
    windows = as_windows(windows)
    voiced = voiced.bool()
    lf0 = torch.where(voiced, torch.log(torch.where(voiced, f0, torch.ones_like(f0)).clamp_min(1e-6)), torch.zeros_like(f0))
    vals = apply_windows(lf0[..., None], windows, dim=-2)  # (..., T, K)
    mask = window_mask(voiced, windows)  # (..., T, K): voiced where every frame a window reads is voiced
    vals = torch.where(mask, vals, torch.zeros_like(vals))
    return MSDStreams(vals, mask)


def gross_pitch_error(f0: torch.Tensor, voiced: torch.Tensor, ref_f0: torch.Tensor, ref_voiced: torch.Tensor,
                      tolerance: float = 0.2) -> float:
    """Fraction of frames voiced in both tracks where ``|f0 - ref| > tolerance * ref``."""
    both = voiced.bool() & ref_voiced.bool()
    n = int(both.sum())
    if n == 0:
        return float("nan")
    err = ((f0 - ref_f0).abs() > tolerance * ref_f0) & both
    return float(err.sum()) / n


def voicing_decision_error(voiced: torch.Tensor, ref_voiced: torch.Tensor) -> float:
    """Fraction of frames whose voiced/unvoiced decision differs from the reference."""
    return float((voiced.bool() != ref_voiced.bool()).float().mean())
