"""Compiled unit-loop Viterbi (numba); the CPU engine of :mod:`torchlip.functional.decode`.

One sequence is decoded by :func:`_decode_one`; :func:`unit_loop_decode` runs the sequences of a batch in
parallel threads (a :class:`~torchlip.functional._ldl_sweep._Kernel` twin: serial for small problems).
All scores are float64; emissions are read in their own dtype (float32 or float64) and widened per element.

Recursion (``delta_t(g)``: best score of a partial hypothesis in emitting state ``g`` after frame ``t``;
``p(g)`` the position of ``g`` in its unit ``u(g)``; ``A`` the banded transitions, ``s`` the LM scale and
``P`` the insertion penalty)::

    delta_t(g)  = e_t(g) + max( max_{k <= p(g)} delta_{t-1}(g - k) + A[g - k, k],
                                tok_t(u(g)) + log_entry(g)          if p(g) < entry_width )
    x_t(u)      = max_{p : E_u - p < K} delta_t(off_u + p) + A[off_u + p, E_u - p]        (exit token)
    tok_{t+1}(v) = max_u (x_t(u) + s log P(v | u)) + P,     tok_0(v) = s log P(v | <s>) + P
    best        = max_u x_{L-1}(u) + s log P(</s> | u)

Backpointers, per sequence of ``L`` frames: ``bp (L, N)`` int8 (the winning ``k``, ``-1`` for an entry),
``pred (L, U)`` int32 (the unit whose exit token entered ``v`` at frame ``t``; ``U`` for the sentence start) and
``xpos (L, U)`` int32 (the position from which ``u`` exited after frame ``t``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from torchlip.functional._ldl_sweep import _Kernel

__all__ = ["unit_loop_decode"]


@njit(cache=True)
def _decode_one(em, L, trans, entry, sunit, spos, uoff, unum, slm, penalty, entry_width, beam,
                path, seg_unit, seg_start):
    """Decode ``em (T, N)`` up to frame ``L``; writes ``path (T,)`` and the segments (in order) into
    ``seg_unit``/``seg_start``; returns ``(best score, number of units)`` (``(-inf, 0)``: no path)."""
    N = em.shape[1]
    K = trans.shape[1]
    U = uoff.shape[0]
    neg = -np.inf
    prev = np.full(N, neg)
    cur = np.full(N, neg)
    tok = np.empty(U)
    xt = np.full(U, neg)
    live = np.empty(U, np.int64)
    bp = np.empty((L, N), np.int8)
    pred = np.empty((L, U), np.int32)
    xpos = np.empty((L, U), np.int32)
    for v in range(U):
        tok[v] = slm[U, v] + penalty
        pred[0, v] = U
    for t in range(L):
        # emitting states: within-unit moves, or entry from the unit-boundary token
        for g in range(N):
            p = spos[g]
            best = neg
            arg = -1
            if t > 0:
                kmax = min(K - 1, p)
                for k in range(kmax + 1):
                    c = prev[g - k] + trans[g - k, k]
                    if c > best:
                        best = c
                        arg = k
            if p < entry_width:
                c = tok[sunit[g]] + entry[g]
                if c > best:
                    best = c
                    arg = -1
            bp[t, g] = arg
            cur[g] = best + np.float64(em[t, g])
        if beam < np.inf:
            top = neg
            for g in range(N):
                if cur[g] > top:
                    top = cur[g]
            floor = top - beam
            for g in range(N):
                if cur[g] < floor:
                    cur[g] = neg
        # exit tokens
        nlive = 0
        for u in range(U):
            off = uoff[u]
            E = unum[u]
            best = neg
            arg = -1
            for p in range(max(0, E - K + 1), E):
                c = cur[off + p] + trans[off + p, E - p]
                if c > best:
                    best = c
                    arg = p
            xt[u] = best
            xpos[t, u] = arg
            if best > neg:
                live[nlive] = u
                nlive += 1
        # unit boundary: best predecessor exit for every next unit (bigram, scale, penalty)
        if t + 1 < L:
            pt = pred[t + 1]
            for v in range(U):
                tok[v] = neg
                pt[v] = -1
            for i in range(nlive):  # rows of the bigram are contiguous: the inner loop runs over v
                u = live[i]
                x = xt[u]
                row = slm[u]
                for v in range(U):
                    c = x + row[v]
                    if c > tok[v]:
                        tok[v] = c
                        pt[v] = u
            for v in range(U):
                tok[v] += penalty
        prev, cur = cur, prev
    # sentence end
    best = neg
    u = -1
    for w in range(U):
        c = xt[w] + slm[w, U]
        if c > best:
            best = c
            u = w
    if not best > neg:
        return neg, 0
    # backtrack
    t = L - 1
    g = uoff[u] + xpos[t, u]
    n = 0
    while True:
        path[t] = g
        k = bp[t, g]
        if k >= 0:
            g -= k
            t -= 1
            continue
        seg_unit[n] = u
        seg_start[n] = t
        n += 1
        if t == 0:
            break
        u = pred[t, u]
        t -= 1
        g = uoff[u] + xpos[t, u]
    for i in range(n // 2):
        j = n - 1 - i
        seg_unit[i], seg_unit[j] = seg_unit[j], seg_unit[i]
        seg_start[i], seg_start[j] = seg_start[j], seg_start[i]
    return best, n


@_Kernel
def unit_loop_decode(em, lengths, trans, entry, sunit, spos, uoff, unum, slm, penalty, entry_width, beam,
                     path, seg_unit, seg_start, scores, counts):
    """Decode every sequence of ``em (B, T, N)``: ``path (B, T)`` (pre-filled with ``-1``), segments
    ``seg_unit``/``seg_start (B, T)``, ``scores (B,)`` and ``counts (B,)``. Each sequence allocates its own
    backpointers (``L (N + 8 U)`` bytes), freed when it is done."""
    for b in prange(em.shape[0]):
        s, n = _decode_one(em[b], lengths[b], trans, entry, sunit, spos, uoff, unum, slm, penalty, entry_width,
                           beam, path[b], seg_unit[b], seg_start[b])
        scores[b] = s
        counts[b] = n
