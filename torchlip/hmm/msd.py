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
from torchlip.hmm.emissions import GaussianMixturePool, sequence_gmm_log_likelihood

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

    def forward(self, observations: Tensor, voiced: Optional[Tensor] = None, *, return_components: bool = False,
                states: Optional[Tensor] = None):
        """``observations (..., D)`` (NaN = unvoiced, or ``voiced (...)``) ``-> (..., S)`` [, ``(..., S, M)``].

        With ``states (B, S)`` each sequence is scored on its own pool entries only, ``(B, T, S)``
        [, ``(B, T, S, M)``] (see :meth:`GaussianMixturePool.forward`).
        """
        if observations.shape[-1] != self.dim:
            raise ValueError(f"observations: expected feature dimension {self.dim}, got {observations.shape[-1]}")
        states = self.check_states(observations, states)
        x, voiced = split_voicing(observations, voiced)
        if states is None:
            return msd_log_likelihood(
                x, voiced, self.means, self.log_variances, self.log_weights, self.log_space_weights,
                return_components=return_components,
            )
        # msd_log_likelihood's combination, each sequence on its own entries
        x = torch.where(voiced[..., None], x, x.new_zeros(()))
        gmm, comp = sequence_gmm_log_likelihood(x, self.means, self.log_variances, self.log_weights, states,
                                                return_components=True)
        lw = torch.log_softmax(self.log_space_weights, -1)[states][:, None]  # (B, 1, S, 2)
        v = voiced[..., None]
        out = torch.where(v, gmm + lw[..., 0], lw[..., 1])
        if not return_components:
            return out
        return out, torch.where(v[..., None], comp + lw[..., :1], comp.new_full((), float("-inf")))

    @torch.no_grad()
    def flat_start(self, mean: Tensor, variance: Tensor, *, floor_fraction: float = 0.01, voiced_fraction: float = 0.5) -> None:
        super().flat_start(mean, variance, floor_fraction=floor_fraction)
        if not 0.0 < voiced_fraction < 1.0:
            raise ValueError(f"voiced_fraction: must be in (0, 1), got {voiced_fraction}")
        w = torch.tensor([voiced_fraction, 1 - voiced_fraction], dtype=self.means.dtype).log()
        self.log_space_weights.copy_(w.expand_as(self.log_space_weights))
