"""Multi-space probability distributions (Tokuda et al. 2002) for F0.

Each state has a voiced space (a ``D``-dim Gaussian mixture, ``D = 1`` for one F0 stream) and an unvoiced
zero-dimensional space, with per-state space weights. Observations carry NaN on unvoiced frames, or an
explicit ``voiced`` flag.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from torch import Tensor, nn

from torchlip.functional.hmm import msd_log_likelihood
from torchlip.hmm.emissions import GaussianMixturePool

__all__ = ["MSDPool", "split_voicing"]


def split_voicing(observations: Tensor, voiced: Optional[Tensor] = None, name: str = "observations") -> Tuple[Tensor, Tensor]:
    """``(x (..., D), voiced (...) bool)`` from NaN-coded observations or an explicit flag.

    A frame is unvoiced when ``voiced`` is False, or (without ``voiced``) when all its values are NaN.
    Raises ``ValueError`` when a voiced frame has NaN/inf values or a frame is partially NaN.
    """
    nan = torch.isnan(observations)
    if voiced is None:
        voiced = ~nan.all(-1)
        if (nan.any(-1) & voiced).any():
            raise ValueError(f"{name}: frame partially NaN (unvoiced frames must be NaN in every dimension)")
    else:
        voiced = torch.as_tensor(voiced, device=observations.device)
        if voiced.dtype != torch.bool or voiced.shape != observations.shape[:-1]:
            raise ValueError(f"voiced: expected a bool tensor of shape {tuple(observations.shape[:-1])}")
    x = torch.where(voiced[..., None], observations, observations.new_zeros(()))
    if not torch.isfinite(x).all():
        raise ValueError(f"{name}: NaN or inf on a voiced frame")
    return x, voiced


class MSDPool(GaussianMixturePool):
    """``S`` MSD states: a voiced ``M``-component ``D``-dim diagonal GMM plus an unvoiced space.

    Parameters as :class:`GaussianMixturePool` plus ``log_space_weights (S, 2)`` (``[voiced, unvoiced]``).
    """

    kind = "msd"

    def __init__(self, num_states: int, num_mixtures: int = 1, dim: int = 1, *, dtype=None, device=None):
        super().__init__(num_states, num_mixtures, dim, dtype=dtype, device=device)
        self.log_space_weights = nn.Parameter(
            torch.full((num_states, 2), -math.log(2.0), dtype=self.means.dtype, device=self.means.device)
        )

    def check_observations(self, name: str, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor) or x.dim() != 3:
            raise ValueError(f"{name}: expected a tensor of shape (B, T, {self.dim})")
        if x.shape[-1] != self.dim:
            raise ValueError(f"{name}: expected feature dimension {self.dim}, got {x.shape[-1]}")
        if not x.dtype.is_floating_point:
            raise ValueError(f"{name}: expected a floating dtype, got {x.dtype}")
        split_voicing(x, name=name)
        return x

    def forward(self, observations: Tensor, voiced: Optional[Tensor] = None, *, return_components: bool = False):
        """``observations (..., D)`` (NaN = unvoiced, or ``voiced (...)``) ``-> (..., S)`` [, ``(..., S, M)``]."""
        if observations.shape[-1] != self.dim:
            raise ValueError(f"observations: expected feature dimension {self.dim}, got {observations.shape[-1]}")
        x, voiced = split_voicing(observations, voiced)
        return msd_log_likelihood(
            x, voiced, self.means, self.log_variances, self.log_weights, self.log_space_weights,
            return_components=return_components,
        )

    @torch.no_grad()
    def flat_start(self, mean: Tensor, variance: Tensor, *, floor_fraction: float = 0.01, voiced_fraction: float = 0.5) -> None:
        super().flat_start(mean, variance, floor_fraction=floor_fraction)
        if not 0.0 < voiced_fraction < 1.0:
            raise ValueError(f"voiced_fraction: must be in (0, 1), got {voiced_fraction}")
        w = torch.tensor([voiced_fraction, 1 - voiced_fraction], dtype=self.means.dtype).log()
        self.log_space_weights.copy_(w.expand_as(self.log_space_weights))
