"""Mean/variance normalisation of feature sequences, per utterance or with statistics fitted per speaker.

``y = (x - mu) / sigma`` per feature dimension, with ``mu``, ``sigma`` over the valid frames
(``mask``) only; ``sigma`` is floored at ``eps`` so constant dimensions give 0, never NaN.
"""

from __future__ import annotations

from typing import Optional

import torch

__all__ = ["masked_moments", "mean_variance_normalize", "MeanVarianceNorm"]


def masked_moments(x: torch.Tensor, mask: Optional[torch.Tensor] = None, dim: int = -2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Count, mean and (biased) variance over ``dim`` of ``x`` ``(..., T, D)``.

    Args:
        mask: ``(..., T)`` bool, True for frames that count; ``None``: all frames.
    Returns:
        ``(n (..., 1, 1), mean (..., 1, D), var (..., 1, D))`` with ``dim`` kept (size 1).
    """
    x = x.movedim(dim, -2)
    m = torch.ones(x.shape[:-1], dtype=x.dtype, device=x.device) if mask is None else mask.to(x.dtype)
    m = m[..., None]
    n = m.sum(-2, keepdim=True)
    xs = torch.where(m > 0, x, torch.zeros_like(x))
    mean = xs.sum(-2, keepdim=True) / n.clamp_min(1)
    var = (torch.where(m > 0, x - mean, torch.zeros_like(x)).pow(2)).sum(-2, keepdim=True) / n.clamp_min(1)
    return n.movedim(-2, dim), mean.movedim(-2, dim), var.movedim(-2, dim)


def mean_variance_normalize(x: torch.Tensor, mask: Optional[torch.Tensor] = None, dim: int = -2, eps: float = 1e-8) -> torch.Tensor:
    """Per-sequence normalisation ``(x - mean) / max(std, eps)`` of ``x`` ``(..., T, D)`` over ``dim``.

    Statistics come from the frames where ``mask`` ``(..., T)`` is True; all frames are transformed.
    """
    _, mean, var = masked_moments(x, mask, dim)
    return (x - mean) / var.sqrt().clamp_min(eps)


class MeanVarianceNorm(torch.nn.Module):
    """Feature normalisation with fitted (e.g. per-speaker) or per-utterance statistics.

    * ``per_utterance=True``: ``forward(x, mask)`` is :func:`mean_variance_normalize`.
    * otherwise call :meth:`fit` on one or more ``(..., T, D)`` batches (statistics accumulate across calls,
      so a whole speaker can be streamed), then ``forward(x) = (x - mean) / std`` with the buffers
      ``count``, ``mean``, ``std`` (saved in the state dict).  :meth:`inverse` undoes it.
    """

    def __init__(self, dim: int, per_utterance: bool = False, eps: float = 1e-8):
        super().__init__()
        self.per_utterance = per_utterance
        self.eps = eps
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("_sum", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("_sumsq", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, x: torch.Tensor, mask: Optional[torch.Tensor] = None) -> "MeanVarianceNorm":
        """Accumulate statistics of ``x`` ``(..., T, D)`` over all frames (where ``mask`` ``(..., T)``)."""
        if x.shape[-1] != self._sum.shape[0]:
            raise ValueError(f"MeanVarianceNorm.fit: expected {self._sum.shape[0]} features, got {x.shape[-1]}")
        xd = x.detach().to(torch.float64).reshape(-1, x.shape[-1])
        if mask is not None:
            xd = xd[mask.reshape(-1).bool()]
        self.count += xd.shape[0]
        self._sum += xd.sum(0)
        self._sumsq += xd.pow(2).sum(0)
        if self.count > 0:
            mean = self._sum / self.count
            var = (self._sumsq / self.count - mean.pow(2)).clamp_min(0)
            self.mean.copy_(mean)
            self.std.copy_(var.sqrt().clamp_min(self.eps))
        return self

    def forward(self, x: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        if self.per_utterance:
            return mean_variance_normalize(x, mask, -2, self.eps)
        if self.count == 0:
            raise RuntimeError("MeanVarianceNorm: call fit() first (or use per_utterance=True)")
        return (x - self.mean.to(x)) / self.std.to(x)

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.std.to(y) + self.mean.to(y)
