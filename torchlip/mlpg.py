"""MLPG as ``nn.Module`` layers: configuration (windows, GV statistics) held here, maths in
:mod:`torchlip.functional.paramgen`."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from torchlip.functional.paramgen import mlpg, mlpg_gv, trajectory_log_likelihood
from torchlip.windows import DELTA_WINDOWS, as_windows

__all__ = ["MLPG", "MLPGWithGV"]


class MLPG(nn.Module):
    """Differentiable maximum-likelihood parameter generation layer.

    ``forward(mean (B, T, K*D), precision, lengths=None, mask=None) -> (B, T, D)``; see
    :func:`torchlip.functional.mlpg`. Gradients flow to ``mean`` and ``precision``, so a network can
    predict per-frame statistics of static + dynamic features and be trained through the smoothing.
    """

    def __init__(self, windows: Sequence = DELTA_WINDOWS):
        super().__init__()
        self.windows = as_windows(windows)

    @property
    def num_windows(self) -> int:
        return len(self.windows)

    def forward(self, mean, precision, lengths=None, mask=None):
        return mlpg(mean, precision, self.windows, lengths=lengths, mask=mask)

    def log_likelihood(self, c, mean, precision, lengths=None, mask=None):
        """Trajectory-HMM log-likelihood of ``c`` (see :func:`torchlip.functional.trajectory_log_likelihood`)."""
        return trajectory_log_likelihood(c, mean, precision, self.windows, lengths=lengths, mask=mask)

    def extra_repr(self) -> str:
        return f"windows={[tuple(w) for w in self.windows]}"


class MLPGWithGV(MLPG):
    """MLPG with global-variance compensation (Toda & Tokuda 2007) at inference time.

    Args:
        gv_mean: ``(D,)`` target per-dimension variances of the static trajectory (e.g. the mean over
            training utterances of each utterance's variance).
        gv_variance: ``(D,)`` variance of those variances.
        windows, gv_weight, iterations: see :func:`torchlip.functional.mlpg_gv`.

    In training mode (``self.training``) it behaves as plain, differentiable :class:`MLPG`; in eval mode it
    runs the GV refinement (which is not differentiable).
    """

    def __init__(self, gv_mean, gv_variance, windows: Sequence = DELTA_WINDOWS, gv_weight: float = 1.0,
                 iterations: int = 20):
        super().__init__(windows)
        gv_mean = torch.as_tensor(gv_mean, dtype=torch.float64)
        gv_variance = torch.as_tensor(gv_variance, dtype=torch.float64)
        if gv_mean.dim() != 1 or gv_variance.shape != gv_mean.shape:
            raise ValueError("gv_mean, gv_variance: expected two (D,) tensors of the same shape")
        if bool((gv_mean <= 0).any()) or bool((gv_variance <= 0).any()):
            raise ValueError("gv_mean and gv_variance must be positive")
        self.register_buffer("gv_mean", gv_mean)
        self.register_buffer("gv_variance", gv_variance)
        self.gv_weight = float(gv_weight)
        self.iterations = int(iterations)

    def forward(self, mean, precision, lengths=None, mask=None):
        if self.training:
            return super().forward(mean, precision, lengths, mask)
        return mlpg_gv(mean, precision, self.gv_mean, 1.0 / self.gv_variance, self.windows, lengths=lengths,
                         mask=mask, gv_weight=self.gv_weight, iterations=self.iterations)
