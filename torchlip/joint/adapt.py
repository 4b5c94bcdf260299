"""MAP adaptation of a trained joint-density model to a new speaker (as HTS adapts an average voice).

The prior is the trained (pooled) mixture: component ``m`` has mean ``μ_m`` over ``[z; y]``. Given the new
speaker's usable frames ``o_t`` (its speech and lips mapped into the model's units: per-speaker normalisation
onto the pooled reference, the model's own standardisation and PCA) and their occupancies ``γ_t(m)`` (the
state posteriors of the ergodic HMM with the joint emissions, or the mixture's component posteriors), the
maximum a posteriori mean under a conjugate prior of weight ``τ`` (Gauvain & Lee 1994) is

    μ̂_m = (τ μ_m + Σ_t γ_t(m) o_t) / (τ + Σ_t γ_t(m))

``τ`` counts frames: a component seen for far fewer than ``τ`` frames keeps its prior mean, one seen for
many more moves to the speaker's own mean; ``τ → 0`` is the maximum likelihood re-estimate of the means.
With ``covariances=True`` the full covariances ``Σ_m`` follow too, under the conjugate (normal-Wishart) prior
centred on the trained ``Σ_m`` with the same weight:

    Σ̂_m = (τ (Σ_m + (μ_m − μ̂_m)(μ_m − μ̂_m)ᵀ) + Σ_t γ_t(m) (o_t − μ̂_m)(o_t − μ̂_m)ᵀ) / (τ + Σ_t γ_t(m))

(positive definite for ``τ > 0``), which moves the speech → lips regression ``Σ_yz Σ_zz⁻¹`` of each
component as well as its centre.
``iterations`` repeats the E-step with the adapted means (MAP-EM; the prior stays the trained mean).
Covariances, weights and transitions are kept.
"""

from __future__ import annotations

from typing import Callable, List, Optional

import torch
from torch import Tensor

from torchlip.joint import functional as JF

__all__ = ["map_means", "map_covariances", "map_adapt", "occupancies"]

_F64 = torch.float64


def map_means(prior: Tensor, occupancy: Tensor, first_order: Tensor, tau: float) -> Tensor:
    """``(M, F)`` MAP means ``(τ μ + Σ γ o) / (τ + Σ γ)`` from the prior means ``(M, F)``, the occupancies
    ``Σ_t γ_t(m)`` ``(M,)`` and the first-order statistics ``Σ_t γ_t(m) o_t`` ``(M, F)``; ``tau >= 0`` (a
    component with zero occupancy and ``tau = 0`` keeps its prior mean)."""
    if tau < 0:
        raise ValueError(f"tau: expected a weight >= 0, got {tau}")
    occ = occupancy.to(_F64)[:, None]
    num = tau * prior.to(_F64) + first_order.to(_F64)
    den = tau + occ
    return torch.where(den > 0, num / den.clamp_min(1e-300), prior.to(_F64))


def map_covariances(prior_cov: Tensor, prior: Tensor, means: Tensor, occupancy: Tensor, first_order: Tensor,
                    second_order: Tensor, tau: float) -> Tensor:
    """``(M, F, F)`` MAP covariances (see the module docstring) from the prior ``(M, F, F)`` and its means
    ``(M, F)``, the MAP means ``μ̂`` ``(M, F)``, the occupancies ``(M,)``, ``Σ γ o`` ``(M, F)`` and
    ``Σ γ o oᵀ`` ``(M, F, F)``; ``tau > 0``."""
    if tau <= 0:
        raise ValueError(f"tau: the covariances' prior weight must be > 0, got {tau}")
    occ = occupancy.to(_F64)[:, None, None]
    d = (prior - means).to(_F64)
    outer = lambda a, b: a[:, :, None] * b[:, None, :]  # noqa: E731
    scatter = second_order.to(_F64) - outer(means, first_order) - outer(first_order, means) + occ * outer(means, means)
    cov = (tau * (prior_cov.to(_F64) + outer(d, d)) + scatter) / (tau + occ)
    return 0.5 * (cov + cov.transpose(-1, -2))


def occupancies(model, zs: List[Tensor], ys: List[Tensor], usable: List[Tensor], gmm: JF.GMM,
                transitions: str) -> List[Tensor]:
    """Per utterance ``(T_i, M)`` posteriors of the components (``transitions = "none"``) or of the ergodic HMM's
    states under ``gmm``'s emissions: the joint density on usable frames, the speech marginal elsewhere."""
    from torchlip.functional import forward_backward

    P = model.config.pca
    U = JF.precision_cholesky(gmm.covariances)
    Uz = JF.precision_cholesky(gmm.covariances[:, :P, :P])
    out = []
    for z, y, u in zip(zs, ys, usable):
        e = JF.gaussian_log_densities(z, gmm.means[:, :P], Uz)
        if bool(u.any()):
            e[u] = JF.gaussian_log_densities(torch.cat([z[u], y[u]], 1), gmm.means, U)
        if transitions == "ergodic":
            out.append(forward_backward(e[None], model.log_transitions, model.log_initial).state_posteriors[0])
        else:
            out.append(torch.softmax(e + gmm.log_weights, -1))
    return out


@torch.no_grad()
def map_adapt(model, items: List[dict], tau: float = 10.0, iterations: int = 3,
              log: Callable[[str], None] = print, covariances: bool = False) -> dict:
    """Adapt the means of a :class:`~torchlip.joint.JointDensityModel` in place to ``items``
    (:func:`torchlip.joint.train.joint_items` of the new speaker's normalised features); returns
    ``{"frames", "occupancy" (per component), "log_likelihood" (per usable frame, per iteration)}``."""
    zs = [model.project(it["x"]) for it in items]
    ys = [(it["y"] - model.out_mean) / model.out_std for it in items]
    usable = [it["usable"] for it in items]
    J = torch.cat([torch.cat([z[u], y[u]], 1) for z, y, u in zip(zs, ys, usable)])
    if J.shape[0] == 0:
        raise ValueError("MAP adaptation: no usable frames (valid lips) in the adaptation utterances")
    prior, prior_cov = model.means.clone(), model.covariances.clone()
    gmm = model.gmm
    history = []
    occ = torch.zeros(prior.shape[0], dtype=_F64)
    for _ in range(max(1, iterations)):
        post = occupancies(model, zs, ys, usable, gmm, model.config.transitions)
        resp = torch.cat([p[u] for p, u in zip(post, usable)])  # (N, M)
        occ = resp.sum(0)
        first = resp.T @ J
        means = map_means(prior, occ, first, tau)
        cov = gmm.covariances
        if covariances:
            cov = map_covariances(prior_cov, prior, means, occ, first, torch.einsum("nm,nf,ng->mfg", resp, J, J), tau)
        gmm = JF.GMM(gmm.log_weights, means, cov)
        U = JF.precision_cholesky(gmm.covariances)
        ll = torch.logsumexp(JF.gaussian_log_densities(J, gmm.means, U) + gmm.log_weights, -1).mean()
        history.append(float(ll))
    model.means.copy_(gmm.means)
    model.covariances.copy_(gmm.covariances)
    model.refresh()
    log(f"joint: MAP adaptation (tau {tau:g}{', covariances too' if covariances else ''}) on {J.shape[0]} frames, {iterations} iterations, log-likelihood "
        f"per frame {history[0]:.3f} -> {history[-1]:.3f}; {int((occ > tau).sum())} of {occ.numel()} components "
        f"seen for more than tau frames")
    return {"frames": int(J.shape[0]), "occupancy": occ.tolist(), "log_likelihood": history}
