r"""Morph-target weights from lip features: a bounded, smoothness-regularised least-squares solve over frames.

For ``T`` frames, ``K`` morph targets and ``F`` lip features (opening, width, protrusion), the weights
``W (T, K)`` minimise

.. math::

    J(W) = \tfrac12 \sum_t \lVert S (A w_t - r_t) \rVert^2 + \tfrac12 \sum_t w_t^\top \mathrm{diag}(\rho) w_t
           + \tfrac{\lambda}{2} \sum_{t=1}^{T-1} \lVert w_t - w_{t-1} \rVert^2
    \qquad \text{subject to } \ell \le w_{t,k} \le u,

with ``A (F, K)`` what one unit of each target does to each feature, ``r_t (F,)`` the wanted feature change
from the rest pose, ``S = diag(s)`` the feature weights, ``ρ (K,)`` a ridge (which target is cheaper) and
``λ`` the smoothness. Written as a quadratic programme ``½ vec(W)ᵀ H vec(W) − vec(B)ᵀ vec(W)``:

.. math::  H = I_T \otimes M + \lambda\, L_T \otimes I_K, \qquad M = A^\top S^2 A + \mathrm{diag}(\rho),
           \qquad b_t = A^\top S^2 r_t,

where ``L_T`` is the path-graph Laplacian (``Dᵀ D`` of the first difference). Both factors are diagonalised in
closed form — ``M = Q diag(μ) Qᵀ`` (``eigh``) and ``L_T = P diag(σ) Pᵀ`` with ``P`` the orthonormal DCT-II basis,
``σ_j = 2 − 2 cos(π j / T)`` — so ``(H + c I)^{-1}`` applied to a ``(T, K)`` array is
``P [(Pᵀ R Q) ⊘ (λ σ_t + μ_k + c)] Qᵀ``: small matrix products for every frame at once (``P`` applied as a dense
matrix up to :data:`DENSE_DCT_MAX` frames, by FFTs beyond).

:func:`box_qp` solves the box-constrained programme with ADMM on that exact solve (``w``-step), a clip
(``z``-step) and a scaled dual, then *polishes*: on the free set of the ADMM answer it solves the
equality-constrained system exactly (preconditioned conjugate gradients on the masked ``H``) and keeps the
polished answer where it satisfies the KKT conditions. It is differentiable: its backward pass is the
implicit derivative at the solution — with free set ``F``, ``x_F = H_{FF}^{-1} g_F`` (``x = 0`` on the bounds)
gives ``∂L/∂B = x``, ``∂L/∂M = −sym(Σ_t x_t w_tᵀ)`` and ``∂L/∂λ = −⟨x, L_T W⟩``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["dct_basis", "dct_fft", "idct_fft", "laplacian_apply", "lsq_terms", "qp_objective", "box_qp", "retarget_weights"]


def dct_basis(T: int, dtype=torch.float64, device=None) -> tuple[Tensor, Tensor]:
    r"""``(P (T, T), σ (T,))``: the eigenvectors (columns) and eigenvalues of the path-graph Laplacian ``L_T``.

    .. math::  P_{t j} = c_j \cos\!\big(\pi j (t + \tfrac12) / T\big),\quad c_0 = \sqrt{1/T},\ c_{j>0} = \sqrt{2/T},
               \qquad \sigma_j = 2 - 2\cos(\pi j / T).
    """
    t = torch.arange(T, dtype=dtype, device=device)
    j = t.clone()
    P = torch.cos(math.pi * torch.outer(t + 0.5, j) / T) * math.sqrt(2.0 / T)
    P[:, 0] = math.sqrt(1.0 / T)
    return P, 2.0 - 2.0 * torch.cos(math.pi * j / T)


DENSE_DCT_MAX = 2048  # longer trajectories transform with FFTs (O(T log T)) instead of the dense (T, T) basis


def _scale(N, dtype, device):
    c = torch.full((N,), math.sqrt(2.0 / N), dtype=dtype, device=device)
    c[0] = math.sqrt(1.0 / N)
    return c


def dct_fft(x: Tensor) -> Tensor:
    """``Pᵀ x`` along dim ``-2`` (the orthonormal DCT-II) with one FFT of length ``T`` (Makhoul's reordering):
    ``v = (x_0, x_2, …, x_3, x_1)``, ``X_k = c_k Re(e^{−iπk/2T} FFT(v)_k)``. ``(..., T, K) -> (..., T, K)``."""
    xt = x.transpose(-1, -2)
    N = xt.shape[-1]
    v = torch.cat([xt[..., ::2], xt[..., 1::2].flip(-1)], dim=-1)
    k = torch.arange(N, dtype=x.dtype, device=x.device)
    X = (torch.fft.fft(v, dim=-1) * torch.exp(-1j * math.pi * k / (2 * N))).real * _scale(N, x.dtype, x.device)
    return X.transpose(-1, -2)


def idct_fft(y: Tensor) -> Tensor:
    """``P y`` along dim ``-2`` (the orthonormal DCT-III, the inverse of :func:`dct_fft`):
    ``x_n = Re Σ_k c_k y_k e^{iπk(2n+1)/2T}``, an inverse FFT of length ``2T``. ``(..., T, K) -> (..., T, K)``."""
    yt = y.transpose(-1, -2)
    N = yt.shape[-1]
    k = torch.arange(N, dtype=y.dtype, device=y.device)
    Y = (yt * _scale(N, y.dtype, y.device)) * torch.exp(1j * math.pi * k / (2 * N))
    return (torch.fft.ifft(Y, n=2 * N, dim=-1)[..., :N].real * (2 * N)).transpose(-1, -2)


def laplacian_apply(W: Tensor) -> Tensor:
    r"""``L_T W`` along the frame axis (``-2``): ``(L W)_t = (w_t - w_{t-1}) + (w_t - w_{t+1})`` with the
    missing neighbours of the first and last frames left out. ``(..., T, K) -> (..., T, K)``."""
    d = W[..., 1:, :] - W[..., :-1, :]  # (..., T-1, K): D W
    out = torch.zeros_like(W)
    out[..., 1:, :] += d
    out[..., :-1, :] -= d
    return out


def lsq_terms(A: Tensor, targets: Tensor, feature_weights: Tensor, ridge: Tensor) -> tuple[Tensor, Tensor]:
    r"""``(M (K, K), B (..., T, K))`` of the programme: ``M = Aᵀ S² A + diag(ρ)``, ``b_t = Aᵀ S² r_t``.

    Args:
        A: ``(F, K)`` feature change per unit weight of each target.
        targets: ``(..., T, F)`` wanted feature change ``r_t`` from the rest pose.
        feature_weights: ``(F,)`` the diagonal of ``S``.
        ridge: ``(K,)`` (or a scalar) ``ρ``.
    """
    s2 = feature_weights.to(A) ** 2
    M = A.T @ (s2[:, None] * A) + torch.diag(torch.broadcast_to(torch.as_tensor(ridge, dtype=A.dtype, device=A.device), (A.shape[1],)))
    return M, (targets * s2) @ A


def qp_objective(W: Tensor, M: Tensor, B: Tensor, smooth) -> Tensor:
    """``½ Σ_t w_tᵀ M w_t − Σ_t b_tᵀ w_t + (λ/2) Σ_t ||w_t − w_{t−1}||²`` (per leading batch element)."""
    d = W[..., 1:, :] - W[..., :-1, :]
    return (0.5 * ((W @ M) * W).sum((-1, -2)) - (B * W).sum((-1, -2))
            + 0.5 * smooth * (d * d).sum((-1, -2)))


def _hess(W, M, smooth):
    return W @ M + smooth * laplacian_apply(W)


def _masked_cg(M, smooth, rhs, free, x0, tol, max_iter):
    """Solve ``(H x)_F = rhs_F`` with ``x`` fixed to ``x0`` off ``F`` (``free``: bool, the shape of ``rhs``)."""
    f = free.to(rhs.dtype)
    x = x0.clone()
    r = f * (rhs - _hess(x, M, smooth))
    diag = (torch.diagonal(M) + 2.0 * smooth).expand_as(rhs)  # Jacobi (an upper bound of the Laplacian's diagonal)
    z = f * r / diag
    p = z.clone()
    rz = (r * z).sum((-1, -2), keepdim=True)
    norm0 = torch.sqrt((f * rhs * rhs).sum((-1, -2), keepdim=True)).clamp_min(1e-300)
    for _ in range(max_iter):
        if bool((torch.sqrt((r * r).sum((-1, -2), keepdim=True)) <= tol * norm0).all()):
            break
        Hp = f * _hess(p, M, smooth)
        pHp = (p * Hp).sum((-1, -2), keepdim=True)
        alpha = torch.where(pHp > 0, rz / pHp.clamp_min(1e-300), torch.zeros_like(pHp))
        x = x + alpha * p
        r = r - alpha * Hp
        z = f * r / diag
        rz_new = (r * z).sum((-1, -2), keepdim=True)
        beta = torch.where(rz > 0, rz_new / rz.clamp_min(1e-300), torch.zeros_like(rz))
        p = z + beta * p
        rz = rz_new
    return x


def _admm_setup(M, B):
    """``(μ, Q, (Pᵀ·, P·), σ)``: the spectra of ``M`` and ``L_T`` and the transforms to and from ``L_T``'s basis."""
    T = B.shape[-2]
    mu, Q = torch.linalg.eigh(M)
    P, sigma = dct_basis(T, B.dtype, B.device) if T <= DENSE_DCT_MAX else (None, None)
    if P is None:
        j = torch.arange(T, dtype=B.dtype, device=B.device)
        return mu, Q, (dct_fft, idct_fft), 2.0 - 2.0 * torch.cos(math.pi * j / T)
    return mu, Q, ((lambda x: P.T @ x), (lambda y: P @ y)), sigma


def _kkt_ok(w, z, M, B, smooth, lo, hi):
    """Per problem: ``w`` inside the box, and the gradient points out of the box where ``z`` sits on a bound."""
    g = _hess(w, M, smooth) - B
    slack = 1e-9 * max(float(B.abs().max()), 1.0)
    inside = ((w >= lo - 1e-12) & (w <= hi + 1e-12)).all(-1).all(-1)
    signs = (torch.where(z <= lo, g >= -slack, True) & torch.where(z >= hi, g <= slack, True)).all(-1).all(-1)
    return inside & signs


def _solve(M, B, smooth, lo, hi, tol, max_iter, rounds: int = 50):
    """ADMM in rounds of ``rounds`` iterations; after each, polish on the free set and stop where KKT holds."""
    mu, Q, (to_basis, from_basis), sigma = _admm_setup(M, B)
    eig = smooth * sigma[:, None] + mu[None, :]  # (T, K): the spectrum of H
    top = float(eig.max())
    bottom = max(float(eig.min()), 1e-6 * top, 1e-12)
    rho = math.sqrt(bottom * top)
    denom = eig + rho

    def solve(R):  # (H + rho I)^{-1} R
        return from_basis(((to_basis(R) @ Q) / denom) @ Q.T)

    z = torch.zeros_like(B).clamp(lo, hi)
    u = torch.zeros_like(B)
    scale = max(float(B.abs().max()), top * max(abs(lo), abs(hi)), 1e-300)
    alpha = 1.6  # over-relaxation
    best = z
    cg_iter = max(200, 4 * B.shape[-1] * B.shape[-2])
    for it in range(1, max_iter + 1):
        w = solve(B + rho * (z - u))
        wr = alpha * w + (1 - alpha) * z
        z_new = (wr + u).clamp(lo, hi)
        u = u + wr - z_new
        primal = float((w - z_new).abs().max())
        dual = rho * float((z_new - z).abs().max())
        z = z_new
        converged = primal * top <= tol * scale and dual <= tol * scale
        if it % rounds == 0 or converged or it == max_iter:
            free = (z > lo) & (z < hi)
            wp = _masked_cg(M, smooth, B, free, z, 1e-13, cg_iter)
            ok = _kkt_ok(wp, z, M, B, smooth, lo, hi)
            best = torch.where(ok[..., None, None], wp.clamp(lo, hi), z)
            if bool(ok.all()) or converged:
                break
    return best


class _BoxQP(torch.autograd.Function):
    @staticmethod
    def forward(ctx, M, B, smooth, lo, hi, tol, max_iter):
        with torch.no_grad():
            W = _solve(M, B, float(smooth), lo, hi, tol, max_iter)
        ctx.save_for_backward(M, W, smooth)
        ctx.lo, ctx.hi = lo, hi
        return W

    @staticmethod
    def backward(ctx, G):
        M, W, smooth = ctx.saved_tensors
        free = (W > ctx.lo) & (W < ctx.hi)
        with torch.no_grad():
            x = _masked_cg(M, float(smooth), G, free, torch.zeros_like(G), 1e-13, max(200, 4 * G.shape[-1] * G.shape[-2]))
            xw = (x.transpose(-1, -2) @ W)
            while xw.dim() > 2:
                xw = xw.sum(0)
            gM = -0.5 * (xw + xw.T)
            gs = -(x * laplacian_apply(W)).sum().reshape(smooth.shape)
        return gM, x, gs, None, None, None, None


def box_qp(M: Tensor, B: Tensor, smooth: float | Tensor = 0.0, lower: float = 0.0, upper: float = 1.0,
           tol: float = 1e-10, max_iter: int = 5000) -> Tensor:
    r"""``argmin_W ½ Σ_t w_tᵀ M w_t − Σ_t b_tᵀ w_t + (λ/2) Σ_t ||w_t − w_{t−1}||²`` subject to ``lower ≤ W ≤ upper``.

    Args:
        M: ``(K, K)`` symmetric positive definite (per-frame Hessian).
        B: ``(..., T, K)`` linear terms; leading dimensions are independent problems.
        smooth: ``λ ≥ 0``.
        tol: ADMM stopping tolerance (relative), before the exact polish on the free set.

    Returns:
        ``(..., T, K)``; differentiable in ``M``, ``B`` and ``smooth`` (implicit derivative at the solution).
    """
    if M.dim() != 2 or M.shape[0] != M.shape[1] or B.dim() < 2 or B.shape[-1] != M.shape[0]:
        raise ValueError(f"box_qp: M must be (K, K) and B (..., T, K), got {tuple(M.shape)} and {tuple(B.shape)}")
    if B.shape[-2] == 0:
        raise ValueError("box_qp: no frames")
    if not (torch.isfinite(M).all() and torch.isfinite(B).all()):
        raise ValueError("box_qp: M and B must be finite (a NaN or inf in the targets?)")
    if not lower < upper:
        raise ValueError("box_qp: lower must be < upper")
    smooth = torch.as_tensor(smooth, dtype=B.dtype, device=B.device)
    if smooth.dim() != 0 or not float(smooth.detach()) >= 0:
        raise ValueError("box_qp: smooth must be a scalar >= 0")
    return _BoxQP.apply(M, B.to(M.dtype), smooth, float(lower), float(upper), tol, max_iter)


def retarget_weights(A: Tensor, targets: Tensor, feature_weights: Tensor, ridge, smooth: float | Tensor = 0.0,
                     lower: float = 0.0, upper: float = 1.0) -> Tensor:
    r"""Morph-target weights ``(..., T, K)`` that reach the feature changes ``targets (..., T, F)`` (module
    docstring): :func:`lsq_terms` then :func:`box_qp`. Differentiable in ``A``, ``targets``, the weights,
    the ridge and ``smooth``."""
    if A.dim() != 2 or targets.shape[-1] != A.shape[0] or feature_weights.shape != (A.shape[0],):
        raise ValueError(f"retarget_weights: A must be (F, K), targets (..., T, F), feature_weights (F,); got "
                         f"{tuple(A.shape)}, {tuple(targets.shape)}, {tuple(feature_weights.shape)}")
    if not torch.isfinite(targets).all():
        raise ValueError("retarget_weights: the target trajectory holds NaN or inf")
    M, B = lsq_terms(A, targets.to(A.dtype), feature_weights, ridge)
    return box_qp(M, B, smooth, lower, upper)
