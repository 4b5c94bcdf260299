"""Compiled (numba) forward-backward and Viterbi on CPU: the CPU engine of :mod:`torchlip.functional.hmm`.

The same quantities as the tensor path, for one sequence of ``L`` frames and ``S`` states, in float64
(emissions are read in their own dtype, float32 or float64, and widened per element)::

    alpha_0(j)  = log a_{entry,j} + e_0(j)
    alpha_t(j)  = e_t(j) + logsumexp_{i in pred(j)} (alpha_{t-1}(i) + log a_ij)           t = 1 .. L-1
    log p(O)    = logsumexp_j (alpha_{L-1}(j) + log a_{j,exit})
    gamma_t(j)  = p(q_t = j | O),      xi(i, j) = sum_{t < L-1} p(q_t = i, q_{t+1} = j | O)
    delta_t(j)  = e_t(j) + max_{i in pred(j)} (delta_{t-1}(i) + log a_ij)                  (Viterbi)

with ``e_t(j) = log b_j(o_t)``; the posteriors come from the smoothing form of the backward pass (see
:func:`_one_fb`), which equals the ``beta`` recursion of the tensor path. Band structure is exploited for
both layouts: :func:`transition_structure` keeps, for every state, only the contiguous range of predecessors
``pred(j) = [ilo_j, ilo_j + inn_j)`` that holds finite ``log a_ij`` (a left-to-right model with maximum skip
``k``: ``k + 1`` of them, whether it is given dense ``(S, S)`` or banded ``(S, K)``), so a step costs
``O(S (k + 1))``. ``logsumexp`` of ``n`` terms is ``m + log1p(sum_{k != argmax} exp(c_k - m))``: ``n - 1``
exponentials and one ``log1p`` (none when one term is finite). A sequence with ``log p(O) = -inf`` gets zero
posteriors; padding frames (``t >= L``) are never read and get zero posteriors.

Emission values that are NaN or ``+inf`` on the frames read set ``status[b]`` (1: NaN, 2: +inf); the caller
raises. Sequences run one per thread in the ``parallel`` twins (see :class:`Twin`; Viterbi: one group of
sequences decoded side by side per thread); the kernels hold the GIL, so two Python threads never launch
the pool at once (which numba's workqueue layer does not support). Memory per sequence being processed: the
predecessor posteriors ``(L, S, Kf)`` float64 (forward-backward; ``Kf`` the widest predecessor range) or
backpointers ``(L, S)`` (Viterbi: int8 per lane in groups, int32 one at a time).
"""

from __future__ import annotations

import functools
import types

import numba
import numpy as np
from numba import njit, prange

__all__ = ["transition_structure", "forward_backward_batch", "viterbi_batch", "Twin"]


class Twin:
    """A batch kernel compiled twice: ``serial`` (the calling thread) and ``parallel`` (numba's pool, ``prange``).

    ``kernel(*args, threads=n)`` runs the serial twin for ``n <= 1`` and otherwise the parallel one on
    ``min(n, NUMBA_NUM_THREADS)`` threads; the caller decides (see ``_hmm_compiled._kernel_threads``).
    """

    def __init__(self, fn):
        self.serial = njit(cache=True)(fn)
        twin = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_parallel", fn.__defaults__,
                                  fn.__closure__)
        twin.__qualname__ = fn.__qualname__ + "_parallel"  # its own on-disk cache entry
        self.parallel = njit(parallel=True, cache=True)(twin)
        functools.update_wrapper(self, fn)

    def __call__(self, *args, threads: int = 1):
        if threads <= 1:
            return self.serial(*args)
        before = numba.get_num_threads()
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        try:
            return self.parallel(*args)
        finally:
            numba.set_num_threads(before)


@njit(cache=True)
def transition_structure(A, banded):
    """Predecessor ranges of every state and their log weights.

    ``A (Bt, S, K)``: banded ``[i, k] = log a_{i,i+k}`` (entries with ``i + k >= S`` are not read) or dense
    ``(Bt, S, S)`` ``[i, j] = log a_ij``. Returns ``(ilo, inn, wf, status)``: the predecessors of ``j`` are
    ``ilo_j .. ilo_j + inn_j - 1`` (``ilo, inn (Bt, S)``, the smallest range holding every finite ``log a_ij``;
    ``inn_j = 0`` when there is none), ``wf (Bt, S, Kf)`` ``[j, k] = log a_{ilo_j + k, j}`` (``-inf`` beyond
    ``inn_j``), ``Kf = max inn_j``, and ``status`` 0, or 1 / 2 if an entry read is NaN / ``+inf``.
    """
    Bt, S, K = A.shape
    neg = -np.inf
    ilo = np.full((Bt, S), S, np.int64)
    ihi = np.full((Bt, S), -1, np.int64)
    inn = np.zeros((Bt, S), np.int64)
    Kf = 1
    status = 0
    for b in range(Bt):
        for i in range(S):
            for k in range(K):
                j = i + k if banded else k
                if j >= S:
                    break
                a = A[b, i, k]
                if not a < np.inf:
                    status = 1 if a != a else max(status, 2)
                if a > neg:
                    if i < ilo[b, j]:
                        ilo[b, j] = i
                    ihi[b, j] = i
        for j in range(S):
            if ihi[b, j] >= 0:
                inn[b, j] = ihi[b, j] - ilo[b, j] + 1
                Kf = max(Kf, inn[b, j])
            else:
                ilo[b, j] = 0
    wf = np.full((Bt, S, Kf), neg)
    for b in range(Bt):
        for j in range(S):
            for k in range(inn[b, j]):
                i = ilo[b, j] + k
                wf[b, j, k] = A[b, i, j - i] if banded else A[b, i, j]
    return ilo, inn, wf, status


@njit(cache=True)
def _lse_terms(x, lo, n, wf, j, P, t):
    """``logsumexp_k (x[lo + k] + wf[j, k])`` over ``k < n``, with the normalised terms (the softmax) in
    ``P[t, j, :n]`` (all zero when every term is ``-inf``, the result). Indexes the parent arrays (no views)."""
    if n == 1:
        c = x[lo] + wf[j, 0]
        P[t, j, 0] = 1.0 if c > -np.inf else 0.0
        return c
    if n == 2:  # the left-to-right case: one exp, one log1p
        a = x[lo] + wf[j, 0]
        c = x[lo + 1] + wf[j, 1]
        if a >= c:
            hi = a
            low = c
            khi = 0
        else:
            hi = c
            low = a
            khi = 1
        if hi == -np.inf:
            P[t, j, 0] = 0.0
            P[t, j, 1] = 0.0
            return hi
        if low == -np.inf:
            P[t, j, khi] = 1.0
            P[t, j, 1 - khi] = 0.0
            return hi
        r = np.exp(low - hi)
        inv = 1.0 / (1.0 + r)
        P[t, j, khi] = inv
        P[t, j, 1 - khi] = r * inv
        return hi + np.log1p(r)
    m = -np.inf
    arg = -1
    for k in range(n):
        c = x[lo + k] + wf[j, k]
        if c > m:
            m = c
            arg = k
    if arg < 0:
        for k in range(n):
            P[t, j, k] = 0.0
        return m
    s = 0.0
    for k in range(n):
        c = x[lo + k] + wf[j, k]
        if k == arg:
            P[t, j, k] = 1.0
        elif c > -np.inf:
            e = np.exp(c - m)
            P[t, j, k] = e
            s += e
        else:
            P[t, j, k] = 0.0
    inv = 1.0 / (1.0 + s)
    for k in range(n):
        P[t, j, k] *= inv
    return m + np.log1p(s)


@njit(cache=True)
def _one_fb(em, L, init, final, ilo, inn, wf, banded, want_gamma, want_xi, gamma, xi):
    """Forward-backward of one sequence of ``em (T, S)`` (``L`` frames); writes ``gamma (T, S)`` (every frame,
    zeros on padding) and adds ``xi (S, Kx)``; returns ``(log p(O), status)``.

    The backward pass runs on the forward pass's predecessor posteriors (the smoothing form)::

        P_t(j, k)         = p(q_{t-1} = ilo_j + k | q_t = j, o_0 .. o_t)
                          = exp(alpha_{t-1}(ilo_j + k) + log a_{ilo_j + k, j} - (alpha_t(j) - e_t(j)))
        gamma_{L-1}(j)    = softmax_j (alpha_{L-1}(j) + log a_{j,exit})
        xi_{t-1}(i, j)    = gamma_t(j) P_t(j, i - ilo_j)
        gamma_{t-1}(i)    = sum_j xi_{t-1}(i, j)

    which equals the beta recursion (``xi_t(i, j) = p(q_t = i, q_{t+1} = j | O)``, since given ``q_{t+1}`` the
    state ``q_t`` does not depend on later observations) and needs no exponential: ``P`` is the softmax the
    forward ``logsumexp`` computes anyway. Every quantity is a sum of non-negative products, so there is no
    cancellation; each frame of ``gamma`` is renormalised to sum to 1.
    """
    T, S = em.shape
    Kf = wf.shape[1]
    neg = -np.inf
    status = 0
    prev = np.empty(S)
    cur = np.empty(S)
    P = np.empty((L if want_gamma else 1, S, Kf))
    for j in range(S):
        e = np.float64(em[0, j])
        if not e < np.inf:
            status = 1 if e != e else max(status, 2)
        prev[j] = init[j] + e
    for t in range(1, L):
        tp = t if want_gamma else 0
        for j in range(S):
            e = np.float64(em[t, j])
            if not e < np.inf:
                status = 1 if e != e else max(status, 2)
            n = inn[j]
            if e == neg or n == 0:
                cur[j] = neg
                for k in range(n):
                    P[tp, j, k] = 0.0
            else:
                cur[j] = _lse_terms(prev, ilo[j], n, wf, j, P, tp) + e
        for j in range(S):
            prev[j] = cur[j]
    # log p(O) and gamma_{L-1}
    m = neg
    for j in range(S):
        c = prev[j] + final[j]
        cur[j] = c
        if c > m:
            m = c
    if m == neg:
        ll = neg
    else:
        z = 0.0
        for j in range(S):
            c = cur[j]
            cur[j] = np.exp(c - m) if c > neg else 0.0
            z += cur[j]
        ll = m + np.log(z)
        inv = 1.0 / z
        for j in range(S):
            cur[j] *= inv
    if not want_gamma:
        return ll, status
    for t in range(L, T):
        for j in range(S):
            gamma[t, j] = 0.0
    if ll == neg or status != 0:
        for t in range(L):
            for j in range(S):
                gamma[t, j] = 0.0
        return ll, status
    # backward: cur = gamma_t, prev = gamma_{t-1}
    for j in range(S):
        gamma[L - 1, j] = cur[j]
    for t in range(L - 1, 0, -1):
        for i in range(S):
            prev[i] = 0.0
        for j in range(S):
            g = cur[j]
            if g == 0.0:
                continue
            lo = ilo[j]
            for k in range(inn[j]):
                x = g * P[t, j, k]
                i = lo + k
                prev[i] += x
                if want_xi:
                    xi[i, j - i if banded else j] += x
        z = 0.0
        for i in range(S):
            z += prev[i]
        inv = 1.0 / z if z > 0.0 else 0.0
        for i in range(S):
            prev[i] *= inv
            gamma[t - 1, i] = prev[i]
        for i in range(S):
            cur[i] = prev[i]
    return ll, status


def forward_backward_batch(em, lengths, init, final, ilo, inn, wf, banded, want_gamma, want_xi,
                           gamma, xi, ll, status):
    """Every sequence of ``em (B, T, S)``: ``ll (B,)``, ``gamma (B, T, S)`` (if ``want_gamma``), ``xi (B, S, Kx)``
    (if ``want_xi``; zero on entry) and ``status (B,)``. ``init``, ``final (Bi, S)`` and the structure arrays
    (leading dim ``Bt``) are shared by the batch when their leading dim is 1."""
    B = em.shape[0]
    si = 1 if init.shape[0] > 1 else 0
    sf = 1 if final.shape[0] > 1 else 0
    st = 1 if wf.shape[0] > 1 else 0
    for b in prange(B):
        r, s = _one_fb(em[b], lengths[b], init[b * si], final[b * sf], ilo[b * st], inn[b * st], wf[b * st],
                       banded, want_gamma, want_xi, gamma[b], xi[b])
        ll[b] = r
        status[b] = s


forward_backward_batch = Twin(forward_backward_batch)


@njit(cache=True)
def _one_viterbi(em, L, init, final, ilo, inn, wf, path):
    """Viterbi of one sequence (ties to the lowest predecessor / final state); writes ``path (T,)``
    (``-1`` on padding and when there is no path); returns ``(best, status)``.

    Branch free in the data: the ``(max, +)`` step picks the winner with selects (the comparisons of a
    Viterbi step are unpredictable), ``delta`` alternates between two rows, and the emissions read
    (frames ``t < L``) are checked for NaN / ``+inf`` in one vectorised pass (:func:`_sum`) up front."""
    T, S = em.shape
    back = np.empty((max(L - 1, 1), S), np.int32)
    delta = np.empty((2, S))
    neg = -np.inf
    status = 0
    total = _sum(em.reshape(-1), L * S) if em.flags.c_contiguous else _sum_rows(em, L)
    if not (total < np.inf or total == neg):  # some NaN or +inf: find which
        for t in range(L):
            for j in range(S):
                e = np.float64(em[t, j])
                if not e < np.inf:
                    status = 1 if e != e else max(status, 2)
    for j in range(S):
        delta[0, j] = init[j] + np.float64(em[0, j])
    for t in range(1, L):  # no views inside the loop (each would cost a reference count)
        p = (t - 1) & 1
        q = t & 1
        for j in range(S):
            lo = ilo[j]
            n = inn[j]
            if n == 2:  # the left-to-right case: stay or come from the state before
                c0 = delta[p, lo] + wf[j, 0]
                c1 = delta[p, lo + 1] + wf[j, 1]
                up = c1 > c0
                best = c1 if up else c0
                arg = lo + 1 if up else lo
            elif n == 1:
                best = delta[p, lo] + wf[j, 0]
                arg = lo
            else:
                best = neg
                arg = 0
                for k in range(n):
                    c = delta[p, lo + k] + wf[j, k]
                    up = c > best
                    best = c if up else best
                    arg = lo + k if up else arg
            delta[q, j] = best + np.float64(em[t, j])
            back[t - 1, j] = arg
    p = (L - 1) & 1
    best = neg
    arg = -1
    for j in range(S):
        c = delta[p, j] + final[j]
        if c > best:
            best = c
            arg = j
    for t in range(L, T):
        path[t] = -1
    if arg < 0:
        for t in range(L):
            path[t] = -1
        return neg, status
    path[L - 1] = arg
    for t in range(L - 1, 0, -1):
        arg = back[t - 1, arg]
        path[t - 1] = arg
    return best, status


@njit(cache=True)
def _sum_rows(em, L):
    """``sum(em[:L])`` row by row (any strides; see :func:`_sum`)."""
    s = 0.0
    for t in range(L):
        s += _sum(em[t], em.shape[1])
    return s


@njit(cache=True, fastmath={"reassoc"})
def _sum(x, n):
    """``sum(x[:n])`` in any order (vectorised): NaN if ``x[:n]`` holds a NaN or both infinities, ``+inf`` if it
    holds ``+inf`` (or overflows), otherwise finite or ``-inf`` (reassociation keeps IEEE special values)."""
    s = 0.0
    for i in range(n):
        s += x[i]
    return s


@njit(cache=True)
def _viterbi_group(em, lengths, b0, G, init, final, ilo, inn, wf, paths, best, status):
    """Viterbi of the ``G`` sequences ``b0 .. b0 + G - 1`` of ``em (B, T, S)`` side by side (the lane loop
    innermost, so the ``(max, +)`` step is a vector operation over sequences); same recursion, ties and outputs
    as :func:`_one_viterbi`: writes ``paths[b0 : b0 + G]`` (rows of ``(B, T)``) and ``best``, ``status`` of
    those sequences.

    Per state the lanes share the union ``ulo_j .. ulo_j + n_j - 1`` of their predecessor ranges, with weights
    ``w (S, Ku, G)`` ``[j, k, g] = log a_{ulo_j + k, j}`` of lane ``g`` (``-inf`` outside the lane's own range);
    lanes whose sequence has ended are computed on the padding and never read. The emissions are read in
    place, ``e_t(j, g) = em[b0 + g, t, j]`` (one strided load per lane: cheaper than transposing them into
    lanes first). Every case of the step is a branch-free loop over lanes that the compiler vectorises::

        n_j = 1:  delta_t(j, g) = delta_{t-1}(ulo_j, g) + w(j, 0, g) + e_t(j, g)
        n_j = 2:  delta_t(j, g) = max(delta_{t-1}(ulo_j, g) + w(j, 0, g),
                                      delta_{t-1}(ulo_j + 1, g) + w(j, 1, g)) + e_t(j, g)
        n_j > 2:  the same maximum over k, kept with its argument in the rows ``run``, ``arg (G,)``
        n_j = 0:  delta_t(j, g) = -inf + e_t(j, g)

    (ties to the lowest ``k``; a left-to-right model, dense or banded, has only ``n_j <= 2``). ``delta (2, S,
    G)`` alternates between two rows; the backpointers ``back (Tg - 1, S, G)`` int8 hold the winning ``k``
    (the caller keeps ``Ku <= 127``)."""
    B, T, S = em.shape
    si = 1 if init.shape[0] > 1 else 0
    sf = 1 if final.shape[0] > 1 else 0
    st = 1 if wf.shape[0] > 1 else 0
    neg = -np.inf
    Tg = 1
    for g in range(G):
        Tg = max(Tg, lengths[b0 + g])
    ulo = np.full(S, S, np.int64)
    uhi = np.full(S, -1, np.int64)
    for g in range(G):
        bt = (b0 + g) * st
        for j in range(S):
            if inn[bt, j] > 0:
                ulo[j] = min(ulo[j], ilo[bt, j])
                uhi[j] = max(uhi[j], ilo[bt, j] + inn[bt, j] - 1)
    Ku = 1
    for j in range(S):
        if uhi[j] < 0:
            ulo[j] = 0
        Ku = max(Ku, uhi[j] - ulo[j] + 1)
    w = np.full((S, Ku, G), neg)
    for g in range(G):
        bt = (b0 + g) * st
        for j in range(S):
            for k in range(inn[bt, j]):
                w[j, ilo[bt, j] + k - ulo[j], g] = wf[bt, j, k]
    delta = np.empty((2, S, G))  # delta_{t-1} and delta_t, alternating
    back = np.empty((max(Tg - 1, 1), S, G), np.int8)  # [t - 1, j, g]: the winning k of delta_t(j, g)
    run = np.empty(G)  # a state with more than two predecessors: the best score so far per lane ...
    arg = np.empty(G)  # ... and its offset k (float64: selects of one width vectorise)
    fbest = np.full(G, neg)
    farg = np.full(G, -1, np.int64)
    order = np.argsort(lengths[b0 : b0 + G], kind="mergesort")  # lanes by length
    done = 0
    # NaN / +inf among the emissions read (frames t < L), one contiguous pass per sequence
    nan = np.zeros(G, np.bool_)
    inf = np.zeros(G, np.bool_)
    for g in range(G):
        flat = em[b0 + g].reshape(-1)
        n = lengths[b0 + g] * S
        total = _sum(flat, n)
        if total < np.inf or total == -np.inf:  # no NaN, no +inf
            continue
        bad_nan = False
        bad_inf = False
        for x in range(n):
            v = flat[x]
            bad_nan |= v != v
            bad_inf |= v == np.inf
        nan[g] = bad_nan
        inf[g] = bad_inf
    # the group's emissions, lane g = sequence b0 + g: indexed from 0, the lane index is known non-negative
    # (em[b0 + g] would need a wraparound select per load, which stops the vectoriser)
    eg = em[b0 : b0 + G]
    for j in range(S):
        for g in range(G):
            delta[0, j, g] = init[(b0 + g) * si, j] + np.float64(eg[g, 0, j])
    # frames past a lane's end are computed on whatever the padding holds and never read back; frame 0 (set
    # above) only has its lanes of length 1 closed
    for t in range(Tg):
        q = t & 1
        p = 1 - q
        for j in range(S if t > 0 else 0):
            lo = ulo[j]
            n = uhi[j] - lo + 1
            if n == 2:
                for g in range(G):
                    c0 = delta[p, lo, g] + w[j, 0, g]
                    c1 = delta[p, lo + 1, g] + w[j, 1, g]
                    up = c1 > c0
                    delta[q, j, g] = (c1 if up else c0) + np.float64(eg[g, t, j])
                    back[t - 1, j, g] = up
            elif n == 1:
                for g in range(G):
                    delta[q, j, g] = delta[p, lo, g] + w[j, 0, g] + np.float64(eg[g, t, j])
                    back[t - 1, j, g] = 0
            elif n == 0:  # no predecessor in any lane
                for g in range(G):
                    delta[q, j, g] = neg + np.float64(eg[g, t, j])
                    back[t - 1, j, g] = 0
            else:  # the running max over k in rows of their own (vectorised over lanes, like the cases above)
                for g in range(G):
                    run[g] = delta[p, lo, g] + w[j, 0, g]
                    arg[g] = 0.0
                for k in range(1, n):
                    kf = np.float64(k)
                    for g in range(G):
                        c = delta[p, lo + k, g] + w[j, k, g]
                        better = c > run[g]
                        run[g] = c if better else run[g]
                        arg[g] = kf if better else arg[g]
                for g in range(G):
                    delta[q, j, g] = run[g] + np.float64(eg[g, t, j])
                    back[t - 1, j, g] = np.int8(arg[g])
        while done < G and lengths[b0 + order[done]] == t + 1:  # lanes whose last frame this is
            g = order[done]
            done += 1
            bf = (b0 + g) * sf
            for j in range(S):
                c = delta[q, j, g] + final[bf, j]
                if c > fbest[g]:
                    fbest[g] = c
                    farg[g] = j
    # backtrack, all lanes together (independent chains of dependent loads overlap)
    state = np.empty(G, np.int64)
    for g in range(G):
        b = b0 + g
        status[b] = 1 if nan[g] else (2 if inf[g] else 0)
        best[b] = fbest[g]
        state[g] = farg[g]
        for t in range(lengths[b], T):
            paths[b, t] = -1
        if farg[g] < 0:
            for t in range(lengths[b]):
                paths[b, t] = -1
    for t in range(Tg - 1, -1, -1):
        for g in range(G):
            b = b0 + g
            a = state[g]
            if a < 0 or t >= lengths[b]:
                continue
            paths[b, t] = a
            if t > 0:
                state[g] = ulo[a] + back[t - 1, a, g]


@njit(cache=True)
def _union_width(ilo, inn, b0, G):
    """Width of the union of the predecessor ranges of sequences ``b0 .. b0 + G - 1`` (the widest state)."""
    st = 1 if ilo.shape[0] > 1 else 0
    S = ilo.shape[1]
    width = 1
    for j in range(S):
        lo = S
        hi = -1
        for g in range(G):
            bt = (b0 + g) * st
            if inn[bt, j] > 0:
                lo = min(lo, ilo[bt, j])
                hi = max(hi, ilo[bt, j] + inn[bt, j] - 1)
        width = max(width, hi - lo + 1)
    return width


def viterbi_batch(em, lengths, init, final, ilo, inn, wf, lanes, paths, best, status):
    """Every sequence of ``em (B, T, S)``: ``paths (B, T)`` int64, ``best (B,)`` (float64, or float32: the float64
    scores rounded), ``status (B,)`` (zero on entry).

    ``lanes > 1``: groups of ``lanes`` sequences decoded side by side (:func:`_viterbi_group`, int8
    backpointers: every state must have at most 127 predecessors), one group per thread; ``lanes = 1``: one
    sequence at a time (:func:`_one_viterbi`, int32 backpointers), one per thread. Returns whether some
    ``status`` is set (the caller raises)."""
    B = em.shape[0]
    if lanes <= 1:
        si = 1 if init.shape[0] > 1 else 0
        sf = 1 if final.shape[0] > 1 else 0
        st = 1 if wf.shape[0] > 1 else 0
        for b in prange(B):
            r, s = _one_viterbi(em[b], lengths[b], init[b * si], final[b * sf], ilo[b * st], inn[b * st],
                                wf[b * st], paths[b])
            best[b] = r
            status[b] = s
        return _any(status)
    groups = (B + lanes - 1) // lanes
    for q in prange(groups):
        b0 = q * lanes
        G = min(lanes, B - b0)
        if _union_width(ilo, inn, b0, G) <= 127:
            _viterbi_group(em, lengths, b0, G, init, final, ilo, inn, wf, paths, best, status)
        else:  # the union of the lanes' ranges is too wide for int8: one sequence at a time
            for g in range(G):
                _viterbi_group(em, lengths, b0 + g, 1, init, final, ilo, inn, wf, paths, best, status)
    return _any(status)


@njit(cache=True)
def _any(status):
    """Whether some entry of ``status`` is non-zero."""
    for b in range(status.shape[0]):
        if status[b] != 0:
            return True
    return False


viterbi_batch = Twin(viterbi_batch)
