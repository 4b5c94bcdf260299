"""Compiled (numba) Viterbi recursion on CPU for :func:`torchlip.functional.hmm.viterbi`.

The same recursion as the tensor path, ``delta_t(j) = e_t(j) + max_k [delta_{t-1}(src(j, k)) + W(j, k)]``
with ``src(j, k) = j - left + k`` (banded) or ``k`` (dense), in float64, one sequence per thread; ties go
to the lowest ``k`` (the lowest-numbered predecessor) and, at the end, to the lowest state. Memory: the
backpointers, ``(T, S)`` int32 per sequence.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from torchlip.functional._ldl_sweep import _Kernel

__all__ = ["viterbi_paths"]


@njit(cache=True)
def _one(em, init, W, final, left, banded, T, out):
    S = em.shape[1]
    K = W.shape[1]
    NEG = -np.inf
    back = np.empty((max(T - 1, 1), S), dtype=np.int32)
    prev = np.empty(S)
    cur = np.empty(S)
    for j in range(S):
        prev[j] = init[j] + em[0, j]
    for t in range(1, T):
        for j in range(S):
            best = NEG
            arg = -1
            for k in range(K):
                i = j - left + k if banded else k
                if i < 0 or i >= S:
                    continue
                v = prev[i] + W[j, k]
                if v > best:
                    best = v
                    arg = i
            cur[j] = best + em[t, j]
            back[t - 1, j] = arg if arg >= 0 else 0
        for j in range(S):
            prev[j] = cur[j]
    best = NEG
    arg = -1
    for j in range(S):
        v = prev[j] + final[j]
        if v > best:
            best = v
            arg = j
    if arg < 0:
        for t in range(T):
            out[t] = -1
        return NEG
    out[T - 1] = arg
    for t in range(T - 1, 0, -1):
        arg = back[t - 1, arg]
        out[t - 1] = arg
    return best


@_Kernel
def viterbi_paths(em, init, W, final, lengths, left, banded, paths, best):
    """``em (T, B, S)``, ``init/final (B, S)``, ``W (B, S, K)``, ``lengths (B,)`` → ``paths (B, T)``, ``best (B,)``.

    Call with ``work=`` and ``groups=`` (sequences): one sequence runs serially, so no thread pool is woken
    (whose spinning workers would slow the tensor ops that follow on a small machine)."""
    T, B, S = em.shape
    for b in prange(B):
        L = lengths[b]
        e = np.ascontiguousarray(em[:L, b, :])
        best[b] = _one(e, init[b], W[b], final[b], left, banded, L, paths[b])
        if not np.isfinite(best[b]):
            for t in range(L):
                paths[b, t] = -1
