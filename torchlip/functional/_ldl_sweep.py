"""Compiled banded LDL^T sweeps (numba); the CPU engine of :mod:`torchlip.functional.banded`.

Layout: ``G`` groups of ``L`` independent systems (for MLPG: batch elements x feature dimensions), time
before lanes, float64 and C-contiguous:

* ``band (G, w, T, L)``: upper band by diagonals, ``band[g, o, t, l] = A_{g,l}[t, t+o]`` for ``o < w = p + 1``;
* ``lower (G, w, T, L)``: unit lower factor by diagonals, ``lower[g, o, j, l] = L[j+o, j]`` (``o >= 1``);
* ``diag (G, T, L)``: the ``D`` of ``A = L D L^T``.

Each sweep is the textbook ``O(T p^2)`` recursion (Golub & Van Loan, band LDL^T; Takahashi, Fagan & Chen
1973 for the band of the inverse). A single system's sweep is a chain of dependent divisions, so the
kernels advance the ``L`` systems of a group together (independent chains overlap in the pipeline; the
lane loop is innermost and contiguous) and run groups in parallel threads. Assembly of the MLPG normal
equations is a handful of shifted ``axpy`` passes over whole ``(T, L)`` planes.
"""

from __future__ import annotations

import functools
import types

import numpy as np
from numba import njit, prange


_BLOCK = 256  # frames per assembly block


class _Kernel:
    """A kernel compiled twice: on one thread for small problems, on numba's thread pool for large ones.

    Handing a small problem to a thread pool costs more than it saves (waking the threads), and a single
    group cannot be split, so ``work`` (systems x frames) and ``groups`` pick the version: the pool from
    ``PARALLEL_FROM x scale`` system-frames. (Measured on 2 cores: 20 000 system-frames in 10 groups of the
    band kernels run 1.8x faster on the pool. The streaming kernels of ``_mlpg_kernel`` take ``scale = 32``:
    a system-frame costs them ~13 ns, and at 20 000 system-frames (B = 10, T = 1000, D = 2) the pool was
    1.2-1.6x slower than one thread on a busy 2-core machine.)
    """

    PARALLEL_FROM = 1 << 12

    def __init__(self, fn, scale: int = 1, **options):
        self.serial = njit(cache=True, **options)(fn)
        twin = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_parallel", fn.__defaults__,
                                  fn.__closure__)
        twin.__qualname__ = fn.__qualname__ + "_parallel"  # its own on-disk cache entry
        self.parallel = njit(parallel=True, cache=True, **options)(twin)
        self.scale = scale
        functools.update_wrapper(self, fn)

    @classmethod
    def compiled(cls, scale: int = 1, **options):
        """Decorator with a pool threshold ``scale`` and numba options, e.g. ``error_model="numpy"``."""
        return lambda fn: cls(fn, scale, **options)

    def __call__(self, *args, work: int, groups: int):
        parallel = work >= self.PARALLEL_FROM * self.scale and groups > 1
        return (self.parallel if parallel else self.serial)(*args)

__all__ = ["ldl_factor", "ldl_solve", "ldl_inverse_band", "mlpg_forward", "mlpg_gradients"]


@njit(cache=True)
def _factor_rows(a, adiag, diag, worst, j0, j1):
    """Rows ``j0 .. j1-1`` of the in-place band LDL^T of one group: ``a (w, T, L)`` holds the upper band of
    ``A`` on entry and the unit lower factor on exit (``a[o, j, l] = L[j+o, j]``, ``a[0] = 1``); ``adiag
    (T, L)`` is ``A``'s diagonal (for the relative pivots); writes ``diag`` (``D``) and folds
    ``D[t] / A[t, t]`` into the running minimum ``worst (L,)``. Rows must be factored in order; a row's band
    must be complete (the Schur updates it sends to the next ``p`` rows are additive, so those rows may
    still be receiving their own entries).

    With several lanes the lane loop is innermost (every step a vector operation over the group); with
    few lanes one system at a time runs faster than short lane loops.
    """
    w, T, L = a.shape
    if L < 4:
        for l in range(L):
            wl = worst[l]
            for j in range(j0, j1):
                kmax = min(w - 1, T - 1 - j)
                dj = a[0, j, l]
                d0 = adiag[j, l]
                r = dj / d0 if d0 > 0 else (np.inf if dj > 0 else dj)  # NaN or <= 0: kept
                wl = r if (wl == wl and not (r >= wl)) else wl  # NaN-sticky minimum: once NaN, stays NaN
                diag[j, l] = dj
                a[0, j, l] = 1.0
                inv = 1.0 / dj if dj > 0 else 0.0
                for o in range(1, kmax + 1):
                    a[o, j, l] *= inv
                for o in range(kmax + 1, w):
                    a[o, j, l] = 0.0
                for a1 in range(1, kmax + 1):
                    la = a[a1, j, l] * dj
                    for b1 in range(a1, kmax + 1):
                        a[b1 - a1, j + a1, l] -= la * a[b1, j, l]
            worst[l] = wl
        return
    inv = np.empty(L)
    for j in range(j0, j1):
        kmax = min(w - 1, T - 1 - j)
        for l in range(L):
            dj = a[0, j, l]
            d0 = adiag[j, l]
            r = dj / d0 if d0 > 0 else (np.inf if dj > 0 else dj)  # NaN or <= 0: kept
            wl = worst[l]
            worst[l] = r if (wl == wl and not (r >= wl)) else wl
            diag[j, l] = dj
            a[0, j, l] = 1.0
            inv[l] = 1.0 / dj if dj > 0 else 0.0
        for o in range(1, kmax + 1):
            for l in range(L):
                a[o, j, l] *= inv[l]
        for o in range(kmax + 1, w):
            for l in range(L):
                a[o, j, l] = 0.0
        # Schur update of the trailing window: A[j+a, j+b] -= L[j+a, j] L[j+b, j] d_j.
        for a1 in range(1, kmax + 1):
            for b1 in range(a1, kmax + 1):
                for l in range(L):
                    a[b1 - a1, j + a1, l] -= a[a1, j, l] * diag[j, l] * a[b1, j, l]


@njit(cache=True)
def _factor_group(a, adiag, diag, worst):
    """The whole in-place band LDL^T of one group (see :func:`_factor_rows`)."""
    for l in range(worst.shape[0]):
        worst[l] = np.inf
    _factor_rows(a, adiag, diag, worst, 0, a.shape[1])


@njit(cache=True, error_model="numpy")
def _forward_rows(lower, diag, rhs, y, j0, j1):
    """Rows ``j0 .. j1-1`` of ``L D z = rhs``, in order: ``y`` holds minus the updates pushed so far;
    row ``j`` becomes ``y_j = rhs_j + y_j``, pushes ``-L[j+o, j] y_j`` to the next rows, and ends as
    ``z_j = y_j / d_j`` (``inf``/``NaN`` for a zero pivot, not an exception: the caller checks the pivots)."""
    w, T, L = lower.shape
    for j in range(j0, j1):
        kmax = min(w - 1, T - 1 - j)
        for l in range(L):
            y[j, l] += rhs[j, l]
        for o in range(1, kmax + 1):
            for l in range(L):
                y[j + o, l] -= lower[o, j, l] * y[j, l]
        for l in range(L):
            y[j, l] /= diag[j, l]


@njit(cache=True)
def _backward_rows(lower, x):
    """``L^T x = z`` in place, from the last row up."""
    w, T, L = lower.shape
    for j in range(T - 1, -1, -1):
        kmax = min(w - 1, T - 1 - j)
        for o in range(1, kmax + 1):
            for l in range(L):
                x[j, l] -= lower[o, j, l] * x[j + o, l]


@njit(cache=True)
def _solve_group(lower, diag, x):
    """In place ``x <- A^{-1} x`` for one group, ``x (T, L)``: ``L D z = x``, then ``L^T x = z``."""
    T, L = x.shape
    y = np.zeros((T, L))
    _forward_rows(lower, diag, x, y, 0, T)
    x[:] = y
    _backward_rows(lower, x)


@njit(cache=True)
def _axpy_shifted(y, x, alpha, shift, start, stop, offset):
    """``y[t + shift] += alpha * x[t - offset]`` for ``start <= t < stop``, on ``(T, L)`` planes."""
    L = x.shape[1]
    if L < 4:  # few lanes: run along time (measured: ~2x faster for L = 2)
        for l in range(L):
            for t in range(start, stop):
                y[t + shift, l] += alpha * x[t - offset, l]
        return
    for t in range(start, stop):
        for l in range(L):
            y[t + shift, l] += alpha * x[t - offset, l]


@njit(cache=True, fastmath={"reassoc", "nsz"})
def _scan(x):
    """``(any NaN or infinite, any negative)`` of a flat array: a sum of ``x * 0`` is NaN iff some ``x`` is
    NaN or infinite. Reassociation (and only that: NaN and Inf keep their meaning) lets the sums vectorise."""
    acc = 0.0
    neg = 0.0
    for i in range(x.size):
        acc += x[i] * 0.0
        neg += 1.0 if x[i] < 0 else 0.0
    return acc != 0.0, neg > 0


@njit(cache=True)
def _rows_lanewise(mean, prec, missing, complete, lk, rk, k, t0, t1, pu, pm):
    """The row pass of :func:`_assemble_block` for few lanes: one lane at a time, along time."""
    T, K, L = mean.shape
    for l in range(L):
        for t in range(t0, t1):
            i = t - t0
            a0 = t - lk
            b1 = t + rk + 1
            use = a0 >= 0 and b1 <= T and (complete or missing[b1, l] == missing[a0, l])
            if use:
                p = prec[t, k, l]
                pu[i, l] = p
                pm[i, l] = p * mean[t, k, l]
            else:
                pu[i, l] = 0.0
                pm[i, l] = 0.0


@njit(cache=True)
def _assemble_start(length, mask, band, rhs, missing):
    """Zero the band and right-hand side of one group, put identity rows at frames that do not exist
    (``t >= length`` or not ``mask[t, l]``) and fill ``missing (T+1, L)``: the number of such frames before
    ``t``, so that a support ``[a, b]`` exists iff ``missing[b + 1] == missing[a]``. Returns whether every
    frame exists."""
    w, T, L = band.shape
    band[:] = 0.0
    rhs[:] = 0.0
    count = missing.shape[0] == T + 1  # a (1, L) placeholder when every frame is known to exist
    complete = True
    for t in range(T):
        for l in range(L):
            there = t < length and mask[t, l]
            if count:
                missing[t + 1, l] = missing[t, l] + (0 if there else 1)
            if not there:
                band[0, t, l] = 1.0
                complete = False
    return complete


@njit(cache=True)
def _assemble_block(mean, prec, missing, complete, coef, left, right, band, rhs, pu, pm, t0, t1):
    """Add the rows ``t0 .. t1-1`` of every window to the MLPG normal equations of one group:
    ``band (w, T, L) += W^T P W`` and ``rhs (T, L) += W^T P mu`` over the used rows (a row is used when its
    whole support exists). ``pu, pm (>= t1-t0, L)`` are work planes. Unused rows
    are never read. Returns flags of bad used rows: 1 = non-finite precision, 2 = negative precision,
    4 = non-finite mean."""
    T, K, L = mean.shape
    J = coef.shape[1]
    h = (J - 1) // 2
    flag = 0
    for k in range(K):
        # Used precision and precision x mean of window k's rows (zero on unused rows).
        if L < 4:
            _rows_lanewise(mean, prec, missing, complete, left[k], right[k], k, t0, t1, pu, pm)
        else:
            for t in range(t0, t1):
                i = t - t0
                a0 = t - left[k]
                b1 = t + right[k] + 1
                if a0 < 0 or b1 > T:
                    for l in range(L):
                        pu[i, l] = 0.0
                        pm[i, l] = 0.0
                elif complete:
                    for l in range(L):
                        p = prec[t, k, l]
                        pu[i, l] = p
                        pm[i, l] = p * mean[t, k, l]
                else:
                    for l in range(L):
                        use = missing[b1, l] == missing[a0, l]
                        pu[i, l] = prec[t, k, l] if use else 0.0
                        pm[i, l] = prec[t, k, l] * mean[t, k, l] if use else 0.0
        n = (t1 - t0) * L
        nonfinite, negative = _scan(pu.reshape(pu.size)[:n])
        if nonfinite:
            flag |= 1
        elif negative:
            flag |= 2
        if not nonfinite and _scan(pm.reshape(pm.size)[:n])[0]:
            flag |= 4
        # R += W_k^T diag(pu) W_k and r += W_k^T pm, one shifted axpy per pair of taps.
        start, stop = max(t0, left[k]), min(t1, T - right[k])
        for s1 in range(-left[k], right[k] + 1):
            c1 = coef[k, h + s1]
            if c1 == 0.0:
                continue
            _axpy_shifted(rhs, pm, c1, s1, start, stop, t0)
            for s2 in range(s1, right[k] + 1):
                cc = c1 * coef[k, h + s2]
                if cc != 0.0:
                    _axpy_shifted(band[s2 - s1], pu, cc, s1, start, stop, t0)
    return flag


@_Kernel
def ldl_factor(band, lower, diag, rel_pivot):
    """Factor every system (``band`` untouched); ``rel_pivot (G, L)`` = smallest ``D[t] / A[t, t]``
    (``<= 0`` or tiny: singular)."""
    for g in prange(band.shape[0]):
        lower[g] = band[g]
        _factor_group(lower[g], band[g, 0], diag[g], rel_pivot[g])


@_Kernel
def ldl_solve(lower, diag, rhs, out):
    """``out = A^{-1} rhs`` for ``rhs (G, T, L)``."""
    for g in prange(rhs.shape[0]):
        out[g] = rhs[g]
        _solve_group(lower[g], diag[g], out[g])


@_Kernel
def ldl_inverse_band(lower, diag, out):
    """Band of ``S = A^{-1}``: ``out[g, o, t, l] = S[t, t+o]``, by the backward Takahashi recursion

    ``S[j, j+a] = -sum_o L[j+o, j] S[j+o, j+a]`` (``a = 1..p``),  ``S[j, j] = 1/d_j - sum_o L[j+o, j] S[j+o, j]``,
    which only ever reads entries of ``S`` inside the band.
    """
    G, w, T, L = lower.shape
    for g in prange(G):
        for j in range(T - 1, -1, -1):
            kmax = min(w - 1, T - 1 - j)
            for l in range(L):
                for a1 in range(1, kmax + 1):
                    s = 0.0
                    for o in range(1, kmax + 1):
                        # S[j+o, j+a1] from band storage (symmetric).
                        if o <= a1:
                            v = out[g, a1 - o, j + o, l]
                        else:
                            v = out[g, o - a1, j + a1, l]
                        s -= lower[g, o, j, l] * v
                    out[g, a1, j, l] = s
                for a1 in range(kmax + 1, w):
                    out[g, a1, j, l] = 0.0
                s = 1.0 / diag[g, j, l]
                for o in range(1, kmax + 1):
                    s -= lower[g, o, j, l] * out[g, o, j, l]
                out[g, 0, j, l] = s


@_Kernel
def mlpg_forward(mean, prec, lengths, mask, coef, left, right, keep, lower, diag, rel_pivot, c, status):
    """Assemble, factor and solve every group, block by block so that a long sequence passes through the
    cache once on the way down (assembly, factorisation and forward substitution of a block of frames
    follow each other) and once on the way up (back substitution).

    ``mean, prec (G, T, K, L)``, ``lengths (G,)``, ``mask (G, T, L)`` (any strides); writes ``c (G, T, L)``,
    ``rel_pivot (G, L)`` and ``status (G,)`` (input flags, see :func:`_assemble_block`). With ``keep`` the
    factor is written to ``lower (G, w, T, L)`` and ``diag (G, T, L)`` (the band of ``R`` is assembled in
    ``lower`` and factored in place); otherwise it lives in scratch space and those arguments are unused.
    Systems with a non-positive pivot get ``c = 0``: the caller raises.
    """
    G, T, K, L = mean.shape
    w = 1
    for k in range(K):
        w = max(w, left[k] + right[k] + 1)
    reach = 0  # rows of R still receive entries from windows up to this many frames later
    for k in range(K):
        reach = max(reach, left[k])
    for g in prange(G):
        TB = min(T, _BLOCK)
        pu = np.empty((TB, L))
        pm = np.empty((TB, L))
        everything = lengths[g] >= T
        for t in range(T):
            for l in range(L):
                everything = everything and mask[g, t, l]
        missing = np.zeros((1 if everything else T + 1, L), dtype=np.int32)
        rdiag = np.empty((T, L))
        rhs = np.empty((T, L))
        if keep:
            a = lower[g]
            dg = diag[g]
        else:
            a = np.empty((w, T, L))
            dg = np.empty((T, L))
        complete = _assemble_start(lengths[g], mask[g], a, rhs, missing)
        worst = rel_pivot[g]
        for l in range(L):
            worst[l] = np.inf
        y = c[g]
        y[:] = 0.0
        flag = 0
        done = 0  # rows whose diagonal has been recorded
        factored = 0  # rows factored and forward-substituted
        for t0 in range(0, T, TB):
            t1 = min(T, t0 + TB)
            flag |= _assemble_block(mean[g], prec[g], missing, complete, coef, left, right, a, rhs, pu, pm,
                                    t0, t1)
            # Rows below `ready` have all their entries; a row can be factored once the p rows its Schur
            # update reaches are ready too (their diagonals recorded before any update lands).
            ready = T if t1 == T else max(0, t1 - reach)
            for r in range(done, ready):
                for l in range(L):
                    rdiag[r, l] = a[0, r, l]
            done = ready
            upto = T if t1 == T else max(factored, ready - (w - 1))
            _factor_rows(a, rdiag, dg, worst, factored, upto)
            _forward_rows(a, dg, rhs, y, factored, upto)
            factored = upto
        status[g] = flag
        _backward_rows(a, y)
        for l in range(L):
            if not (worst[l] > 0):
                for t in range(T):
                    y[t, l] = 0.0


@_Kernel
def mlpg_gradients(mean, prec, lengths, mask, coef, left, right, lower, diag, c, grad_c, grad_mean, grad_prec):
    """Backward of MLPG: ``lam = R^{-1} dL/dc`` by one more sweep on the stored factor (``grad_c (G, T, L)``
    is zeroed on frames that do not exist, then overwritten with ``lam``), then on used rows
    ``grad_mean[g,t,k,l] = p (W_k lam)_t`` and ``grad_prec[g,t,k,l] = (W_k lam)_t (mu - (W_k c)_t)``;
    zero elsewhere (rows are used when their window's support exists, as in the forward pass)."""
    G, T, K, L = mean.shape
    J = coef.shape[1]
    h = (J - 1) // 2
    for g in prange(G):
        missing = np.zeros((T + 1, L), dtype=np.int32)
        for t in range(T):
            for l in range(L):
                there = t < lengths[g] and mask[g, t, l]
                missing[t + 1, l] = missing[t, l] + (0 if there else 1)
        lam = grad_c[g]
        for t in range(T):
            for l in range(L):
                if missing[t + 1, l] != missing[t, l]:
                    lam[t, l] = 0.0
        _solve_group(lower[g], diag[g], lam)
        if L >= 4:  # lanes innermost: every step a vector operation over the group
            wl = np.empty(L)
            wc = np.empty(L)
            for t in range(T):
                for k in range(K):
                    a0 = t - left[k]
                    b1 = t + right[k] + 1
                    if a0 < 0 or b1 > T:
                        for l in range(L):
                            grad_mean[g, t, k, l] = 0.0
                            grad_prec[g, t, k, l] = 0.0
                        continue
                    for l in range(L):
                        wl[l] = 0.0
                        wc[l] = 0.0
                    for s in range(-left[k], right[k] + 1):
                        cf = coef[k, h + s]
                        if cf != 0.0:
                            for l in range(L):
                                wl[l] += cf * lam[t + s, l]
                                wc[l] += cf * c[g, t + s, l]
                    for l in range(L):
                        if missing[b1, l] == missing[a0, l]:
                            grad_mean[g, t, k, l] = prec[g, t, k, l] * wl[l]
                            grad_prec[g, t, k, l] = wl[l] * (mean[g, t, k, l] - wc[l])
                        else:
                            grad_mean[g, t, k, l] = 0.0
                            grad_prec[g, t, k, l] = 0.0
            continue
        for l in range(L):  # few lanes: one at a time, along time
            for t in range(T):
                for k in range(K):
                    a0 = t - left[k]
                    b1 = t + right[k] + 1
                    if a0 < 0 or b1 > T or missing[b1, l] != missing[a0, l]:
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
