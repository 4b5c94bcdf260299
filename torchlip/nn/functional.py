r"""Pure tensor functions of the neural lip model: masks, input normalisation, the MLPG head's statistics,
the losses (the maths of each in its docstring; ``B`` utterances, ``T`` frames, ``D`` static features,
``K`` windows)."""

from __future__ import annotations

import torch
from torch import Tensor

from torchlip.functional.trajectory import trajectory_log_likelihood

__all__ = ["MLPG_ENGINE", "length_mask", "normalize_inputs", "head_statistics", "mge_loss", "correlation_loss",
           "trajectory_nll"]

# The banded solver engine of every MLPG call here: block cyclic reduction in plain tensor ops. The compiled
# CPU sweep is faster per call, but once its OpenMP thread pool has started, the pool's threads compete with
# torch's own for the cores and the network's forward/backward passes slow down several-fold; the per-batch
# systems of this model are small, so the tensor engine costs little and keeps everything in torch.
MLPG_ENGINE = "cr"


def length_mask(lengths: Tensor, T: int) -> Tensor:
    """``(B,)`` integer lengths → ``(B, T)`` bool, True for ``t < lengths[b]``."""
    return torch.arange(T, device=lengths.device)[None, :] < lengths[:, None]


def normalize_inputs(speech: Tensor, lf0: Tensor, voiced: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Network input ``(B, T, S + 2F)`` from ``speech (B, T, S)``, ``lf0 (B, T, F)``, ``voiced (B, T, F)`` bool
    (``S = 39``, ``F = 3`` for the default front end).

    ``mean``, ``std`` ``(S + F,)``: statistics of ``[speech | lf0]`` (log-F0 over voiced frames). Output
    ``[(speech - m) / s | voiced ? (lf0 - m) / s : 0 | voiced]``.
    """
    S = speech.shape[-1]
    v = voiced.to(speech.dtype)
    sp = (speech - mean[:S]) / std[:S]
    f0 = torch.where(voiced, (lf0 - mean[S:]) / std[S:], torch.zeros_like(lf0))
    return torch.cat([sp, f0, v], dim=-1)


def head_statistics(z_mean: Tensor, z_logprec: Tensor, out_mean: Tensor, out_std: Tensor, bound: float):
    """Per-frame Gaussian statistics in the data's units from normalised head outputs ``(B, T, K·D)``.

    ``mean = out_mean + out_std · z_mean``; ``precision = exp(bound · tanh(z_logprec / bound)) / out_std²``.
    """
    mean = out_mean + out_std * z_mean
    log_prec = bound * torch.tanh(z_logprec / bound)
    return mean, torch.exp(log_prec) / out_std.pow(2)


def mge_loss(c: Tensor, y: Tensor, valid: Tensor, scale: Tensor) -> Tensor:
    """``mean over valid (b, t) and d of ((c - y) / scale)²``; ``c, y (B, T, D)``, ``valid (B, T)``, ``scale (D,)``."""
    w = valid.to(c.dtype)[..., None]
    err = torch.where(valid[..., None], (c - y) / scale, torch.zeros_like(c))
    return (err.pow(2) * w).sum() / (w.sum() * c.shape[-1]).clamp_min(1.0)


def correlation_loss(c: Tensor, y: Tensor, valid: Tensor, eps: float = 1e-6) -> Tensor:
    """``mean over (b, d) of 1 - r_bd``: Pearson's r between ``c[b, :, d]`` and ``y[b, :, d]`` over the valid
    frames of utterance ``b`` (``c, y (B, T, D)``, ``valid (B, T)``), i.e. how well each utterance's shape is
    followed whatever its offset and scale. ``r = Σ c̃ ỹ / sqrt(Σ c̃² Σ ỹ² + eps)`` with ``c̃, ỹ`` centred on
    the valid frames; utterances with fewer than 2 valid frames are left out (0 when none is left)."""
    w = valid.to(c.dtype)[..., None]  # (B, T, 1)
    n = w.sum(1, keepdim=True)  # (B, 1, 1)
    keep = n[:, 0, 0] >= 2
    if not bool(keep.any()):
        return c.sum() * 0.0
    cm = (c * w).sum(1, keepdim=True) / n.clamp_min(1.0)
    ym = (y * w).sum(1, keepdim=True) / n.clamp_min(1.0)
    ct = torch.where(valid[..., None], c - cm, torch.zeros_like(c))
    yt = torch.where(valid[..., None], y - ym, torch.zeros_like(y))
    r = (ct * yt).sum(1) / ((ct.pow(2).sum(1) * yt.pow(2).sum(1)) + eps).sqrt()  # (B, D)
    return (1.0 - r[keep]).mean()


def trajectory_nll(y: Tensor, mean: Tensor, precision: Tensor, valid: Tensor, scale: Tensor, windows) -> Tensor:
    """Negative trajectory log-likelihood of ``y (B, T, D)`` per valid frame and dimension, in units of ``scale``.

    ``valid (B, T)`` marks the frames that exist (padding and frames without lip data are cut out of the
    trajectory model, see :func:`torchlip.functional.mlpg`). Measuring ``y`` in units of ``scale (D,)`` adds
    ``N log scale_d`` to the log-likelihood of each sequence (the Jacobian), which makes the value comparable
    across corpora and with the MGE loss.
    """
    y = torch.where(valid[..., None], y, torch.zeros_like(y))
    ll = trajectory_log_likelihood(y, mean, precision, windows, mask=valid, engine=MLPG_ENGINE)  # (B,)
    n = valid.sum().to(y.dtype)
    ll = ll.sum() + n * scale.log().sum()
    return -ll / (n * y.shape[-1]).clamp_min(1.0)
