r"""The trajectory-HMM likelihood (Zen, Tokuda & Kitamura 2007): the density of static trajectories ``c`` under
the Gaussian of MLPG, ``c ~ N(c̄, R^{-1})`` with ``R = W^T P W`` and ``c̄ = R^{-1} W^T P mu``, with closed-form
gradients. Layout, windows and the boundary / MSD rule are those of :mod:`torchlip.functional.paramgen`.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from torchlip.functional._mlpg_system import _check_tensor, _Inputs, _System
from torchlip.windows import DELTA_WINDOWS

__all__ = ["trajectory_log_likelihood"]

_LOG_2PI = math.log(2.0 * math.pi)


class _TrajectoryLLFunction(torch.autograd.Function):
    r"""``log N(c; c̄, R^{-1})`` per batch element, with closed-form gradients (envelope theorem):

    ``dLL/dc = -W^T P (W c - mu)``, ``dLL/dmu = P W (c - c̄)``,
    ``dLL/dp_k[t] = -1/2 [(W_k c - mu_k)^2 - (W_k c̄ - mu_k)^2][t] + 1/2 (W_k R^{-1} W_k^T)[t, t]``;
    the last term needs only the band of ``R^{-1}`` (selected inversion of the same factor).
    """

    @staticmethod
    def forward(ctx, c, mean, precision, inp):
        sys_ = _System(inp)
        cbar = sys_.solution()
        cn = c.detach().to(torch.float64) * sys_.valid
        q = sys_.quad(cn) - sys_.quad(cbar)
        n_valid = sys_.valid.sum(1).to(torch.float64)
        ll = -0.5 * q + 0.5 * sys_.logdet() - 0.5 * n_valid * _LOG_2PI  # (B, D)
        ctx.sys, ctx.c, ctx.cbar = sys_, cn, cbar
        return ll.sum(-1).to(inp.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_ll):
        sys_, c, cbar = ctx.sys, ctx.c, ctx.cbar
        g = grad_ll.to(torch.float64)[:, None, None, None]  # (B, 1, 1, 1)
        dt = grad_ll.dtype
        wc, wcb = sys_.W(c), sys_.W(cbar)
        grad_c = grad_mean = grad_prec = None
        if ctx.needs_input_grad[0]:
            gc = -sys_.WT(sys_.pe * (wc - sys_.mu)) * sys_.valid
            grad_c = (gc * g[..., 0]).to(dt)
        if ctx.needs_input_grad[1]:
            grad_mean = (sys_.pe * (wc - wcb) * g).flatten(-2).to(dt)
        if ctx.needs_input_grad[2]:
            wsw = _diag_w_s_wt(sys_, sys_.inverse_band())
            gp = (-0.5 * ((wc - sys_.mu) ** 2 - (wcb - sys_.mu) ** 2) + 0.5 * wsw) * sys_.ok
            grad_prec = (gp * g).flatten(-2).to(dt)
        return grad_c, grad_mean, grad_prec, None


def _diag_w_s_wt(sys_: _System, s_band: torch.Tensor) -> torch.Tensor:
    """``(W_k S W_k^T)[t, t] = sum_{s1, s2} w_k[s1] w_k[s2] S[t+s1, t+s2]`` from the band of ``S``.

    ``s_band (B, p+1, T, D)`` with ``s_band[b, o, u, d] = S[u, u+o]`` -> ``(B, T, K, D)``.
    """
    h = sys_.h
    J = 2 * h + 1
    w_ = s_band.shape[1]
    # S[t + s1, t + s1 + o] for every shift s1 = j - h and offset o, zero outside the sequence.
    shifted = torch.nn.functional.pad(s_band.transpose(1, 2), (0, 0, 0, 0, h, h)).unfold(1, J, 1)  # (B,T,w,D,J)
    coef = sys_.coef
    pair = torch.zeros(sys_.K, J, w_, dtype=torch.float64, device=coef.device)
    for j in range(J):
        for o in range(w_):
            if j + o < J:
                pair[:, j, o] = coef[:, j] * coef[:, j + o] * (1.0 if o == 0 else 2.0)
    return torch.einsum("btodj,kjo->btkd", shifted, pair)


def trajectory_log_likelihood(
    c: torch.Tensor,
    mean: torch.Tensor,
    precision: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    engine: str | None = None,
) -> torch.Tensor:
    r"""Trajectory-HMM log-likelihood (Zen, Tokuda & Kitamura 2007) of static trajectories ``c``.

    The static features are modelled as ``c ~ N(c̄, R^{-1})`` with ``R = W^T P W``, ``c̄ = R^{-1} W^T P mu``:

    .. math:: \log p(c) = -\tfrac12 (c - \bar c)^\top R (c - \bar c) + \tfrac12 \log\det R - \tfrac{N}{2}\log 2\pi

    i.e. ``log N(Wc; mu, P^{-1})`` renormalised over ``c`` (a proper density in ``c``). ``log det R`` comes from
    the same banded factor as MLPG. Summed over the existing frames and dimensions of each sequence.

    Args:
        c: ``(B, T, D)`` (or ``(T, D)``) trajectories.
        mean, precision, windows, lengths, mask, engine: as for :func:`mlpg`.

    Returns:
        ``(B,)`` (or scalar) log-likelihoods; differentiable w.r.t. ``c``, ``mean`` and ``precision``.
    """
    inp = _Inputs(mean, precision, windows, lengths, mask, engine=engine)
    c = _check_tensor(c, "c")
    if inp.unbatched:
        c = c.unsqueeze(0)
    if tuple(c.shape) != (inp.B, inp.T, inp.D):
        raise ValueError(f"c: expected shape {(inp.B, inp.T, inp.D)}, got {tuple(c.shape)}")
    if not bool(torch.isfinite(c[inp.valid]).all()):
        raise ValueError("c: contains NaN or Inf")
    out = _TrajectoryLLFunction.apply(c.to(inp.dtype), inp.mean.flatten(-2), inp.precision.flatten(-2), inp)
    return out.squeeze(0) if inp.unbatched else out
