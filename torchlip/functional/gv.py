r"""Global variance (Toda & Tokuda 2007): the variance over time of each dimension of a trajectory, its Gaussian
over a training set, and parameter generation that keeps it (as HTS Engine). Layout, windows and the boundary /
MSD rule are those of :mod:`torchlip.functional.paramgen`.
"""

from __future__ import annotations

from typing import Sequence

import torch

from torchlip.functional._mlpg_system import _check_tensor, _finish, _Inputs, _System
from torchlip.windows import DELTA_WINDOWS

__all__ = ["global_variance", "gv_statistics", "mlpg_gv"]


def global_variance(c: torch.Tensor, lengths: torch.Tensor | None = None, mask: torch.Tensor | None = None):
    """Per-sequence variance over time of each dimension, ``v_d = mean_t (c_td - mean_t c_td)^2``.

    ``c (B, T, D) -> (B, D)`` over existing frames (``lengths``/``mask`` as for :func:`mlpg`).
    """
    if c.dim() != 3:
        raise ValueError(f"c: expected (B, T, D), got shape {tuple(c.shape)}")
    B, T, D = c.shape
    valid = torch.ones(B, T, D, dtype=torch.bool, device=c.device)
    if lengths is not None:
        valid &= (torch.arange(T, device=c.device)[None, :] < torch.as_tensor(lengths)[:, None])[..., None]
    if mask is not None:
        valid &= mask if mask.dim() == 3 else mask[..., None]
    w = valid.to(c.dtype)
    n = w.sum(1).clamp_min(1)
    m = (c * w).sum(1) / n
    return (((c - m[:, None]) ** 2) * w).sum(1) / n


def gv_statistics(statics: Sequence[torch.Tensor], floor: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """The global-variance Gaussian of a training set (Toda & Tokuda 2007): the mean and the variance, over
    utterances, of each utterance's variance ``v = global_variance(c)``.

    Args:
        statics: ``(T_i, D)`` static trajectories, valid frames only; utterances with fewer than two frames are
            left out.
        floor: lower bound of both results.

    Returns:
        ``(mean (D,), variance (D,))`` float64, for :func:`mlpg_gv`'s ``gv_mean`` and ``1 / variance`` as its
        ``gv_precision``. With a single utterance the spread over utterances is undefined; ``mean²`` stands in
        (a broad prior: a coefficient of variation of 1).
    """
    vs = [global_variance(torch.as_tensor(c).double()[None])[0] for c in statics if c.shape[0] >= 2]
    if not vs:
        raise ValueError("statics: no utterance with two or more frames")
    V = torch.stack(vs)  # (N, D)
    mean = V.mean(0)
    var = V.var(0, unbiased=False) if V.shape[0] > 1 else mean ** 2
    return mean.clamp_min(floor), var.clamp_min(floor)


@torch.no_grad()
def mlpg_gv(
    mean: torch.Tensor,
    precision: torch.Tensor,
    gv_mean: torch.Tensor,
    gv_precision: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    gv_weight: float = 1.0,
    iterations: int = 20,
    step: float = 0.1,
    compiled: bool | None = None,
) -> torch.Tensor:
    r"""Parameter generation considering global variance (Toda & Tokuda 2007), as in HTS Engine.

    Maximises, per sequence and dimension,

    .. math:: J(c) = \frac{1}{K T} \Big(-\tfrac12 c^\top R c + c^\top r\Big)
                     - \frac{\omega}{2} \sigma_v^{-2} \big(v(c) - \mu_v\big)^2

    (the first term is ``log N(Wc; mu, P^{-1})`` up to a constant, normalised by the number of rows as HTS
    does; ``v(c)`` is the :func:`global_variance`), starting from the MLPG solution rescaled to the target
    variance (``c <- sqrt(mu_v / v) (c - mean c) + mean c``) and taking Newton steps with HTS's diagonal
    Hessian approximation and adaptive step size (x1.2 on improvement, x0.5 otherwise).

    Args:
        mean, precision, windows, lengths, mask: as for :func:`mlpg`.
        gv_mean: ``(D,)`` or ``(B, D)`` target variances ``mu_v``; gv_precision: their precisions ``sigma_v^-2``.
        gv_weight: ``omega``; ``0`` returns the plain MLPG trajectory.
        iterations: Newton iterations (HTS Engine uses 5); step: the initial step size.
        compiled: run the iterations in the compiled kernel (:mod:`~torchlip.functional._gv_kernel`, one
            system at a time, equal to the tensor recursion to rounding); default: on CPU tensors.

    Returns:
        ``(B, T, D)`` trajectory (zero at frames that do not exist). Not differentiable.
    """
    inp = _Inputs(mean, precision, windows, lengths, mask)
    sys_ = _System(inp, keep_factor=False)
    c = sys_.solution().clone()  # (B, T, D)
    B, D = inp.B, inp.D
    f64 = torch.float64
    gv_m = _check_tensor(gv_mean, "gv_mean").to(f64)
    gv_p = _check_tensor(gv_precision, "gv_precision").to(f64)
    try:
        gv_m = gv_m.expand(B, D)
        gv_p = gv_p.expand(B, D)
    except RuntimeError:
        raise ValueError(f"gv_mean, gv_precision: expected (D,) or (B, D) with D = {D}") from None
    if not bool((gv_m > 0).all() & (gv_p >= 0).all() & torch.isfinite(gv_m).all() & torch.isfinite(gv_p).all()):
        raise ValueError("gv_mean must be positive and gv_precision non-negative, both finite")
    if gv_weight == 0 or iterations <= 0:
        return _finish(c.to(inp.dtype), inp)
    valid = sys_.valid.to(f64)  # (B, T, D)
    n = valid.sum(1).clamp_min(1.0)  # (B, D)
    w = (1.0 / (inp.K * n))[:, None]
    r_diag = sys_.rdiag  # (B, T, D)
    gm, gp = gv_m[:, None], gv_p[:, None]

    def stats(x):
        m = (x * valid).sum(1) / n
        v = (((x - m[:, None]) ** 2) * valid).sum(1) / n
        return m[:, None], v[:, None]  # (B, 1, D)

    # Variance-rescaled start (HTS_PStream_conv_gv).
    m, v = stats(c)
    ratio = torch.where(v > 0, torch.sqrt(gm / v.clamp_min(1e-300)), torch.ones_like(v))
    c = torch.where(sys_.valid, ratio * (c - m) + m, c)

    def objective_and_direction(x):
        m, v = stats(x)
        rc = sys_.WT(sys_.pe * sys_.W(x))
        hmm = (w * (sys_.rhs - 0.5 * rc) * x * valid).sum(1)
        gv = (-0.5 * gv_weight * gp * (v - gm) ** 2)[:, 0]
        dv = -2.0 * gp * (v - gm) / n[:, None]
        grad = w * (sys_.rhs - rc) + gv_weight * dv * (x - m)
        nn_ = n[:, None]
        hess = -w * r_diag - gv_weight * 2.0 / (nn_ * nn_) * ((nn_ - 1) * gp * (v - gm) + 2.0 * gp * (x - m) ** 2)
        # Newton direction -grad / hess where the diagonal Hessian is negative, plain gradient otherwise.
        direction = torch.where(hess < 0, -grad / torch.where(hess < 0, hess, -torch.ones_like(hess)), grad)
        return hmm + gv, direction * valid

    if compiled if compiled is not None else c.device.type == "cpu":
        from torchlip.functional._gv_kernel import gv_iterate

        c = c.contiguous()
        arrays = [x.detach().to(f64).contiguous().numpy() for x in (sys_.rhs, sys_.pe, r_diag, valid)]
        gv_iterate(c.numpy(), *arrays, sys_.coef.numpy(), int(sys_.h), w[:, 0].expand(B, D).contiguous().numpy(),
                   gv_m.contiguous().numpy(), gv_p.contiguous().numpy(), float(gv_weight),
                   n.expand(B, D).contiguous().numpy(), int(iterations), float(step))
        return _finish((c * valid).to(inp.dtype), inp)

    obj, d = objective_and_direction(c)
    steps = torch.full((B, 1, D), float(step), dtype=f64, device=c.device)
    for _ in range(iterations):
        cand = c + steps * d
        obj_new, d_new = objective_and_direction(cand)
        better = (obj_new >= obj)[:, None]
        # Accept improving steps and grow the step; otherwise reject and halve it. (HTS Engine keeps a
        # worsening step; rejecting it makes the objective monotone.)
        c = torch.where(better, cand, c)
        d = torch.where(better, d_new, d)
        obj = torch.where(better[:, 0], obj_new, obj)
        steps = torch.where(better, steps * 1.2, steps * 0.5)
    return _finish((c * valid).to(inp.dtype), inp)
