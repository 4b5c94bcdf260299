r"""MLPG over a sliding window, and global variance from running statistics.

Offline MLPG (:func:`torchlip.functional.mlpg`) solves ``(WᵀPW) c = WᵀPμ`` once over the whole utterance:
the solution at frame ``t`` reads the statistics of every frame, but through a banded system whose influence
decays exponentially with the distance. :class:`SlidingMLPG` gives frame ``t`` once the statistics of frame
``b = t + lag`` are in: the solution of the system over frames ``t - h .. b`` (``h`` = the band's
half-width, 2 for Δ and Δ²) with the frames before ``t`` fixed to the values already given out — the
conditional mode given the past, ``R_uu c_u = r_u - R_uf c_f`` of the normal equations ``R c = r`` of that
window (:func:`window_solve`, a dense solve of ``lag + 1`` unknowns per dimension) — and the rows past ``b``
cut as at the end of an utterance (the boundary rule of :mod:`torchlip.functional.paramgen`). The given-out trajectory is thus continuous with its
past, and the only approximation is the cut future. :meth:`SlidingMLPG.flush` solves the remaining frames at
once with ``b`` the last frame (which equals solving them one by one: the mode of a Gaussian conditioned on
part of its own mode is the rest of it). With ``lag`` at least the utterance's length nothing is given out
before the flush, whose single solve is the offline one.

Global variance (:func:`torchlip.functional.mlpg_gv`) is an utterance-level objective. Streamed, the plain
MLPG trajectory is rescaled per frame as ``mlpg_gv`` starts (``c ← m + √(μ_v / v) (c - m)``) with ``m`` and
``v`` the running mean and variance of the frames given out so far (:class:`RunningScale`; the variance
starts from ``μ_v`` with the weight of ``prior`` frames, so the first frames are not blown up); when the
stream sees the whole utterance before its first frame (at :meth:`flush`), it is ``mlpg_gv`` itself.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from torchlip.windows import DELTA_WINDOWS, as_windows, window_halfwidth

__all__ = ["SlidingMLPG", "RunningScale", "sliding_mlpg", "window_matrices", "window_solve"]


class RunningScale:
    """Per-dimension running mean and variance of frames ``(n, D)`` pushed in order, and the rescaling of each
    frame to a target variance: ``y_t = m_t + √(target / v_t) (x_t - m_t)``, with ``m_t`` the mean of frames
    ``≤ t`` and ``v_t = (Σ_{s≤t} (x_s - m_t)² + prior · target) / (t + 1 + prior)`` (Welford's update)."""

    def __init__(self, target, prior: float = 100.0):
        self.target = np.asarray(torch.as_tensor(target, dtype=torch.float64)).copy()
        self.prior = float(prior)
        self.n = 0
        self.mean = np.zeros_like(self.target)
        self.m2 = np.zeros_like(self.target)

    def update(self, xt: np.ndarray) -> None:
        self.n += 1
        d = xt - self.mean
        self.mean = self.mean + d / self.n
        self.m2 = self.m2 + d * (xt - self.mean)

    @property
    def variance(self) -> np.ndarray:
        return (self.m2 + self.prior * self.target) / (self.n + self.prior)

    def push(self, x: np.ndarray) -> np.ndarray:
        out = np.empty(x.shape)
        for i, xt in enumerate(np.asarray(x, dtype=np.float64)):
            self.update(xt)
            v = self.variance
            ratio = np.sqrt(self.target / np.where(v > 0, v, 1.0)) * (v > 0) + (v <= 0)  # 1 while nothing varies
            out[i] = self.mean + ratio * (xt - self.mean)
        return out


@lru_cache(maxsize=64)
def _matrices(n: int, windows: tuple) -> np.ndarray:
    K = len(windows)
    W = np.zeros((K, n, n))
    for k, w in enumerate(windows):
        for t in range(n):
            if t - w.left < 0 or t + w.right >= n:
                continue  # the boundary rule: a row reaching outside the window is cut
            W[k, t, t - w.left: t + w.right + 1] = w.coefficients
    return W


def window_matrices(n: int, windows: Sequence = DELTA_WINDOWS) -> np.ndarray:
    """``(K, n, n)``: the window matrices ``W_k`` of ``n`` frames (row ``t``: window ``k``'s coefficients at
    ``t - left .. t + right``; zero where that reaches outside the frames)."""
    return _matrices(int(n), tuple(as_windows(windows)))


def window_solve(mean: np.ndarray, prec: np.ndarray, windows: Sequence, fixed: Optional[np.ndarray] = None) -> np.ndarray:
    """MLPG of ``n`` frames ``mean, prec (n, K*D)`` with the first ``f`` frames fixed to ``fixed (f, D)``:
    the ``(n - f, D)`` conditional mode ``R_uu⁻¹ (r_u - R_uf c_f)``, ``R = Σ_k W_kᵀ P_k W_k``,
    ``r = Σ_k W_kᵀ P_k μ_k`` per dimension (dense; for the short windows of :class:`SlidingMLPG`)."""
    n = mean.shape[0]
    W = window_matrices(n, windows)
    K = W.shape[0]
    D = mean.shape[1] // K
    P = prec.reshape(n, K, D)
    Pk = P.transpose(1, 2, 0)  # (K, D, n)
    WtP = W.transpose(0, 2, 1)[:, None] * Pk[:, :, None, :]  # (K, D, n, n): W_kᵀ diag(p_kd)
    R = (WtP @ W[:, None]).sum(0)  # (D, n, n)
    r = (WtP @ mean.reshape(n, K, D).transpose(1, 2, 0)[..., None]).sum(0)[..., 0]  # (D, n)
    f = 0 if fixed is None else fixed.shape[0]
    if f:
        r = r[:, f:] - np.einsum("dij,jd->di", R[:, f:, :f], fixed)
    c = np.linalg.solve(R[:, f:, f:], r[..., None])[..., 0]
    return c.T


_DENSE = 256  # frames up to which a window is solved densely (beyond: the banded solver)


class SlidingMLPG:
    """Trajectory frames from per-frame MLPG statistics pushed in order (module docstring).

    ``push(mean (n, K*D), precision (n, K*D)) → (m, D)`` float64 NumPy, ``flush() → (rest, D)``. ``gv``:
    ``(gv_mean (D,), gv_precision (D,), gv_weight, iterations)`` for global variance (``None``: plain MLPG)."""

    def __init__(self, n_static: int, windows: Sequence = DELTA_WINDOWS, lag: int = 5, gv: Optional[tuple] = None,
                 prior: float = 100.0, tail=None, scale: Optional[RunningScale] = None):
        self.windows = as_windows(windows)
        self.K = len(self.windows)
        self.D = int(n_static)
        self.h = 2 * window_halfwidth(self.windows)  # the band's half-width
        self.lag = int(lag)
        self.gv = gv
        self.scale = None
        if gv is not None and gv[2] > 0:
            self.scale = scale if scale is not None else RunningScale(gv[0], prior)
        self.mean = np.zeros((0, self.K * self.D))
        self.prec = np.zeros_like(self.mean)
        self.start = 0  # absolute frame of self.mean[0]
        self.n = 0
        self.past = np.zeros((0, self.D))  # the last h plain frames given out
        self.done = 0
        self.tail = tail

    def _window(self, t: int, b: int, final: bool = False) -> np.ndarray:
        """Plain MLPG frames ``t .. b`` given the fixed past (frames ``t - h .. t - 1``)."""
        a = max(0, t - self.h)
        i, j = a - self.start, b + 1 - self.start
        k = t - a
        fixed = self.past[len(self.past) - k:] if k else None
        if j - i <= _DENSE:
            mean, prec = self.mean[i:j], self.prec[i:j]
            if self.tail is not None and not final:
                if callable(self.tail):  # statistics predicted for the frames past b
                    tm, tp = self.tail(b)
                    mean, prec = np.concatenate([mean, tm]), np.concatenate([prec, tp])
                    return window_solve(mean, prec, self.windows, fixed)[: j - i - k]
                kind, E = self.tail[0], self.tail[-1]
                if isinstance(kind, str):
                    tm, tp = np.repeat(mean[-1:], E, 0), np.repeat(prec[-1:], E, 0)
                else:
                    tm, tp = np.repeat(self.tail[0][None], E, 0), np.repeat(self.tail[1][None], E, 0)
                mean, prec = np.concatenate([mean, tm]), np.concatenate([prec, tp])
                return window_solve(mean, prec, self.windows, fixed)[: j - i - k]
            return window_solve(mean, prec, self.windows, fixed)
        # a long window (a large lag at the flush): the banded solver, the past pinned by a large precision
        from torchlip.functional import mlpg

        mean, prec = self.mean[i:j].copy(), self.prec[i:j].copy()
        if k:
            mean[:k, : self.D] = fixed
            prec[:k, : self.D] = 1e9 * max(float(prec.max()), 1e-12)
        c = mlpg(torch.from_numpy(mean)[None], torch.from_numpy(prec)[None], self.windows)[0].numpy()
        return c[k:]

    def _out(self, c: np.ndarray) -> np.ndarray:
        self.past = np.concatenate([self.past, c])[-max(self.h, 1):]
        return c if self.scale is None else self.scale.push(c)

    def _trim(self):
        drop = max(0, self.done - self.h) - self.start
        if drop > 256:
            self.mean, self.prec = self.mean[drop:], self.prec[drop:]
            self.start += drop

    def push(self, mean, precision) -> np.ndarray:
        if len(mean):
            self.mean = np.concatenate([self.mean, np.asarray(mean, dtype=np.float64)])
            self.prec = np.concatenate([self.prec, np.asarray(precision, dtype=np.float64)])
            self.n += len(mean)
        out = []
        while self.done + self.lag < self.n:
            t = self.done
            out.append(self._out(self._window(t, t + self.lag)[:1]))
            self.done += 1
        self._trim()
        return np.concatenate(out) if out else np.zeros((0, self.D))

    def flush(self) -> np.ndarray:
        if self.done >= self.n:
            return np.zeros((0, self.D))
        if self.done == 0:  # the whole utterance in view: the offline generation
            from torchlip.functional import mlpg, mlpg_gv

            m, p = torch.from_numpy(self.mean)[None], torch.from_numpy(self.prec)[None]
            if self.scale is not None:
                gm, gp, w, it = self.gv
                c = mlpg_gv(m, p, gm, gp, self.windows, gv_weight=w, iterations=it)[0]
            else:
                c = mlpg(m, p, self.windows)[0]
            self.done = self.n
            return c.double().numpy()
        c = self._window(self.done, self.n - 1, final=True)
        self.done = self.n
        return self._out(c)


def sliding_mlpg(mean: Tensor, precision: Tensor, lag: int, windows: Sequence = DELTA_WINDOWS,
                 gv: Optional[tuple] = None, tail=None) -> Tensor:
    """``(T, D)``: the frames :class:`SlidingMLPG` gives for statistics ``(T, K*D)`` pushed at once and flushed."""
    D = mean.shape[-1] // len(as_windows(windows))
    s = SlidingMLPG(D, windows, lag, gv, tail=tail)
    m, p = np.asarray(mean, dtype=np.float64), np.asarray(precision, dtype=np.float64)
    return torch.from_numpy(np.concatenate([s.push(m, p), s.flush()]))
