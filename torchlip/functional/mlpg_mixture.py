r"""MLPG for Gaussian-mixture outputs by EM over the component posteriors (Tokuda et al. 2000, case 3; the
seed's §5.2): one MLPG solve per M-step with the posterior-weighted statistics. Layout, windows and the
boundary / MSD rule are those of :mod:`torchlip.functional.paramgen`.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from torchlip.functional._mlpg_system import _check_tensor, _Inputs, _System
from torchlip.windows import DELTA_WINDOWS, as_windows

__all__ = ["mlpg_em"]

_LOG_2PI = math.log(2.0 * math.pi)


def _mixture_frame_loglik(sys_o: torch.Tensor, means, precs, ok, log_w):
    """``log w_m + log N(o_t; mu_m, P_m^{-1})`` over the used rows: ``(B, T, M)``.

    ``sys_o``: ``(B, T, K, D)`` observation ``W c``; ``means``/``precs``: ``(B, T, M, K, D)``; ``ok``:
    ``(B, T, K, D)`` rows used. Rows with zero precision contribute nothing.
    """
    use = ok.unsqueeze(2) & (precs > 0)
    e = sys_o.unsqueeze(2) - means
    safe_p = torch.where(use, precs, torch.ones_like(precs))
    term = torch.where(use, safe_p.log() - _LOG_2PI - safe_p * e * e, torch.zeros_like(precs))
    return log_w + 0.5 * term.sum((-1, -2))


@torch.no_grad()
def mlpg_em(
    log_weights: torch.Tensor,
    means: torch.Tensor,
    precisions: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    max_iterations: int = 50,
    tolerance: float = 1e-8,
    init: str = "weights",
    return_statistics: bool = False,
) -> tuple:
    r"""MLPG for Gaussian-mixture outputs by EM (the seed's §5.2; Tokuda et al. 2000).

    Maximises ``L(c) = sum_t log sum_m w_tm N((Wc)_t; mu_tm, P_tm^{-1})`` by alternating

    * E-step: component posteriors ``gamma_tm ∝ w_tm N((Wc)_t; mu_tm, P_tm^{-1})``;
    * M-step: one MLPG solve with the posterior-weighted statistics
      ``P̄_t = sum_m gamma_tm P_tm`` and ``P̄_t mū_t = sum_m gamma_tm P_tm mu_tm``.

    Each iteration cannot decrease ``L`` (EM), and it stops when the gain per frame falls below ``tolerance``.

    Args:
        log_weights: ``(B, T, M)`` log mixture weights per frame (need not be normalised).
        means, precisions: ``(B, T, M, K*D)``; ``precisions`` may broadcast.
        windows, lengths, mask: as for :func:`mlpg`.
        init: ``"weights"`` (start from the prior weights) or ``"max"`` (start from the heaviest component).
        return_statistics: also return the single-Gaussian statistics at the solution.

    Returns:
        ``(c (B, T, D), history (I, B))``: the trajectory and ``L`` after every iteration (non-decreasing);
        with ``return_statistics``, a third item ``(mean (B, T, K*D), precision (B, T, K*D))``: ``mū_t``, ``P̄_t``
        of the posteriors ``gamma_tm`` at the returned ``c`` (the boundary/MSD rule applied as in the
        iterations), so that ``mlpg(mean, precision) == c`` and a caller can go on from them, e.g. with
        :func:`mlpg_gv`, without recomputing the posteriors.
    """
    means = _check_tensor(means, "means")
    log_weights = _check_tensor(log_weights, "log_weights")
    if means.dim() != 4:
        raise ValueError(f"means: expected (B, T, M, K*D), got shape {tuple(means.shape)}")
    B, T, M, KD = means.shape
    if tuple(log_weights.shape) != (B, T, M):
        raise ValueError(f"log_weights: expected shape {(B, T, M)}, got {tuple(log_weights.shape)}")
    if torch.isnan(log_weights).any():
        raise ValueError("log_weights: contains NaN")
    try:
        precisions = _check_tensor(precisions, "precisions").expand(B, T, M, KD)
    except RuntimeError:
        raise ValueError(f"precisions: cannot broadcast to {(B, T, M, KD)}") from None
    if init not in ("weights", "max"):
        raise ValueError(f"init: expected 'weights' or 'max', got {init!r}")
    dtype = means.dtype
    windows = as_windows(windows)
    K = len(windows)
    if KD % K:
        raise ValueError(f"means: last dimension {KD} is not a multiple of the {K} windows")
    D = KD // K
    f64 = torch.float64
    mu = means.to(f64).reshape(B, T, M, K, D)
    pr = precisions.to(f64).reshape(B, T, M, K, D)
    lw = log_weights.to(f64)
    if bool((pr < 0).any()) or not bool(torch.isfinite(pr).all()):
        raise ValueError("precisions: must be finite and non-negative")
    if not bool(torch.isfinite(mu).all()):
        raise ValueError("means: contains NaN or Inf")
    if init == "weights":
        gamma = torch.softmax(lw, dim=-1)
    else:
        gamma = torch.nn.functional.one_hot(lw.argmax(-1), M).to(f64)

    history = []
    c = None
    n_frames = None
    prev = None
    for _ in range(max_iterations):
        g = gamma[..., None, None]
        p_bar = (g * pr).sum(2)
        pm = (g * pr * mu).sum(2)
        mu_bar = torch.where(p_bar > 0, pm / torch.where(p_bar > 0, p_bar, torch.ones_like(p_bar)), 0.0)
        inp = _Inputs(mu_bar.reshape(B, T, KD), p_bar.reshape(B, T, KD), windows, lengths, mask)
        sys_ = _System(inp, check_finite=False, keep_factor=False)
        cn = sys_.solution()
        o = sys_.W(cn)
        ll_tm = _mixture_frame_loglik(o, mu, pr, sys_.ok, lw - torch.logsumexp(lw, -1, keepdim=True))
        frame_valid = inp.valid.any(-1)  # (B, T)
        L = (torch.logsumexp(ll_tm, -1) * frame_valid).sum(-1)
        if n_frames is None:
            n_frames = frame_valid.sum(-1).clamp_min(1).to(f64)
        if prev is not None and bool((L < prev).any()):
            # An EM step never decreases L in exact arithmetic; keep the better trajectory on round-off.
            cn = torch.where((L < prev)[:, None, None], c, cn)
            L = torch.maximum(L, prev)
        c = cn
        history.append(L)
        gamma = torch.softmax(ll_tm, dim=-1)
        if prev is not None and bool((((L - prev) / n_frames) < tolerance).all()):
            break
        prev = L
    if not return_statistics:
        return c.to(dtype), torch.stack(history).to(dtype)
    # the E-step at the returned trajectory (c may be the previous iterate where round-off was kept out)
    ll_tm = _mixture_frame_loglik(sys_.W(c), mu, pr, sys_.ok, lw - torch.logsumexp(lw, -1, keepdim=True))
    g = torch.softmax(ll_tm, dim=-1)[..., None, None]
    p_bar = (g * pr).sum(2)
    mu_bar = torch.where(p_bar > 0, (g * pr * mu).sum(2) / torch.where(p_bar > 0, p_bar, torch.ones_like(p_bar)), 0.0)
    stats = (mu_bar.reshape(B, T, KD).to(dtype), p_bar.reshape(B, T, KD).to(dtype))
    return c.to(dtype), torch.stack(history).to(dtype), stats
