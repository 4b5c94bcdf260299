"""Dense reference implementations used as oracles by the MLPG tests (no banded structure, no tricks)."""

from __future__ import annotations

import torch

from torchlip.windows import as_windows


def dense_W(T: int, windows, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(K*T, T)`` window matrix (rows ordered window-major) and a ``(K*T,)`` mask of usable rows.

    A row is usable when every frame of its support ``t-left .. t+right`` lies inside the sequence and is
    valid (the HTS boundary/MSD rule), and its own frame is valid.
    """
    windows = as_windows(windows)
    K = len(windows)
    if valid is None:
        valid = torch.ones(T, dtype=torch.bool)
    W = torch.zeros(K * T, T, dtype=torch.float64)
    use = torch.zeros(K * T, dtype=torch.bool)
    for k, w in enumerate(windows):
        for t in range(T):
            ok = True
            for j, c in enumerate(w.coefficients):
                u = t - w.left + j
                if u < 0 or u >= T or not bool(valid[u]):
                    ok = False
                elif c != 0.0:
                    W[k * T + t, u] = c
            use[k * T + t] = ok
    return W, use


def dense_normal_equations(mean, precision, windows, valid=None):
    """``R = W^T P W`` and ``r = W^T P mu`` over the existing frames, dense: ``mean, precision (T, K)``.

    Returns ``(R, r, idx)`` with ``idx`` the indices of the existing frames (the unknowns)."""
    T, K = mean.shape
    if valid is None:
        valid = torch.ones(T, dtype=torch.bool)
    W, use = dense_W(T, windows, valid)
    mu = mean.T.reshape(-1).to(torch.float64)
    p = precision.T.reshape(-1).to(torch.float64) * use
    idx = valid.nonzero().flatten()
    Wv = W[:, idx]
    return Wv.T @ (p[:, None] * Wv), Wv.T @ (p * mu), idx


def dense_mlpg(mean: torch.Tensor, precision: torch.Tensor, windows, valid: torch.Tensor | None = None):
    """One sequence, one dimension: ``mean, precision (T, K)`` -> ``c (T,)`` by a dense solve over the
    existing frames (frames that do not exist are removed, and come out as 0)."""
    R, r, idx = dense_normal_equations(mean, precision, windows, valid)
    c = torch.zeros(mean.shape[0], dtype=torch.float64)
    c[idx] = torch.linalg.solve(R, r)
    return c


def dense_trajectory_ll(c: torch.Tensor, mean, precision, windows, valid=None) -> torch.Tensor:
    """``log N(c_v; R^{-1} r, R^{-1})`` over the existing frames ``v``, by a dense multivariate normal."""
    R, r, idx = dense_normal_equations(mean, precision, windows, valid)
    dist = torch.distributions.MultivariateNormal(torch.linalg.solve(R, r), precision_matrix=R)
    return dist.log_prob(c[idx].to(torch.float64))


def dense_per_sequence(mean, precision, windows, lengths=None, mask=None):
    """Batched oracle: loop over batch elements and dimensions calling :func:`dense_mlpg`."""
    windows = as_windows(windows)
    K = len(windows)
    B, T, KD = mean.shape
    D = KD // K
    precision = precision.expand(B, T, KD)
    out = torch.zeros(B, T, D, dtype=torch.float64)
    for b in range(B):
        L = T if lengths is None else int(lengths[b])
        for d in range(D):
            valid = torch.zeros(T, dtype=torch.bool)
            valid[:L] = True
            if mask is not None:
                m = mask[b] if mask.dim() == 2 else mask[b, :, d]
                valid &= m
            cols = [k * D + d for k in range(K)]
            out[b, :, d] = dense_mlpg(mean[b][:, cols], precision[b][:, cols], windows, valid)
    return out

