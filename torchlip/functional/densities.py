"""Emission densities of HMM states: pools of diagonal-covariance Gaussian mixtures and multi-space
distributions (MSD; Tokuda et al. 2002), as log densities ``log b_j(o_t)`` for :mod:`torchlip.functional.hmm`.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["diag_gmm_log_likelihood", "msd_log_likelihood"]

_NEG_INF = float("-inf")

_LOG_2PI = 1.8378770664093453


def diag_gmm_log_likelihood(
    observations: Tensor,
    means: Tensor,
    log_variances: Tensor,
    log_weights: Tensor,
    *,
    return_components: bool = False,
):
    """Log densities of a pool of diagonal-covariance Gaussian mixtures, computed as matrix products.

    ``log b_j(o) = logsumexp_m [log c_jm + log N(o; mu_jm, diag(sigma^2_jm))]`` with
    ``log N = -1/2 [D log 2 pi + sum_d log sigma^2 + sum_d o_d^2 / sigma^2 - 2 o_d mu_d / sigma^2 + mu_d^2 / sigma^2]``:
    the quadratic form is expanded so that all ``S * M`` components (weights and normalisers included) are two
    ``(N, D) @ (D, S M)`` products (of ``o^2`` and of ``o``) added to the constants.
    Observations and means are first centred on the mean of the means (less cancellation in float32).

    Shapes: ``observations (..., D)``, ``means (S, M, D)``, ``log_variances (S, M, D)``, ``log_weights (S, M)``
    (normalised here with ``log_softmax`` over ``M``; ``-inf`` marks an unused component).
    Returns ``(..., S)``, and with ``return_components`` also the per-component terms
    ``log c_jm + log N_jm(o)`` of shape ``(..., S, M)`` (a transposed view of ``(..., M, S)`` storage).
    """
    S, M, D = means.shape
    if observations.shape[-1] != D:
        raise ValueError(f"observations: expected feature dimension {D}, got {observations.shape[-1]}")
    lead = observations.shape[:-1]
    x = observations.reshape(-1, D)
    centre = means.detach().reshape(-1, D).mean(0)
    x = x - centre
    # component-major layout (N, M, S): the reduction over M then runs on contiguous (N, S) slices
    mu = (means - centre).transpose(0, 1)  # (M, S, D)
    lv = log_variances.transpose(0, 1)
    prec = torch.exp(-lv)
    # log c_jm + log N_jm(o) = const_jm + o^2 . (-prec_jm / 2) + o . (mu_jm prec_jm) for every component
    const = (
        torch.log_softmax(log_weights, -1).t()
        - 0.5 * (D * _LOG_2PI + lv.sum(-1) + (mu * mu * prec).sum(-1))
    )  # (M, S)
    # two products added to the constants (no (N, 2 D + 1) feature copy)
    comp = torch.addmm(const.reshape(1, M * S), x * x, (-0.5 * prec).reshape(M * S, D).t())
    comp = torch.addmm(comp, x, (mu * prec).reshape(M * S, D).t()).reshape(-1, M, S)  # (N, M, S)
    if M <= 4:
        out = comp[:, 0]
        for m in range(1, M):
            out = torch.logaddexp(out, comp[:, m])
    else:
        out = torch.logsumexp(comp, 1)
    out = out.reshape(*lead, S)
    comp = comp.reshape(*lead, M, S).transpose(-1, -2)  # (..., S, M) view of the (..., M, S) storage
    return (out, comp) if return_components else out


def msd_log_likelihood(
    observations: Tensor,
    voiced: Tensor,
    means: Tensor,
    log_variances: Tensor,
    log_weights: Tensor,
    log_space_weights: Tensor,
    *,
    return_components: bool = False,
):
    """Multi-space distribution (Tokuda et al. 2002) with a voiced ``D``-dim space and an unvoiced 0-dim space.

    ``log b_j(o) = log w_j,voiced + log GMM_j(o)`` for voiced frames and ``log w_j,unvoiced`` otherwise.

    Shapes: ``observations (..., D)`` (values on unvoiced frames are ignored), ``voiced (...)`` bool,
    ``means``/``log_variances (S, M, D)``, ``log_weights (S, M)``, ``log_space_weights (S, 2)``
    (``[voiced, unvoiced]``, normalised here with ``log_softmax``). Returns ``(..., S)``; with
    ``return_components`` also ``(..., S, M)`` component terms of the voiced space (``-inf`` on unvoiced frames).
    """
    x = torch.where(voiced[..., None], observations, observations.new_zeros(()))
    gmm, comp = diag_gmm_log_likelihood(x, means, log_variances, log_weights, return_components=True)
    lw = torch.log_softmax(log_space_weights, -1)
    v = voiced[..., None]
    out = torch.where(v, gmm + lw[:, 0], lw[:, 1].expand_as(gmm))
    if not return_components:
        return out
    comp = torch.where(v[..., None], comp + lw[:, 0, None], comp.new_full((), _NEG_INF))
    return out, comp
