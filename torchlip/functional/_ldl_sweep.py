"""Compiled banded LDL^T sweeps (numba); the CPU engine of :mod:`torchlip.functional.banded`.

Layout ("lanes last", the natural layout of ``(B, T, K*D)`` features): ``G`` groups of ``L`` independent
systems, time along axis 1 and the systems of a group innermost, float64 and C-contiguous:

* ``band (G, T, w, L)``: upper band, ``band[g, t, o, l] = A_{g,l}[t, t+o]`` for ``o < w = p + 1``;
* ``lower (G, T, w, L)``: unit lower factor by columns, ``lower[g, j, o, l] = L[j+o, j]`` (``o >= 1``);
* ``diag (G, T, L)``: the ``D`` of ``A = L D L^T``.

Each sweep is the textbook ``O(T p^2)`` recursion (Golub & Van Loan, band LDL^T; Takahashi, Fagan & Chen
1973 for the band of the inverse). A single system's sweep is a chain of dependent divisions, so the
kernels advance the ``L`` systems of a group together (independent chains overlap in the pipeline) and run
groups in parallel threads.
"""

from __future__ import annotations

import numpy as np
import numba
from numba import njit, prange

# numba's OpenMP layer would be a second OpenMP runtime beside PyTorch's; its idle threads spin and starve
# torch's own threads on small machines. The work-queue layer does not spin.
if numba.config.THREADING_LAYER == "default":
    numba.config.THREADING_LAYER = "workqueue"

__all__ = ["ldl_factor", "ldl_solve", "ldl_inverse_band", "mlpg_forward", "mlpg_gradients"]


@njit(cache=True)
def _factor_group(a, adiag, diag, worst):
    """In-place band LDL^T of one group: ``a (T, w, L)`` holds the upper band of ``A`` on entry and the unit
    lower factor by columns on exit (``a[j, o, l] = L[j+o, j]``); ``adiag (T, L)`` is ``A``'s diagonal (for the
    relative pivots); writes ``diag`` (``D``) and ``worst[l] = min_t D[t] / A[t, t]``.

    Loops are ordered with the lanes innermost so that every step is a vector operation over the group.
    """
    T, w, L = a.shape
    inv = np.empty(L)
    for l in range(L):
        worst[l] = np.inf
    for j in range(T):
        kmax = min(w - 1, T - 1 - j)
        for l in range(L):
            dj = a[j, 0, l]
            d0 = adiag[j, l]
            r = dj / d0 if d0 > 0 else (dj if dj <= 0 else np.inf)
            worst[l] = r if not (r >= worst[l]) else worst[l]  # NaN-propagating minimum
            diag[j, l] = dj
            a[j, 0, l] = 1.0
            inv[l] = 1.0 / dj if dj > 0 else 0.0
        for o in range(1, kmax + 1):
            for l in range(L):
                a[j, o, l] *= inv[l]
        for o in range(kmax + 1, w):
            for l in range(L):
                a[j, o, l] = 0.0
        # Schur update of the trailing window: A[j+a, j+b] -= L[j+a, j] L[j+b, j] d_j.
        for a1 in range(1, kmax + 1):
            for b1 in range(a1, kmax + 1):
                for l in range(L):
                    a[j + a1, b1 - a1, l] -= a[j, a1, l] * diag[j, l] * a[j, b1, l]


@njit(cache=True)
def _solve_group(lower, diag, x):
    """In place ``x <- A^{-1} x`` for one group, ``x (T, L)``: sweep with ``L``, scale by ``D``, back with ``L^T``."""
    T, w, L = lower.shape
    for j in range(T):
        kmax = min(w - 1, T - 1 - j)
        for o in range(1, kmax + 1):
            for l in range(L):
                x[j + o, l] -= lower[j, o, l] * x[j, l]
    for j in range(T):
        for l in range(L):
            x[j, l] /= diag[j, l]
    for j in range(T - 1, -1, -1):
        kmax = min(w - 1, T - 1 - j)
        for o in range(1, kmax + 1):
            for l in range(L):
                x[j, l] -= lower[j, o, l] * x[j + o, l]


@njit(cache=True)
def _assemble_group(mean, prec, valid, coef, left, right, band, rhs, ok):
    """MLPG normal equations of one group: ``band <- W^T P W`` (+ identity rows for frames that do not exist),
    ``rhs <- W^T P mu``, ``ok[t, k, l]`` = the row's whole support exists. Returns flags of bad used rows:
    1 = non-finite precision, 2 = negative precision, 4 = non-finite mean. Unused rows never contribute."""
    T, K, L = mean.shape
    J = coef.shape[1]
    h = (J - 1) // 2
    w = band.shape[1]
    # missing[t] = number of frames before t that do not exist, so a support [a, b] exists iff
    # missing[b + 1] == missing[a].
    missing = np.zeros((T + 1, L), dtype=np.int64)
    for t in range(T):
        for l in range(L):
            missing[t + 1, l] = missing[t, l] + (0 if valid[t, l] else 1)
            rhs[t, l] = 0.0
            band[t, 0, l] = 0.0 if valid[t, l] else 1.0
        for o in range(1, w):
            for l in range(L):
                band[t, o, l] = 0.0
    pu = np.empty(L)
    pm = np.empty(L)
    nonfinite_p = np.zeros(L)
    nonfinite_m = np.zeros(L)
    lowest = np.zeros(L)
    for t in range(T):
        for k in range(K):
            lk = left[k]
            rk = right[k]
            if t - lk < 0 or t + rk >= T:
                for l in range(L):
                    ok[t, k, l] = False
                continue
            for l in range(L):
                use = missing[t + rk + 1, l] == missing[t - lk, l]
                ok[t, k, l] = use
                p = prec[t, k, l] if use else 0.0
                m = mean[t, k, l] if use else 0.0
                nonfinite_p[l] += p * 0.0  # NaN iff some used p is NaN or infinite
                nonfinite_m[l] += m * 0.0
                lowest[l] = min(lowest[l], p)
                pu[l] = p
                pm[l] = p * m
            for s1 in range(-lk, rk + 1):
                c1 = coef[k, h + s1]
                if c1 == 0.0:
                    continue
                for l in range(L):
                    rhs[t + s1, l] += c1 * pm[l]
                for s2 in range(s1, rk + 1):
                    cc = c1 * coef[k, h + s2]
                    if cc == 0.0:
                        continue
                    for l in range(L):
                        band[t + s1, s2 - s1, l] += cc * pu[l]
    flag = 0
    for l in range(L):
        if nonfinite_p[l] != 0.0:
            flag |= 1
        elif lowest[l] < 0:
            flag |= 2
        if nonfinite_m[l] != 0.0:
            flag |= 4
    return flag


@njit(parallel=True, cache=True)
def ldl_factor(band, lower, diag, rel_pivot):
    """Factor every system (``band`` untouched); ``rel_pivot (G, L)`` = smallest ``D[t] / A[t, t]``
    (``<= 0`` or tiny: singular)."""
    for g in prange(band.shape[0]):
        lower[g] = band[g]
        _factor_group(lower[g], band[g, :, 0, :], diag[g], rel_pivot[g])


@njit(parallel=True, cache=True)
def ldl_solve(lower, diag, rhs, out):
    """``out = A^{-1} rhs`` for ``rhs (G, T, L)``."""
    for g in prange(rhs.shape[0]):
        out[g] = rhs[g]
        _solve_group(lower[g], diag[g], out[g])


@njit(parallel=True, cache=True)
def ldl_inverse_band(lower, diag, out):
    """Band of ``S = A^{-1}``: ``out[g, t, o, l] = S[t, t+o]``, by the backward Takahashi recursion

    ``S[j, j+a] = -sum_o L[j+o, j] S[j+o, j+a]`` (``a = 1..p``),  ``S[j, j] = 1/d_j - sum_o L[j+o, j] S[j+o, j]``,
    which only ever reads entries of ``S`` inside the band.
    """
    G, T, w, L = lower.shape
    for g in prange(G):
        for j in range(T - 1, -1, -1):
            kmax = min(w - 1, T - 1 - j)
            for l in range(L):
                for a1 in range(1, kmax + 1):
                    s = 0.0
                    for o in range(1, kmax + 1):
                        # S[j+o, j+a1] from band storage (symmetric).
                        if o <= a1:
                            v = out[g, j + o, a1 - o, l]
                        else:
                            v = out[g, j + a1, o - a1, l]
                        s -= lower[g, j, o, l] * v
                    out[g, j, a1, l] = s
                for a1 in range(kmax + 1, w):
                    out[g, j, a1, l] = 0.0
                s = 1.0 / diag[g, j, l]
                for o in range(1, kmax + 1):
                    s -= lower[g, j, o, l] * out[g, j, o, l]
                out[g, j, 0, l] = s


@njit(parallel=True, cache=True)
def mlpg_forward(mean, prec, valid, coef, left, right, rdiag, rhs, ok, status, lower, diag, rel_pivot, c):
    """Assemble, factor and solve every group while it is hot in cache.

    ``mean, prec (G, T, K, L)``, ``valid (G, T, L)``; writes ``lower (G, T, w, L)`` (the band of ``R`` is
    assembled there and factored in place), ``rdiag`` (``R``'s diagonal), ``rhs, diag, c (G, T, L)``,
    ``ok (G, T, K, L)``, ``status (G,)`` (input flags) and ``rel_pivot (G, L)``. A group with bad inputs is
    left unsolved, and systems with a non-positive pivot get ``c = 0``: the caller raises.
    """
    G, T, K, L = mean.shape
    for g in prange(G):
        status[g] = _assemble_group(mean[g], prec[g], valid[g], coef, left, right, lower[g], rhs[g], ok[g])
        rdiag[g] = lower[g, :, 0, :]
        _factor_group(lower[g], rdiag[g], diag[g], rel_pivot[g])
        c[g] = rhs[g]
        if status[g] != 0:
            continue
        _solve_group(lower[g], diag[g], c[g])
        for l in range(L):
            if not (rel_pivot[g, l] > 0):
                for t in range(T):
                    c[g, t, l] = 0.0


@njit(parallel=True, cache=True)
def mlpg_gradients(mean, ok, prec, coef, left, right, lower, diag, c, grad_c, grad_mean, grad_prec):
    """Backward of MLPG: ``lam = R^{-1} dL/dc`` by one more sweep on the stored factor (``grad_c (G, T, L)``
    is overwritten with ``lam``), then on used rows ``grad_mean[g,t,k,l] = p (W_k lam)_t`` and
    ``grad_prec[g,t,k,l] = (W_k lam)_t (mu - (W_k c)_t)``; zero elsewhere."""
    G, T, K, L = mean.shape
    J = coef.shape[1]
    h = (J - 1) // 2
    for g in prange(G):
        lam = grad_c[g]
        _solve_group(lower[g], diag[g], lam)
        for t in range(T):
            for k in range(K):
                for l in range(L):
                    if not ok[g, t, k, l]:
                        grad_mean[g, t, k, l] = 0.0
                        grad_prec[g, t, k, l] = 0.0
                        continue
                    wl = 0.0
                    wc = 0.0
                    for s in range(-left[k], right[k] + 1):
                        cf = coef[k, h + s]
                        wl += cf * lam[t + s, l]
                        wc += cf * c[g, t + s, l]
                    grad_mean[g, t, k, l] = prec[g, t, k, l] * wl
                    grad_prec[g, t, k, l] = wl * (mean[g, t, k, l] - wc)
