"""Fusion of the trajectories of several lip models (pure tensor functions).

Each member model ``k`` generates a trajectory ``y_k (T, D)`` for the same utterance. Their weighted mean

    ȳ_t = Σ_k w_k y_{k,t},        w_k ≥ 0,  Σ_k w_k = 1,

keeps what the members agree on and averages out what they do not: with errors of correlation ρ between two
equally good members, the mean's error variance is (1 + ρ) / 2 of one member's. The same averaging also shrinks
the movement itself wherever the members disagree about its timing, so the spread of ȳ (its standard deviation
over the utterance, per lip dimension) is smaller than theirs. ``spread = "members"`` restores it, as global
variance does for a single model's over-smoothed trajectory:

    s_d = Σ_k w_k std_t(y_{k,·,d}),     y_t,d = m_d + (ȳ_t,d − m_d) · s_d / std_t(ȳ_{·,d}),     m_d = mean_t ȳ_{·,d},

an affine map per dimension that leaves the mean and the shape (and so Pearson's r with any reference) of ȳ
unchanged and gives it the members' weighted spread. ``spread = "target"`` applies the same map with a given
``s_d`` instead — with ``s_d = sqrt(GV_d)``, the square root of the mean over training utterances of each
utterance's variance of dimension ``d`` (the global variance), it is the variance-scaling form of global
variance compensation: every utterance moves as much as the training utterances did on average. A dimension
that does not move (std 0) is left as it is.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor

__all__ = ["fuse_trajectories"]


def fuse_trajectories(trajectories: Tensor, weights: Optional[Sequence[float] | Tensor] = None,
                      spread: str = "members", target_std: Optional[Sequence[float] | Tensor] = None) -> Tensor:
    """Fuse member trajectories ``(K, T, D)`` into one ``(T, D)`` (see the module docstring).

    ``weights``: ``(K,)`` non-negative, normalised here (``None``: equal). ``spread``: ``"members"`` (restore the
    members' weighted standard deviation over ``T``), ``"target"`` (scale to ``target_std (D,)``, positive) or
    ``"none"`` (the weighted mean as it is). Differentiable.
    """
    if trajectories.dim() != 3:
        raise ValueError(f"trajectories: expected (K, T, D), got {tuple(trajectories.shape)}")
    K, T, D = trajectories.shape
    if K < 1 or T < 1:
        raise ValueError(f"trajectories: expected at least one member and one frame, got {tuple(trajectories.shape)}")
    if spread not in ("members", "target", "none"):
        raise ValueError(f"spread: expected 'members', 'target' or 'none', got {spread!r}")
    if (target_std is None) != (spread != "target"):
        raise ValueError("target_std: give it with spread = 'target' (and only then)")
    y = trajectories
    w = (torch.full((K,), 1.0 / K, dtype=y.dtype, device=y.device) if weights is None
         else torch.as_tensor(weights, dtype=y.dtype, device=y.device))
    if w.shape != (K,) or bool((w < 0).any()) or not bool(w.sum() > 0) or not bool(torch.isfinite(w).all()):
        raise ValueError(f"weights: expected {K} non-negative finite weights with a positive sum, got {w.tolist()}")
    w = w / w.sum()
    if spread == "target":
        target = torch.as_tensor(target_std, dtype=y.dtype, device=y.device)
        if target.shape != (D,) or not bool(torch.isfinite(target).all()) or bool((target <= 0).any()):
            raise ValueError(f"target_std: expected {D} positive finite values, got {target.flatten().tolist()}")
    mean = torch.einsum("k,ktd->td", w, y)  # (T, D)
    if spread == "none" or T < 2:
        return mean
    if spread == "members":
        target = torch.einsum("k,kd->d", w, y.std(dim=1, unbiased=False))  # (D,)
    centre = mean.mean(dim=0, keepdim=True)  # (1, D)
    own = mean.std(dim=0, unbiased=False)  # (D,)
    moving = own > torch.finfo(y.dtype).eps * (1.0 + centre.abs()[0])
    scale = torch.where(moving, target / torch.where(moving, own, torch.ones_like(own)), torch.ones_like(own))
    return centre + (mean - centre) * scale
