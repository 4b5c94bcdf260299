r"""Maximum-likelihood parameter generation (MLPG; Tokuda et al. 2000), differentiable and batched.

Given per-frame Gaussian statistics of static and dynamic features, ``o = W c`` with ``o_t = [c_t, Δc_t, Δ²c_t]``,
the most likely static trajectory is (the seed paper's eq. 9-11)

.. math::  c^* = \arg\max_c \mathcal N(Wc;\ \mu, P^{-1}) = (W^\top P W)^{-1} W^\top P \mu

for every batch element and feature dimension independently (diagonal precisions ``P``). ``W^T P W`` is
symmetric, positive definite and banded, with half-bandwidth ``p = max_k (left_k + right_k)`` (2 for the
seed's windows), so it is factored once by :class:`~torchlip.functional.banded.BandedSPD` in ``O(T p^2)``.

Layout conventions (HTS / nnmnkwii):

* ``mean``, ``precision``: ``(B, T, K*D)`` (or unbatched ``(T, K*D)``), features ordered
  ``[static D | Δ D | Δ² D]`` for ``K`` windows; ``precision`` may be anything that broadcasts to that
  shape, e.g. a global ``(K*D,)`` vector. Precision ``0`` means "no information".
* windows: ``(left, right, coefficients)`` triples (:mod:`torchlip.windows`); the default
  :data:`~torchlip.windows.DELTA_WINDOWS` are the seed's ``[1]``, ``[-0.5, 0, 0.5]``, ``[1, -2, 1]``
  (the paper prints ``+2 x_t`` in the last one: a typo).
* ``lengths (B,)``: ragged batches; frames ``t >= lengths[b]`` have no influence and come out as zeros.
* ``mask (B, T)`` or ``(B, T, D)``, boolean: frames that exist (e.g. voiced frames of an MSD stream).

Boundary and MSD rule (as in HTS): a window row at frame ``t`` whose support ``t-left .. t+right`` reaches
outside the sequence or touches an excluded frame gets zero precision. Excluded frames are therefore cut out
completely, each voiced region is generated on its own, and excluded frames return ``0``. Values of ``mean``
and ``precision`` in rows that are not used are ignored (they may be NaN).

Everything is computed in float64 internally and returned in the input dtype.

Modules: the normal equations in :mod:`~torchlip.functional._mlpg_system`; the trajectory-HMM likelihood in
:mod:`~torchlip.functional.trajectory`, MLPG for mixtures by EM in :mod:`~torchlip.functional.mlpg_mixture`
and global variance in :mod:`~torchlip.functional.gv`, re-exported here.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from torchlip.functional._mlpg_system import _check_tensor, _f64, _finish, _Inputs, _System
from torchlip.functional.gv import global_variance, gv_statistics, mlpg_gv
from torchlip.functional.mlpg_mixture import mlpg_em
from torchlip.functional.trajectory import trajectory_log_likelihood
from torchlip.windows import DELTA_WINDOWS

__all__ = ["mlpg", "mlpg_variance", "trajectory_log_likelihood", "mlpg_em", "mlpg_gv", "global_variance",
           "gv_statistics"]


class _MLPGFunction(torch.autograd.Function):
    """``c = R^{-1} r``; backward with one more banded solve on the stored factor:

    with ``lam = R^{-1} dL/dc``:  ``dL/dmu_k[t] = p_k[t] (W_k lam)[t]``,
    ``dL/dp_k[t] = (W_k lam)[t] (mu_k[t] - (W_k c)[t])`` (zero for rows cut by the boundary/MSD rule).

    The inputs are ``mean`` and ``precision`` as the caller gave them (no reshaping or casting nodes in the
    graph); the gradients come back as ``(B, T, K*D)`` float64, and autograd sums a broadcast precision's over
    the broadcast dimensions and casts to the inputs' dtypes.
    """

    @staticmethod
    def forward(ctx, mean, precision, inp):
        sys_ = _System(inp, keep_factor=any(ctx.needs_input_grad[:2]))
        ctx.sys = sys_
        ctx.given_shapes = (tuple(mean.shape), tuple(precision.shape))
        c = sys_.solution()
        c = c if c.dtype == inp.dtype else c.to(inp.dtype)
        return c.squeeze(0) if inp.unbatched else c

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_c):
        sys_ = ctx.sys
        if sys_.inp.unbatched:
            grad_c = grad_c.unsqueeze(0)
        if sys_.engine == "sweep":
            from torchlip.functional import _ldl_sweep, _mlpg_kernel

            B, T, K, D = sys_.B, sys_.T, sys_.K, sys_.D
            if sys_.taps is not None:
                # The factor and solution as the forward kernel left them; the gradients written straight into
                # (B, T, K*D) arrays (every entry written), returned in the callers' shapes without copies.
                g = _f64(grad_c)  # any strides (a broadcast gradient stays a view)
                taps, _, left, right = sys_.taps
                gm, gp = np.empty((B, T, K * D)), np.empty((B, T, K * D))
                _mlpg_kernel.mlpg_gradients(
                    *sys_._views, sys_._lengths, sys_.inp.mask is not None, sys_._mask, taps, left, right,
                    *sys_._arrays, g.numpy(), gm.reshape(B, T, K, D), gp.reshape(B, T, K, D), work=B * T * D,
                    groups=B * D,
                )
                return _as_given(torch.from_numpy(gm), ctx, 0), _as_given(torch.from_numpy(gp), ctx, 1), None
            c = sys_.solution()
            fac = sys_.fac
            gm = torch.empty(sys_.mean.shape, dtype=torch.float64)
            gp = torch.empty(sys_.mean.shape, dtype=torch.float64)
            g = grad_c.to(torch.float64, copy=True).contiguous()  # overwritten by the kernel
            _ldl_sweep.mlpg_gradients(
                sys_.mean.numpy(), sys_.precision.numpy(), sys_._lengths, sys_._mask, sys_.coef.numpy(),
                sys_.left.numpy(), sys_.right.numpy(), fac._lower.numpy(), fac._diag.numpy(), c.numpy(),
                g.numpy(), gm.numpy(), gp.numpy(), work=B * T * D, groups=B,
            )
            return _as_given(gm.flatten(-2), ctx, 0), _as_given(gp.flatten(-2), ctx, 1), None
        c = sys_.solution()
        g = grad_c.to(torch.float64) * sys_.valid
        wl = sys_.W(sys_.solve(g))
        grad_mean = _as_given((sys_.pe * wl).flatten(-2), ctx, 0) if ctx.needs_input_grad[0] else None
        grad_prec = None
        if ctx.needs_input_grad[1]:
            grad_prec = _as_given((wl * (sys_.mu - sys_.W(c)) * sys_.ok).flatten(-2), ctx, 1)
        return grad_mean, grad_prec, None


def _as_given(grad: torch.Tensor, ctx, i: int) -> torch.Tensor:
    """A ``(B, T, K*D)`` gradient for input ``i`` of ``ctx``: unbatched inputs get ``(T, K*D)``; broadcast ones
    are left to autograd, which sums over the broadcast dimensions."""
    shape = ctx.given_shapes[i]
    return grad.view(shape) if grad.numel() == math.prod(shape) else grad


def mlpg(
    mean: torch.Tensor,
    precision: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    engine: str | None = None,
) -> torch.Tensor:
    r"""Maximum-likelihood trajectory ``c* = (W^T P W)^{-1} W^T P mu`` (see the module docstring).

    Args:
        mean: ``(B, T, K*D)`` or ``(T, K*D)``, ``[static | Δ | Δ² ...]`` means.
        precision: inverse variances, broadcastable to ``mean`` (per frame ``(B, T, K*D)`` or global ``(K*D,)``).
        windows: ``K`` windows ``(left, right, coefficients)``.
        lengths: optional ``(B,)`` valid lengths.
        mask: optional boolean ``(B, T)`` / ``(B, T, D)``: frames that exist (MSD voiced frames).
        engine: banded solver, ``None`` (compiled sweep on CPU, cyclic reduction elsewhere), ``"sweep"``
            or ``"cr"`` (see :class:`~torchlip.functional.banded.BandedSPD`).

    Returns:
        ``(B, T, D)`` (or ``(T, D)``) static trajectory, zero at frames that do not exist.
        Differentiable with respect to ``mean`` and ``precision``.

    Raises:
        ValueError: bad shapes, NaN/Inf or negative precision in used rows, bad ``lengths``/``mask``, or a
            singular system (:class:`~torchlip.functional.banded.SingularSystemError`).

    Example:
        >>> import torch
        >>> mean = torch.zeros(5, 3); mean[:, 0] = torch.tensor([0., 1., 0., 1., 0.])
        >>> c = mlpg(mean, torch.ones(3))            # smoothed by the Δ, Δ² = 0 constraints
        >>> bool((c.squeeze(-1)[1] < 1.0) and (c.squeeze(-1)[1] > 0.0))
        True
    """
    inp = _Inputs(mean, precision, windows, lengths, mask, engine=engine)
    return _MLPGFunction.apply(*inp.given, inp)


@torch.no_grad()
def mlpg_variance(
    precision: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    engine: str | None = None,
) -> torch.Tensor:
    r"""Posterior variance of the trajectory, ``diag((W^T P W)^{-1})``: ``(B, T, K*D) -> (B, T, D)``.

    This is the per-frame uncertainty of the MLPG output under the trajectory model (zero at frames that do
    not exist); ``precision`` must be a full-shape tensor (the mean is not needed).
    """
    precision = _check_tensor(precision, "precision")
    inp = _Inputs(torch.zeros_like(precision), precision, windows, lengths, mask, engine=engine)
    sys_ = _System(inp)
    sys_.factor()
    var = sys_.inverse_band()[:, 0] * sys_.valid
    return _finish(var.to(inp.dtype), inp)
