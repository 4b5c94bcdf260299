r"""Minimum generation error (MGE) refinement of a joint-density mixture's speech → lips conditionals.

The mixture of :mod:`torchlip.joint.functional` is trained by maximum likelihood on single frames; the trajectory
it generates comes from MLPG over the whole utterance. MGE (Wu & Wang 2006; for the joint-density mapping,
Toda, Black & Tokuda 2008 §4) fits the generation parameters to the trajectories themselves:

.. math:: \min_{\theta} \; \frac{1}{N} \sum_u \sum_{t \in V_u} \big\| c^*_t(\theta) - y_t \big\|^2, \qquad
          c^* = (W^\top \bar P W)^{-1} W^\top \bar P \bar\mu

with ``ȳ, P̄`` the posterior-weighted statistics (:func:`~torchlip.joint.functional.mixture_statistics`) of the
conditionals ``θ = (A_m, μ^y_m, D_m)``, ``V_u`` the frames with valid lips, ``y`` the standardised static lips.
The component posteriors ``P(m | z)`` depend on the speech block only, which is not refined, so they are
computed once. ``D_m`` is refined through a per-dimension log scale, ``D'_m = S_m D_m S_m`` with
``S_m = diag(exp s_m)``, so that it stays positive definite; the gradient flows through the differentiable
banded MLPG solve (:func:`torchlip.functional.mlpg`).

The refined conditionals are written back as a joint mixture (:func:`joint_from_conditional`): with the speech
block ``(μ^z_m, Σ^{zz}_m)`` unchanged,

.. math:: \Sigma^{yz}_m = A_m \Sigma^{zz}_m, \qquad \Sigma^{yy}_m = D'_m + A_m \Sigma^{zz}_m A_m^\top,

which conditions back to exactly ``(A_m, μ^y_m, D'_m)`` and is positive definite whenever ``D'_m`` is (its
Schur complement), so a refined model is stored, loaded and converted as any other joint model.

Shapes: ``M`` components, ``P`` speech dimensions, ``Q = K·D`` lip dimensions (static + Δ + Δ²), ``T`` frames.
"""

from __future__ import annotations

from typing import Callable, List, NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from torchlip.joint import functional as JF

__all__ = ["RefineResult", "PARAMETERS", "generation_error", "joint_from_conditional", "refine_conditional"]

PARAMETERS = ("means", "variances", "regression")

_F64 = torch.float64


class RefineResult(NamedTuple):
    """:func:`refine_conditional`'s result: the refined conditionals, the generation error (mean squared error
    per valid frame and static dimension, standardised units) before refinement and after each epoch."""

    conditional: JF.Conditional
    history: list


def joint_from_conditional(gmm: JF.GMM, cond: JF.Conditional, dims: int) -> JF.GMM:
    """The joint mixture whose speech block is ``gmm``'s first ``dims`` dimensions and whose conditionals are
    ``cond``'s ``(A_m, μ^y_m, D_m)`` (see the module docstring); :func:`~torchlip.joint.functional.condition`
    of the result gives ``cond`` back up to rounding."""
    P = dims
    S = gmm.covariances.to(_F64)
    Szz = S[:, :P, :P]
    A = cond.regression.to(_F64)
    Syz = A @ Szz
    Syy = cond.covariances.to(_F64) + Syz @ A.transpose(-1, -2)
    top = torch.cat([Szz, Syz.transpose(-1, -2)], -1)
    bottom = torch.cat([Syz, 0.5 * (Syy + Syy.transpose(-1, -2))], -1)
    means = torch.cat([gmm.means[:, :P].to(_F64), cond.y_means.to(_F64)], -1)
    return JF.GMM(gmm.log_weights.to(_F64), means, torch.cat([top, bottom], -2))


def _pad(xs: Sequence[Tensor], value: float = 0.0) -> Tensor:
    return torch.nn.utils.rnn.pad_sequence(list(xs), batch_first=True, padding_value=value)


def generation_error(regression: Tensor, y_means: Tensor, log_scales: Tensor, z_means: Tensor, variances: Tensor,
                     z: Tensor, posteriors: Tensor, targets: Tensor, valid: Tensor, windows,
                     lengths: Optional[Tensor] = None) -> Tensor:
    r"""The MGE objective over a padded batch, differentiable in every tensor argument:

    .. math:: \mu_{btm} = \mu^y_m + A_m (z_{bt} - \mu^z_m), \quad P_m = e^{-2 s_m} / \operatorname{diag} D_m, \quad
              \bar P_{bt} = \sum_m \gamma_{btm} P_m, \quad
              \bar\mu_{bt} = \bar P_{bt}^{-1} \sum_m \gamma_{btm} P_m \mu_{btm},

    ``c_b = MLPG(μ̄_b, P̄_b)``, and the mean of ``‖c_bt - y_bt‖²`` over the valid frames and static dimensions.

    Shapes: ``regression (M, Q, P)``, ``y_means (M, Q)``, ``log_scales (M, Q)``, ``z_means (M, P)``,
    ``variances (M, Q)`` (``diag D_m``); ``z (B, T, P)``, ``posteriors (B, T, M)`` (rows past a sequence's end
    must still be positive, e.g. uniform), ``targets (B, T, D)``, ``valid (B, T)`` bool, ``lengths (B,)``.
    """
    from torchlip.functional import mlpg

    A, mz = regression, z_means.to(regression.dtype)
    # μ_btm without the (B, T, M, P) differences: A_m z_bt + (μ^y_m - A_m μ^z_m)
    mean = torch.einsum("mqp,btp->btmq", A, z) + (y_means - torch.einsum("mqp,mp->mq", A, mz))  # (B, T, M, Q)
    prec = torch.exp(-2.0 * log_scales) / variances  # (M, Q)
    pbar = posteriors @ prec  # (B, T, Q)
    mbar = torch.einsum("btm,mq,btmq->btq", posteriors, prec, mean) / pbar
    c = mlpg(mbar, pbar, windows, lengths=lengths)
    n = valid.sum() * targets.shape[-1]
    return (((c - targets) ** 2).sum(-1) * valid).sum() / n


def refine_conditional(cond: JF.Conditional, z: Sequence[Tensor], posteriors: Sequence[Tensor],
                       targets: Sequence[Tensor], valid: Sequence[Tensor], windows, *, epochs: int,
                       lr: float = 0.01, parameters: Sequence[str] = ("means", "variances", "regression"),
                       log: Optional[Callable[[str], None]] = None, reduce=None) -> RefineResult:
    """MGE refinement of ``cond`` (module docstring) by full-batch Adam.

    Args:
        cond: the conditionals of the ML mixture (standardised lip units).
        z: per utterance ``(T_u, P)`` speech inputs; ``posteriors``: ``(T_u, M)`` component (or state)
            posteriors from the speech; ``targets``: ``(T_u, D)`` standardised static lips; ``valid``: ``(T_u,)``
            bool, the frames whose lips are scored.
        windows: the ``K`` MLPG windows.
        epochs: Adam steps over the whole batch; ``lr``: its learning rate.
        parameters: which of ``"means"`` (``μ^y_m``), ``"variances"`` (the scales ``s_m`` of ``D_m``) and
            ``"regression"`` (``A_m``) are refined; the others stay as they are.

    Returns:
        :class:`RefineResult`. The error is computed with the parameters *before* each step, and once more at
        the end, so ``history[0]`` is the ML mixture's error and ``history[-1]`` the returned one's.

    ``reduce`` (the library's hook, :mod:`torchlip.distributed`): the utterances are this process's share; each
    process's error is weighted by its share of the valid frames and the errors and gradients are summed over
    the processes before every step, so every process takes the steps of one process on all the utterances.
    """
    if epochs < 0:
        raise ValueError(f"epochs: expected >= 0, got {epochs}")
    lengths = torch.tensor([int(t.shape[0]) for t in z])
    Z = _pad([t.to(_F64) for t in z])  # (B, T, P)
    M = cond.y_means.shape[0]
    G = _pad([p.to(_F64) for p in posteriors], 1.0 / M)  # (B, T, M); uniform past the ends (finite P̄ there)
    Y = _pad([t.to(_F64) for t in targets])  # (B, T, D)
    V = _pad([v.bool() for v in valid])  # (B, T)
    n_mine = torch.tensor([float(V.sum())], dtype=_F64)
    n_all = n_mine.clone()
    if reduce is not None:
        reduce([n_all])
    if float(n_all) == 0:
        raise ValueError("refine_conditional: no valid lip frames to refine on")
    share = float(n_mine) / float(n_all)
    var0 = torch.diagonal(cond.covariances, dim1=-2, dim2=-1).to(_F64)  # (M, Q)
    bad = sorted(set(parameters) - set(PARAMETERS))
    if bad or not parameters:
        raise ValueError(f"parameters: expected a non-empty subset of {list(PARAMETERS)}, got {list(parameters)}")
    A = cond.regression.to(_F64).clone().requires_grad_("regression" in parameters)
    b = cond.y_means.to(_F64).clone().requires_grad_("means" in parameters)
    s = torch.zeros_like(var0, requires_grad="variances" in parameters)
    opt = torch.optim.Adam([t for t in (A, b, s) if t.requires_grad], lr=lr)

    def error() -> Tensor:
        if share == 0:  # a process without valid frames adds nothing
            return (A.sum() + b.sum() + s.sum()) * 0.0
        e = generation_error(A, b, s, cond.z_means, var0, Z, G, Y, V, windows, lengths)
        return e if reduce is None else e * share

    def total(loss: Tensor) -> float:
        t = loss.detach().reshape(1).clone()
        if reduce is not None:
            reduce([t])
        return float(t)

    history = []
    for e in range(epochs):
        opt.zero_grad()
        loss = error()
        history.append(total(loss))
        loss.backward()
        if reduce is not None:
            reduce([t.grad for t in (A, b, s) if t.requires_grad])
        opt.step()
        if log is not None and (e + 1) % max(1, epochs // 5) == 0:
            log(f"joint: MGE epoch {e + 1}/{epochs}, generation error {history[-1]:.4f}")
    with torch.no_grad():
        history.append(total(error()))
        S = torch.exp(s)
        Dn = S[:, :, None] * cond.covariances.to(_F64) * S[:, None, :]
    out = JF.Conditional(cond.z_means, cond.z_precision_cholesky, A.detach(), b.detach(), 0.5 * (Dn + Dn.mT))
    return RefineResult(out, history)
