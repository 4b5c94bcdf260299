r"""State posteriors of an ergodic HMM by fixed-lag forward-backward.

Offline (:func:`torchlip.functional.forward_backward`) the posterior of frame ``t`` reads every frame of the
utterance. With a lag of ``s`` frames it reads those up to ``b = t + s`` (or the last, if nearer):

.. math:: \gamma_t(j) \propto \alpha_t(j)\, \beta^{(b)}_t(j), \qquad
          \alpha_t(j) = b_j(o_t) \sum_i \alpha_{t-1}(i) a_{ij}, \qquad
          \beta^{(b)}_b = 1, \quad \beta^{(b)}_\tau(i) = \sum_j a_{ij} b_j(o_{\tau+1}) \beta^{(b)}_{\tau+1}(j),

in log space, ``α`` normalised per frame (which changes no posterior): the forward pass runs once, frame by
frame, and each frame's backward pass runs ``s`` steps from its own ``b`` (``O(s M²)`` per frame). With
``b`` the utterance's last frame it is the offline recursion (a free end, ``β_T = 1``): so with ``s`` at least
the utterance's length the posteriors are the offline ones (a test compares them).
"""

from __future__ import annotations

from typing import List

import numpy as np
import torch
from torch import Tensor

__all__ = ["fixed_lag_posteriors", "FixedLagPosteriors"]


def _lse(v: np.ndarray, axis: int) -> np.ndarray:
    m = v.max(axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return (m + np.log(np.exp(v - m).sum(axis=axis, keepdims=True))).squeeze(axis)


def _softmax(v: np.ndarray) -> np.ndarray:
    e = np.exp(v - v.max())
    return e / e.sum()


def fixed_lag_posteriors(log_emissions: Tensor, log_transitions: Tensor, log_initial: Tensor, lag: int) -> Tensor:
    """``(T, M)`` state posteriors of frames ``0 .. T-1`` with a lag of ``lag`` frames (module docstring), from
    ``log_emissions (T, M)``, ``log_transitions (M, M)``, ``log_initial (M,)``: what :class:`FixedLagPosteriors`
    gives frame by frame, for emissions pushed at once and flushed."""
    s = FixedLagPosteriors(log_transitions, log_initial, lag)
    e = np.asarray(torch.as_tensor(log_emissions, dtype=torch.float64))
    return torch.from_numpy(np.concatenate([s.push(e), s.flush()]))


class FixedLagPosteriors:
    """Fixed-lag posteriors of emissions pushed frame by frame: ``push(log_emissions (n, M)) → (m, M)`` the
    posteriors of the frames whose ``t + lag`` is in; ``flush() →`` the rest. NumPy float64 (frame-sized
    operations)."""

    def __init__(self, log_transitions, log_initial, lag: int):
        self.A = np.asarray(torch.as_tensor(log_transitions, dtype=torch.float64))
        self.pi = np.asarray(torch.as_tensor(log_initial, dtype=torch.float64))
        self.lag = int(lag)
        self.M = self.A.shape[0]
        self.expA = np.exp(self.A)
        self.alpha: List[np.ndarray] = []  # normalised log alpha of the frames not yet given out
        self.em: List[np.ndarray] = []  # their emissions (and those after them)
        self.last_alpha = None
        self.done = 0
        self.n = 0

    def _forward(self, e: np.ndarray):
        if self.last_alpha is None:
            a = self.pi + e
        else:  # log Σ_i exp(α_i + log a_ij) = m + log(exp(α - m) @ A), m = max α
            m = self.last_alpha.max()
            a = m + np.log(np.exp(self.last_alpha - m) @ self.expA) + e
        a = a - _lse(a, 0)
        self.last_alpha = a
        self.alpha.append(a)
        self.em.append(e)
        self.n += 1

    def _beta(self, em: List[np.ndarray]) -> np.ndarray:
        """``log β^{(b)}`` at the first frame of ``em``, whose last frame is ``b`` (``β_b = 1``)."""
        beta = np.zeros(self.M)
        for tau in range(len(em) - 1, 0, -1):
            beta = self._beta_step(em[tau], beta)
        return beta

    def _beta_step(self, e: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """``log β_τ(i) = log Σ_j a_ij exp(e_{τ+1}(j) + log β_{τ+1}(j))`` (shifted by its maximum)."""
        v = e + beta
        m = v.max()
        return m + np.log(self.expA @ np.exp(v - m))

    def _trim(self):
        drop = self.done - (self.n - len(self.em))
        if drop > 0:
            del self.em[:drop]
            del self.alpha[:drop]

    def push(self, log_emissions) -> np.ndarray:
        for e in np.asarray(log_emissions, dtype=np.float64):
            self._forward(e)
        out = []
        while self.done + self.lag < self.n:
            i = self.done - (self.n - len(self.em))
            out.append(_softmax(self.alpha[i] + self._beta(self.em[i: i + self.lag + 1])))
            self.done += 1
        self._trim()
        return np.stack(out) if out else np.zeros((0, self.M))

    def flush(self) -> np.ndarray:
        if self.done >= self.n:
            return np.zeros((0, self.M))
        # every remaining frame's b is the last frame: one backward sweep gives all of them
        i0 = self.done - (self.n - len(self.em))
        em = self.em[i0:]
        n = len(em)
        betas = [np.zeros(self.M)]
        for tau in range(n - 1, 0, -1):
            betas.append(self._beta_step(em[tau], betas[-1]))
        betas.reverse()
        out = np.stack([_softmax(self.alpha[i0 + k] + betas[k]) for k in range(n)])
        self.done = self.n
        self._trim()
        return out
