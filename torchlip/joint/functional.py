r"""The joint-density mapping (Toda, Black & Tokuda 2008) as pure tensor functions, float64 throughout.

A full-covariance Gaussian mixture models speech and lips together, ``x_t = [z_t; y_t]``:

.. math:: p(z, y) = \sum_m w_m \, \mathcal N\big([z; y]; \mu_m, \Sigma_m\big), \qquad
          \Sigma_m = \begin{bmatrix} \Sigma^{zz}_m & \Sigma^{zy}_m \\ \Sigma^{yz}_m & \Sigma^{yy}_m \end{bmatrix}

with ``z`` the speech input (here: PCA of stacked context frames) and ``y`` the lips' static + Δ + Δ² features.
Conversion uses, per frame and component,

.. math:: P(m \mid z_t) \propto w_m \mathcal N(z_t; \mu^z_m, \Sigma^{zz}_m), \quad
          E[y \mid z_t, m] = \mu^y_m + \Sigma^{yz}_m (\Sigma^{zz}_m)^{-1} (z_t - \mu^z_m), \quad
          D_m = \Sigma^{yy}_m - \Sigma^{yz}_m (\Sigma^{zz}_m)^{-1} \Sigma^{zy}_m

and MLPG (:mod:`torchlip.functional.paramgen`) turns the per-frame statistics into a trajectory. The HMM form
makes the components states of an ergodic HMM: ``P(m | z_{1:T})`` comes from forward-backward on the marginal
densities ``p(z_t | m)`` (:func:`torchlip.functional.forward_backward`), and Baum-Welch re-estimates the
transitions (:func:`baum_welch_statistics`).

Shapes: ``N`` frames, ``F`` joint dimensions, ``M`` components, ``P`` speech dimensions, ``Q = F - P`` lip
dimensions. Densities are evaluated with the Cholesky factor of each *precision* matrix, ``Σ⁻¹ = U Uᵀ``
(``U`` upper triangular), so that ``log N(x; μ, Σ) = -½ ‖(x - μ) U‖² + Σ log diag U - ½ F log 2π`` is one
matrix product per component (scikit-learn's ``precisions_cholesky_``).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import torch
from torch import Tensor

from torchlip.distributed import Reduce

__all__ = ["GMM", "EMResult", "Conditional", "context_frames", "interpolate_unvoiced", "fit_pca", "apply_pca",
           "precision_cholesky", "gaussian_log_densities", "gmm_e_step", "gmm_m_step", "kmeans_plus_plus",
           "kmeans", "fit_gmm", "Shard", "sharded_moments", "sharded_pca", "condition", "conditional_statistics", "mixture_statistics",
           "baum_welch_statistics", "marginal"]

_F64 = torch.float64


class GMM(NamedTuple):
    """A full-covariance Gaussian mixture: ``log_weights (M,)``, ``means (M, F)``, ``covariances (M, F, F)``."""

    log_weights: Tensor
    means: Tensor
    covariances: Tensor


class EMResult(NamedTuple):
    """:func:`fit_gmm`'s result: the mixture, the mean log-likelihood per frame after every E-step
    (``history``, non-decreasing up to rounding), whether the gain fell below the tolerance, the iterations run."""

    gmm: GMM
    history: list
    converged: bool
    iterations: int


class Conditional(NamedTuple):
    """The speech → lips conditionals of a joint mixture (:func:`condition`).

    ``z_means (M, P)``, ``z_precision_cholesky (M, P, P)``: the marginal ``p(z | m)``; ``regression (M, Q, P)``:
    ``A_m = Σ^{yz}_m (Σ^{zz}_m)⁻¹``; ``y_means (M, Q)``: ``μ^y_m``; ``covariances (M, Q, Q)``: ``D_m``.
    """

    z_means: Tensor
    z_precision_cholesky: Tensor
    regression: Tensor
    y_means: Tensor
    covariances: Tensor


# --------------------------------------------------------------------------------------------------- inputs


def context_frames(x: Tensor, k: int, stride: int = 1) -> Tensor:
    """Stack ``2k + 1`` frames around each frame, ``stride`` frames apart: ``(..., T, F) → (..., T, (2k + 1) F)``,
    block ``j`` holding frame ``t + (j - k)·stride`` (edge frames replicated past the ends)."""
    if x.dim() < 2:
        raise ValueError(f"x: expected (..., T, F), got shape {tuple(x.shape)}")
    if k < 0:
        raise ValueError(f"k: expected >= 0, got {k}")
    if stride < 1:
        raise ValueError(f"stride: expected >= 1, got {stride}")
    T = x.shape[-2]
    if k == 0:
        return x
    h = k * stride
    idx = torch.arange(-h, T + h, device=x.device).clamp_(0, T - 1)
    xp = x.index_select(-2, idx)
    return torch.cat([xp[..., j * stride: j * stride + T, :] for j in range(2 * k + 1)], dim=-1)


def interpolate_unvoiced(lf0: Tensor, voiced: Tensor) -> Tensor:
    """Log F0 ``(T,)`` with unvoiced frames filled by linear interpolation between the voiced ones, held
    constant before the first and after the last (``numpy.interp``); all zeros when nothing is voiced."""
    lf0 = lf0.to(_F64)
    v = voiced.bool()
    T = lf0.shape[0]
    if not bool(v.any()):
        return torch.zeros_like(lf0)
    t = torch.arange(T, dtype=_F64)
    tv, fv = t[v], lf0[v]
    j = torch.searchsorted(tv, t).clamp(1, max(len(tv) - 1, 1))
    if len(tv) == 1:
        return fv.expand(T).clone()
    t0, t1, f0, f1 = tv[j - 1], tv[j], fv[j - 1], fv[j]
    out = f0 + (f1 - f0) * ((t - t0) / (t1 - t0)).clamp(0.0, 1.0)
    return torch.where(v, lf0, out)


def fit_pca(x: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """Principal components of ``x (N, F)`` by ``torch.linalg.svd`` of the centred data.

    Returns ``(mean (F,), components (n, F), scale (n,))``: the projection ``(x - mean) @ componentsᵀ / scale``
    has unit variance per component (``scale = s / √N``). Signs are fixed so that each component's largest
    absolute loading is positive (deterministic across runs and machines)."""
    x = x.to(_F64)
    N, F = x.shape
    if not 1 <= n <= min(N, F):
        raise ValueError(f"n: {n} components of data with {N} frames and {F} dimensions (at most {min(N, F)})")
    mean = x.mean(0)
    _, s, vh = torch.linalg.svd(x - mean, full_matrices=False)
    comp = vh[:n]
    sign = torch.sign(comp.gather(1, comp.abs().argmax(1, keepdim=True)))
    comp = comp * torch.where(sign == 0, torch.ones_like(sign), sign)
    scale = (s[:n] / math.sqrt(N)).clamp_min(1e-12)
    return mean, comp, scale


def apply_pca(x: Tensor, mean: Tensor, components: Tensor, scale: Tensor) -> Tensor:
    """``(..., F) → (..., n)``: ``(x - mean) @ componentsᵀ / scale`` (see :func:`fit_pca`)."""
    return ((x.to(_F64) - mean) @ components.T) / scale


def sharded_moments(x: Tensor, reduce: Reduce) -> tuple[Tensor, Tensor, int]:
    """``(mean (F,), std (F,), N)`` of all processes' rows, ``x (n, F)`` this process's share: the mean from the
    summed ``Σ x`` and ``N``, then the (population) standard deviation from the summed ``Σ (x - mean)²``."""
    x = x.to(_F64)
    tot = torch.cat([x.sum(0), x.new_tensor([x.shape[0]])])
    reduce([tot])
    N = int(tot[-1])
    mean = tot[:-1] / max(N, 1)
    ss = ((x - mean) ** 2).sum(0)
    reduce([ss])
    return mean, (ss / max(N, 1)).sqrt(), N


def sharded_pca(x: Tensor, n: int, reduce: Reduce) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`fit_pca` of all processes' rows, ``x`` this process's share: the eigenvectors of the summed
    scatter ``Σ (x - mean)ᵀ (x - mean) = V S² Vᵀ`` (``torch.linalg.eigh``) are the right singular vectors of the
    centred data, ``s`` the square roots of its eigenvalues; the same signs rule. Equal to :func:`fit_pca` of
    the rows together to rounding (in float64, for the leading components kept here)."""
    x = x.to(_F64)
    mean, _, N = sharded_moments(x, reduce)
    F = x.shape[1]
    if not 1 <= n <= min(N, F):
        raise ValueError(f"n: {n} components of data with {N} frames and {F} dimensions (at most {min(N, F)})")
    xc = x - mean
    scatter = xc.T @ xc
    reduce([scatter])
    evals, evecs = torch.linalg.eigh(0.5 * (scatter + scatter.T))
    order = torch.argsort(evals, descending=True)[:n]
    comp = evecs[:, order].T.contiguous()
    sign = torch.sign(comp.gather(1, comp.abs().argmax(1, keepdim=True)))
    comp = comp * torch.where(sign == 0, torch.ones_like(sign), sign)
    scale = (evals[order].clamp_min(0.0).sqrt() / math.sqrt(N)).clamp_min(1e-12)
    return mean, comp, scale


# --------------------------------------------------------------------------------------------------- densities


def precision_cholesky(covariances: Tensor) -> Tensor:
    """``U (M, F, F)`` upper triangular with ``Σ_m⁻¹ = U_m U_mᵀ``, from ``covariances (M, F, F)``.

    ``Σ = L Lᵀ`` gives ``Σ⁻¹ = L⁻ᵀ L⁻¹``, so ``U = L⁻ᵀ``. A covariance that is not positive definite raises a
    ``ValueError`` naming the component (raise the covariance floor)."""
    L, info = torch.linalg.cholesky_ex(covariances.to(_F64))
    if bool((info > 0).any()):
        bad = torch.nonzero(info > 0).flatten().tolist()
        raise ValueError(f"covariances: component(s) {bad[:8]} not positive definite; raise [joint] covariance_floor")
    eye = torch.eye(covariances.shape[-1], dtype=_F64).expand_as(L)
    return torch.linalg.solve_triangular(L, eye, upper=False).transpose(-1, -2)


_CHUNK = 4096  # frames per block of the second-moment products (bounds the (chunk, F(F+1)/2) temporary)


def _second_moments(x: Tensor, out: Optional[Tensor] = None) -> Tensor:
    """``(n, F) → (F(F+1)/2, n)``: the products ``x_i x_j``, ``i ≤ j`` in :func:`torch.triu_indices` order,
    of every row, frames along the columns (one strided multiply per ``i``; ``out`` reuses a buffer)."""
    n, F = x.shape
    xt = x.T.contiguous()
    if out is None or out.shape != (F * (F + 1) // 2, n):
        out = torch.empty(F * (F + 1) // 2, n, dtype=x.dtype, device=x.device)
    o = 0
    for i in range(F):
        torch.mul(xt[i: i + 1], xt[i:], out=out[o: o + F - i])
        o += F - i
    return out


def gaussian_log_densities(x: Tensor, means: Tensor, prec_chol: Tensor) -> Tensor:
    r"""``log N(x_n; μ_m, Σ_m)`` for every frame and component: ``x (N, F)``, ``means (M, F)``,
    ``prec_chol (M, F, F)`` (:func:`precision_cholesky`) → ``(N, M)``.

    With ``Λ_m = U_m U_mᵀ = Σ_m⁻¹`` and every vector taken relative to the mean of the means ``c`` (so that
    the expansion does not cancel large offsets),

    .. math:: (x - μ)ᵀ Λ (x - μ) = \sum_{i \le j} (2 - δ_{ij}) Λ_{ij} x_i x_j - 2 (Λ μ)ᵀ x + μᵀ Λ μ,

    i.e. one ``(N, F(F+1)/2) @ (F(F+1)/2, M)`` product for all components at once (blocks of frames), plus
    ``Σ_i log U_m,ii - ½ F log 2π``."""
    x = x.to(_F64)
    N, F = x.shape
    U = prec_chol.to(_F64)
    c = means.to(_F64).mean(0)
    mc = means.to(_F64) - c
    lam = U @ U.transpose(-1, -2)  # (M, F, F)
    iu = torch.triu_indices(F, F, device=x.device)
    w = lam[:, iu[0], iu[1]] * torch.where(iu[0] == iu[1], 1.0, 2.0).to(_F64)  # (M, F(F+1)/2)
    b = torch.einsum("mij,mj->mi", lam, mc)  # Λ μ
    k = (mc * b).sum(-1)  # μᵀ Λ μ
    log_det = torch.log(torch.diagonal(U, dim1=-2, dim2=-1)).sum(-1)  # (M,) = ½ log det Σ⁻¹
    out = torch.empty(N, means.shape[0], dtype=_F64, device=x.device)
    buf = None
    for i in range(0, N, _CHUNK):
        xc = x[i: i + _CHUNK] - c
        buf = _second_moments(xc, buf)
        quad = w @ buf - 2.0 * (b @ xc.T) + k[:, None]  # (M, n)
        out[i: i + _CHUNK] = (-0.5 * quad + log_det[:, None]).T
    return out - 0.5 * F * math.log(2.0 * math.pi)


def gmm_e_step(x: Tensor, gmm: GMM, prec_chol: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
    """E-step in log space: ``(log p(x_n) (N,), log responsibilities log γ_nm (N, M))``,
    ``γ_nm = w_m N(x_n; μ_m, Σ_m) / Σ_k w_k N(x_n; μ_k, Σ_k)``."""
    U = precision_cholesky(gmm.covariances) if prec_chol is None else prec_chol
    lp = gaussian_log_densities(x, gmm.means, U) + gmm.log_weights
    ll = torch.logsumexp(lp, -1)
    return ll, lp - ll[:, None]


def gmm_m_step(x: Tensor, resp: Tensor, floor: float, frame_weights: Optional[Tensor] = None,
               reduce: Optional[Reduce] = None) -> GMM:
    r"""M-step: ``N_m = Σ_n γ_nm``, ``w_m = N_m / N``, ``μ_m = Σ_n γ_nm x_n / N_m``,
    ``Σ_m = Σ_n γ_nm (x_n - μ_m)(x_n - μ_m)ᵀ / N_m + floor · I`` (scikit-learn's ``reg_covar``).

    The scatter is accumulated as second moments about the data mean ``c`` for all components at once,
    ``S_m = Σ_n γ_nm (x_n - c)(x_n - c)ᵀ`` (one ``(M, N) @ (N, F(F+1)/2)`` product per block of frames), and
    ``Σ_m = S_m / N_m - (μ_m - c)(μ_m - c)ᵀ + floor · I``.

    ``x (N, F)``, ``resp (N, M)`` responsibilities (not logs); ``frame_weights (N,)`` optional. A component with
    no occupancy keeps a zero mean and a ``floor · I`` covariance (and weight ~0).

    ``reduce``: this process holds a share of the frames; the data mean ``c``, ``N_m`` and the moments are
    summed over the processes (the library's ``reduce`` hook), so every process gets the GMM of all frames."""
    x = x.to(_F64)
    r = resp.to(_F64)
    if frame_weights is not None:
        r = r * frame_weights.to(_F64)[:, None]
    N, F = x.shape
    M = r.shape[1]
    if reduce is None:
        nk = r.sum(0) + 10 * torch.finfo(_F64).eps  # (M,)
        c = x.mean(0)
    else:
        nk, tot = r.sum(0), torch.cat([x.sum(0), x.new_tensor([N])])
        reduce([nk, tot])
        nk = nk + 10 * torch.finfo(_F64).eps
        c = tot[:-1] / tot[-1].clamp_min(1.0)
    iu = torch.triu_indices(F, F, device=x.device)
    first = torch.zeros(M, F, dtype=_F64, device=x.device)
    second = torch.zeros(M, iu[0].shape[0], dtype=_F64, device=x.device)
    buf = None
    for i in range(0, N, _CHUNK):
        xc, rc = x[i: i + _CHUNK] - c, r[i: i + _CHUNK]
        first += rc.T @ xc
        buf = _second_moments(xc, buf)
        second += (buf @ rc).T
    if reduce is not None:
        reduce([first, second])
    mc = first / nk[:, None]  # μ_m - c
    S = torch.zeros(M, F, F, dtype=_F64, device=x.device)
    S[:, iu[0], iu[1]] = second / nk[:, None]
    S = S + torch.triu(S, 1).transpose(-1, -2)
    cov = S - mc[:, :, None] * mc[:, None, :] + floor * torch.eye(F, dtype=_F64, device=x.device)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    return GMM(torch.log(nk / nk.sum()), mc + c, cov)


# --------------------------------------------------------------------------------------------------- fitting


class Shard(NamedTuple):
    """This process's rows of a data set split over ``parts`` processes in order: rows ``offset ..
    offset + n - 1`` of ``rows``, held by part ``part`` (part 0 holds the first rows, and so on)."""

    part: int
    parts: int
    offset: int
    rows: int


def _sharded_draw(x: Tensor, d2: Tensor, shard: Shard, reduce: Reduce, generator: torch.Generator) -> Tensor:
    """One k-means++ draw over all processes' rows, the very row ``torch.multinomial(d2_all / Σ d2_all, 1)``
    draws in one process: it samples without replacement as ``argmax_n p_n / q_n``, ``q ~ Exp(1)`` (one
    exponential per row of all the rows, from the same generator state everywhere); each process takes the
    best of its rows, the best of the parts wins (the first on a tie) and its row is summed over the processes."""
    N = x.shape[0]
    total = d2.sum().reshape(1)
    reduce([total])
    p = d2 / total if float(total) > 0 else torch.full_like(d2, 1.0 / shard.rows)
    q = torch.empty(shard.rows, dtype=p.dtype).exponential_(1, generator=generator)[shard.offset: shard.offset + N]
    best = torch.full((shard.parts,), -1.0, dtype=_F64)
    pick = torch.zeros(shard.parts, dtype=_F64)
    if N:
        ratio = p / q
        i = int(ratio.argmax())
        best[shard.part], pick[shard.part] = ratio[i], i
    # every part's best (-1 elsewhere, shifted to sum): the winner is known to all
    best = best + 1.0
    reduce([best, pick])
    winner = int(best.argmax())
    row = torch.zeros(x.shape[1], dtype=_F64)
    if winner == shard.part:
        row = x[int(pick[winner])].clone()
    reduce([row])
    return row


def kmeans_plus_plus(x: Tensor, M: int, generator: torch.Generator, *, shard: Optional[Shard] = None,
                     reduce: Optional[Reduce] = None) -> Tensor:
    """``M`` seed centres ``(M, F)`` from the rows of ``x (N, F)`` by k-means++ (Arthur & Vassilvitskii 2007):
    each next centre drawn with probability proportional to the squared distance to the nearest one so far.

    ``shard`` and ``reduce``: ``x`` is this process's share of the rows (:class:`Shard`); the draws are those of
    one process on all the rows (:func:`_sharded_draw`), so every process gets the same centres."""
    x = x.to(_F64)
    if shard is not None:
        if reduce is None:
            raise ValueError("shard: a sharded k-means++ needs the reduce hook")
        first = int(torch.randint(shard.rows, (1,), generator=generator))
        row = torch.zeros(x.shape[1], dtype=_F64)
        if shard.offset <= first < shard.offset + x.shape[0]:
            row = x[first - shard.offset].clone()
        reduce([row])
        centres = [row]
        d2 = ((x - row) ** 2).sum(-1)
        for _ in range(1, M):
            c = _sharded_draw(x, d2, shard, reduce, generator)
            centres.append(c)
            d2 = torch.minimum(d2, ((x - c) ** 2).sum(-1))
        return torch.stack(centres)
    N = x.shape[0]
    first = int(torch.randint(N, (1,), generator=generator))
    centres = [x[first]]
    d2 = ((x - x[first]) ** 2).sum(-1)
    for _ in range(1, M):
        p = d2 / d2.sum() if float(d2.sum()) > 0 else torch.full_like(d2, 1.0 / N)
        i = int(torch.multinomial(p, 1, generator=generator))
        centres.append(x[i])
        d2 = torch.minimum(d2, ((x - x[i]) ** 2).sum(-1))
    return torch.stack(centres)


def kmeans(x: Tensor, centres: Tensor, iterations: int = 50, reduce: Optional[Reduce] = None) -> Tensor:
    """Lloyd iterations from ``centres (M, F)`` on ``x (N, F)``; returns the hard assignment ``(N,)`` long
    (stops when it no longer changes). A centre that loses all its points stays where it was. ``reduce``: ``x``
    is this process's share of the rows; the counts, sums and changes are summed over the processes."""
    x = x.to(_F64)
    c = centres.to(_F64).clone()
    xx = (x * x).sum(-1, keepdim=True)
    assign = None
    for _ in range(max(1, iterations)):
        d = xx - 2.0 * x @ c.T + (c * c).sum(-1)
        new = d.argmin(-1)
        changed = torch.tensor([1.0 if assign is None else float((new != assign).sum())])
        if reduce is not None:
            reduce([changed])
        if assign is not None and float(changed) == 0:
            break
        assign = new
        counts = torch.bincount(assign, minlength=c.shape[0]).to(_F64)
        sums = torch.zeros_like(c).index_add_(0, assign, x)
        if reduce is not None:
            reduce([counts, sums])
        c = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], c)
    return assign


def fit_gmm(x: Tensor, components: int, *, floor: float = 1e-3, iterations: int = 200, tolerance: float = 1e-3,
            seed: int = 0, kmeans_iterations: int = 50, init: Optional[GMM] = None,
            shard: Optional[Shard] = None, reduce: Optional[Reduce] = None) -> EMResult:
    r"""Maximum-likelihood full-covariance GMM of ``x (N, F)`` by EM, float64.

    Initialisation (scikit-learn's ``init_params="kmeans"``): k-means++ seeds from a generator seeded with
    ``seed``, Lloyd iterations, then one M-step on the hard assignment; or ``init``. Each iteration is an
    E-step (:func:`gmm_e_step`, log space) and an M-step (:func:`gmm_m_step` with the covariance ``floor``
    added to every diagonal, scikit-learn's ``reg_covar``). With ``floor = 0`` this is plain EM and the
    log-likelihood cannot decrease; the floor (which keeps every covariance positive definite) makes the
    M-step a slightly shrunk ML estimate, so the guarantee holds only up to a term of the order of the floor.
    Stops when the mean log-likelihood per frame gains less than ``tolerance``.
    ``history`` holds the mean log-likelihood per frame of every E-step and of the final parameters.

    ``shard`` and ``reduce``: ``x`` is this process's share of the rows (:class:`Shard`); the seeding, the Lloyd
    iterations and the E- and M-step statistics are summed over the processes by the ``reduce`` hook, and every
    process ends with the GMM that one process fits on all the rows, to rounding (the same seeds exactly).
    """
    x = x.to(_F64)
    if (shard is None) != (reduce is None):
        raise ValueError("shard and reduce: give both (a share of the rows) or neither")
    N, F = x.shape if shard is None else (shard.rows, x.shape[1])
    if components < 1:
        raise ValueError(f"components: expected >= 1, got {components}")
    if N < components:
        raise ValueError(f"x: {N} frames for {components} components")
    if not bool(torch.isfinite(x).all()):
        raise ValueError("x: contains NaN or inf")

    def mean_ll(ll: Tensor) -> float:
        if reduce is None:
            return float(ll.mean())
        s = ll.sum().reshape(1)
        reduce([s])
        return float(s) / N

    if init is None:
        g = torch.Generator().manual_seed(int(seed))
        assign = kmeans(x, kmeans_plus_plus(x, components, g, shard=shard, reduce=reduce), kmeans_iterations,
                        reduce=reduce)
        resp = torch.nn.functional.one_hot(assign, components).to(_F64)
        gmm = gmm_m_step(x, resp, floor, reduce=reduce)
    else:
        gmm = GMM(*(t.to(_F64) for t in init))
    history = []
    converged = False
    it = 0
    for it in range(1, iterations + 1):
        ll, log_resp = gmm_e_step(x, gmm)
        history.append(mean_ll(ll))
        gmm = gmm_m_step(x, log_resp.exp(), floor, reduce=reduce)
        if len(history) > 1 and abs(history[-1] - history[-2]) < tolerance:
            converged = True
            break
    ll, _ = gmm_e_step(x, gmm)
    history.append(mean_ll(ll))
    return EMResult(gmm, history, converged, it)


# --------------------------------------------------------------------------------------------------- conversion


def marginal(gmm: GMM, dims: int) -> tuple[Tensor, Tensor, Tensor]:
    """The marginal mixture of the first ``dims`` dimensions: ``(log_weights (M,), means (M, dims),
    covariances (M, dims, dims))`` — a joint Gaussian's marginal is its sub-block."""
    return gmm.log_weights, gmm.means[:, :dims], gmm.covariances[:, :dims, :dims]


def condition(gmm: GMM, dims: int) -> Conditional:
    """Condition a joint mixture over ``[z (dims); y]`` on ``z`` (Toda et al. 2008, eq. 10–12):
    ``A_m = Σ^{yz}_m (Σ^{zz}_m)⁻¹`` (a Cholesky solve, no inverse), ``D_m = Σ^{yy}_m - A_m Σ^{zy}_m``."""
    P = dims
    S = gmm.covariances.to(_F64)
    Szz, Syz, Syy = S[:, :P, :P], S[:, P:, :P], S[:, P:, P:]
    L, info = torch.linalg.cholesky_ex(Szz)
    if bool((info > 0).any()):
        raise ValueError("covariances: a speech block is not positive definite")
    A = torch.cholesky_solve(Syz.transpose(-1, -2), L).transpose(-1, -2)  # (M, Q, P): Σzz⁻¹ Σzy, transposed
    D = Syy - A @ Syz.transpose(-1, -2)
    D = 0.5 * (D + D.transpose(-1, -2))
    return Conditional(gmm.means[:, :P].to(_F64), precision_cholesky(Szz), A, gmm.means[:, P:].to(_F64), D)


def conditional_statistics(z: Tensor, cond: Conditional) -> tuple[Tensor, Tensor]:
    """Per frame and component: ``means (T, M, Q) = μ^y_m + A_m (z_t - μ^z_m)`` and the diagonal conditional
    variances ``(M, Q) = diag D_m`` (the same at every frame)."""
    d = z.to(_F64)[:, None, :] - cond.z_means[None]  # (T, M, P)
    mean = cond.y_means[None] + torch.einsum("mqp,tmp->tmq", cond.regression, d)
    return mean, torch.diagonal(cond.covariances, dim1=-2, dim2=-1)


def mixture_statistics(posteriors: Tensor, means: Tensor, variances: Tensor) -> tuple[Tensor, Tensor]:
    """One Gaussian per frame from the component posteriors (the MLPG inputs of the posterior-weighted
    approximation): ``P̄_t = Σ_m γ_tm D_m⁻¹``, ``mū_t = P̄_t⁻¹ Σ_m γ_tm D_m⁻¹ μ_tm`` (diagonal, per dimension).

    ``posteriors (T, M)``, ``means (T, M, Q)``, ``variances (M, Q)`` → ``(mean (T, Q), precision (T, Q))``."""
    prec = 1.0 / variances  # (M, Q)
    pbar = posteriors @ prec
    mbar = torch.einsum("tm,mq,tmq->tq", posteriors, prec, means) / pbar
    return mbar, pbar


def baum_welch_statistics(log_emissions: Tensor, log_transitions: Tensor, log_initial: Tensor,
                          lengths: Optional[Tensor] = None):
    """One Baum-Welch E-step of an ergodic HMM over a padded batch: ``log_emissions (B, T, S)``,
    ``log_transitions (S, S)``, ``log_initial (S,)`` → ``(log_likelihood (B,), gamma (B, T, S),
    xi (S, S) = Σ_b Σ_t ξ_t(i, j), first (S,) = Σ_b γ_0)``, from :func:`torchlip.functional.forward_backward`.

    The M-step is ``a_ij = ξ(i, j) / Σ_j ξ(i, j)`` and ``π_j = first_j / B``; the emissions' M-step is
    :func:`gmm_m_step` with ``γ`` as the responsibilities."""
    from torchlip.functional import forward_backward

    fb = forward_backward(log_emissions.to(_F64), log_transitions.to(_F64), log_initial.to(_F64), lengths,
                          return_transitions=True)
    return fb.log_likelihood, fb.state_posteriors, fb.transition_posteriors.sum(0), fb.state_posteriors[:, 0].sum(0)
