r"""Compiled global-variance iterations of :func:`torchlip.functional.mlpg_gv` (numba), one system at a time.

The GV objective couples the frames of one dimension of one sequence only (``v(c)`` is a per-dimension
variance), so each of the ``B D`` systems iterates on its own: HTS Engine's Newton steps with the diagonal
Hessian approximation and the adaptive step size, exactly the tensor recursion of ``mlpg_gv`` (see its
docstring for the maths), but as scalar loops over the ``T`` frames of a system instead of ~25 tensor
operations per iteration on the whole batch, whose dispatch overhead dominates at the lip stream's ``D = 2``.
Per system and iteration: ``W x`` (rows ``t, k``: ``sum_s w_k[s] x[t+s]``), ``W^T (p_e * W x)`` (frames ``u``:
``sum_k sum_s w_k[s] y[u-s, k]``), the mean and variance over existing frames, the objective and the
direction, then the accept / halve rule. Sums run frame by frame (float64), so results agree with the tensor
path to rounding, not bit for bit.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["gv_iterate"]


@numba.njit(cache=True, nogil=True)
def _objective_direction(x, rhs, pe, rdiag, valid, coef, h, w, gm, gp, omega, n, y, rc, direction):  # pragma: no cover
    T, K = pe.shape
    J = coef.shape[1]
    m = 0.0
    for t in range(T):
        m += x[t] * valid[t]
    m /= n
    v = 0.0
    for t in range(T):
        e = x[t] - m
        v += e * e * valid[t]
    v /= n
    # y = p_e * (W x)
    for t in range(T):
        for k in range(K):
            acc = 0.0
            for j in range(J):
                u = t + j - h
                if 0 <= u < T:
                    acc += coef[k, j] * x[u]
            y[t, k] = pe[t, k] * acc
    # rc = W^T y
    for u in range(T):
        acc = 0.0
        for j in range(J):
            t = u - (j - h)
            if 0 <= t < T:
                for k in range(K):
                    acc += coef[k, j] * y[t, k]
        rc[u] = acc
    hmm = 0.0
    dv = -2.0 * gp * (v - gm) / n
    for t in range(T):
        hmm += w * (rhs[t] - 0.5 * rc[t]) * x[t] * valid[t]
        e = x[t] - m
        grad = w * (rhs[t] - rc[t]) + omega * dv * e
        hess = -w * rdiag[t] - omega * 2.0 / (n * n) * ((n - 1.0) * gp * (v - gm) + 2.0 * gp * e * e)
        d = -grad / hess if hess < 0 else grad
        direction[t] = d * valid[t]
    return hmm - 0.5 * omega * gp * (v - gm) * (v - gm)


@numba.njit(cache=True, nogil=True)
def gv_iterate(c, rhs, pe, rdiag, valid, coef, h, w, gm, gp, omega, n, iterations, step):  # pragma: no cover
    """Iterate every system of ``c (B, T, D)`` in place (float64 arrays: ``rhs, rdiag, valid (B, T, D)``,
    ``pe (B, T, K, D)``, ``coef (K, 2h+1)``, ``w, gm, gp, n (B, D)``)."""
    B, T, D = c.shape
    K = pe.shape[2]
    x = np.empty(T)
    cand = np.empty(T)
    d = np.empty(T)
    d_new = np.empty(T)
    y = np.empty((T, K))
    rc = np.empty(T)
    r_ = np.empty(T)
    pe_ = np.empty((T, K))
    rd_ = np.empty(T)
    va_ = np.empty(T)
    for b in range(B):
        for dd in range(D):
            for t in range(T):
                x[t] = c[b, t, dd]
                r_[t] = rhs[b, t, dd]
                rd_[t] = rdiag[b, t, dd]
                va_[t] = valid[b, t, dd]
                for k in range(K):
                    pe_[t, k] = pe[b, t, k, dd]
            args = (r_, pe_, rd_, va_, coef, h, w[b, dd], gm[b, dd], gp[b, dd], omega, n[b, dd], y, rc)
            obj = _objective_direction(x, *args, d)
            s = step
            for _ in range(iterations):
                for t in range(T):
                    cand[t] = x[t] + s * d[t]
                obj_new = _objective_direction(cand, *args, d_new)
                if obj_new >= obj:
                    for t in range(T):
                        x[t] = cand[t]
                        d[t] = d_new[t]
                    obj = obj_new
                    s *= 1.2
                else:
                    s *= 0.5
            for t in range(T):
                c[b, t, dd] = x[t]
