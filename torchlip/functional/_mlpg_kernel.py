r"""Compiled MLPG for three-tap windows (numba): one streaming pass per system, everything in registers.

The windows of nearly every MLPG set (the seed's static, Δ and Δ², HTS's delta windows) reach at most one
frame to each side (``left, right <= 1``, taps ``w_k[-1], w_k[0], w_k[1]``), so ``R = W^T P W`` has
half-bandwidth ``p <= 2``. Then one pass over the frames of a system (batch element ``b``, dimension ``d``)
reads each row once, completes the band row of the frame before it, factors that row and substitutes it
forward, all in scalar registers, and a second pass substitutes back (finishing the gradients on the way in
the backward pass). There is no band array and no loop over lanes, so a batch with few dimensions (the lip
stream's ``D = 2``) costs no more per system than a wide one, which the band kernels of
:mod:`torchlip.functional._ldl_sweep` (``D`` systems side by side as lanes) cannot offer; those stay in
charge of wide batches (``D >= 8``, ``_mlpg_system._STREAM_BELOW_D``) and of windows that reach further. The ``N = B D`` systems run in
parallel threads when there are enough of them.

Complete systems (every frame exists: no ``lengths``/``mask`` cut, the usual case) go two at a time, with the
same arithmetic in three passes: :func:`_assemble` sums each system's band rows (as the streaming pass does,
three windows unrolled) into a scratch ``(4, T)`` band, :func:`_factor_solve_two` factors and solves both
systems in one loop and :func:`_solve_two` / :func:`_gradient_rows_two` do the backward. One system's
factorisation is a chain of dependent divisions (latency bound: ~7 ns a frame); two independent chains in
one loop overlap in the pipeline, and the assembly, free of that chain, runs at its own (throughput) pace.
The results are bit for bit those of the one-system path (the tests check it), so which path a system takes
does not show.

Maths, per system (Tokuda et al. 2000; Golub & Van Loan, band ``LDL^T``):

* rows: window ``k`` at frame ``t`` is *used* when its support ``t-left_k .. t+right_k`` lies inside
  ``0 .. T-1`` and every frame of it exists (``t < length`` and ``mask``); ``pe_k[t] = p_k[t]``,
  ``pm_k[t] = p_k[t] mu_k[t]`` on used rows, ``0`` elsewhere;
* row ``t`` adds ``w_k[s] w_k[s'] pe_k[t]`` to ``R[t+s, t+s']`` and ``w_k[s] pm_k[t]`` to ``r[t+s]``, so after
  row ``t`` the band row of frame ``u = t-1`` (``R[u, u]``, ``R[u, u+1]``, ``R[u, u+2]``, ``r[u]``) is complete;
  a frame that does not exist gets ``R[u, u] = 1`` and nothing else (it decouples and solves to ``0``);
* factor ``R = L D L^T`` (unit lower ``L`` with ``l1_u = L[u+1, u]``, ``l2_u = L[u+2, u]``)::

      d_u  = (R[u, u] - l2_{u-2} d_{u-2} l2_{u-2}) - l1_{u-1} d_{u-1} l1_{u-1}
      l1_u = (R[u, u+1] - l1_{u-1} d_{u-1} l2_{u-1}) / d_u,     l2_u = R[u, u+2] / d_u

  and the relative pivot ``min_u d_u / R[u, u]`` flags singular systems (``<= 0``: the caller raises);
* solve ``L z = r``, ``y = D^{-1} z``, ``L^T c = y``::

      z_u = (-l2_{u-2} z_{u-2} - l1_{u-1} z_{u-1}) + r_u,    c_u = (y_u - l1_u c_{u+1}) - l2_u c_{u+2}

* backward: ``lam = R^{-1} dL/dc`` by the same two substitutions with the kept factor; on used rows
  ``dL/dmu_k[t] = p_k[t] (W_k lam)[t]``, ``dL/dp_k[t] = (W_k lam)[t] (mu_k[t] - (W_k c)[t])``, zero elsewhere.

Numerics: the same recursions as the band kernels, in float64, but the band is summed row by row rather
than window by window and multiply-adds may be fused, so results agree with them (and with the cyclic
reduction engine) to rounding, typically within a few ulps, not bit for bit. Divisions by a zero pivot give
``inf``/``NaN`` instead of raising (numba's NumPy error model): such a system is flagged by its pivot and
zeroed.

Layouts (float64, the caller's natural ones): ``mean, prec (B, T, K, D)`` as flat storage ``mf, pf`` with
element strides ``ms, ps (4,)`` (broadcast and strided inputs need no copy), ``lengths (B,)``,
``mask (B, T, D)`` (read only when ``has_mask``), ``taps (K, 3)`` = ``w_k[-1], w_k[0], w_k[1]`` (zero outside
a window), ``left, right (K,)``; outputs ``c (B, T, D)``, ``rel_pivot (B, D)``, the factor
``lower (B, w, T, D)`` (``lower[b, o, t, d] = L[t+o, t]``, ``w = p + 1``) and ``diag (B, T, D)``, gradients
``(B, T, K, D)``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from torchlip.functional._ldl_sweep import _Kernel

__all__ = ["mlpg_forward", "mlpg_gradients"]


@njit(cache=True, error_model="numpy")
def _exists(t, T, length, has_mask, mask, b, d):
    """Frame ``t`` exists (``0 <= t < T``, ``t < length``, ``mask``)."""
    return 0 <= t < T and t < length and (not has_mask or mask[b, t, d])


@njit(cache=True, error_model="numpy")
def _complete(T, length, has_mask, mask, b, d):
    """Every frame of system ``(b, d)`` exists."""
    if length < T:
        return False
    if has_mask:
        for t in range(T):
            if not mask[b, t, d]:
                return False
    return True


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _forward_system(mf, ms, pf, ps, T, cf, left, right, length, has_mask, mask, b, d, l1s, l2s, ds, y):
    """Assemble, factor and forward-substitute system ``(b, d)``, then substitute back.

    ``cf (K, 9)``: per window the products ``w[-1]^2, w[-1]w[0], w[-1]w[1], w[-1], w[0]^2, w[0]w[1], w[0],
    w[1]^2, w[1]`` (what row ``t`` adds to ``R[t-1, t-1+o]``, ``r[t-1]``, ``R[t, t+o]``, ``r[t]``,
    ``R[t+1, t+1]``, ``r[t+1]`` per unit of ``pe``/``pm``). Writes the factor to ``l1s, l2s, ds (T,)`` and the
    solution to ``y (T,)`` (any strides); returns ``(flags, relative pivot)``, flags 1 = non-finite
    precision, 2 = negative precision, 4 = non-finite mean on a used row."""
    K = cf.shape[0]
    ms1, ms2, ps1, ps2 = ms[1], ms[2], ps[1], ps[2]
    mo = b * ms[0] + d * ms[3]
    po = b * ps[0] + d * ps[3]
    complete = _complete(T, length, has_mask, mask, b, d)
    chk_p = 0.0  # sums of x * 0: NaN iff some x is NaN or infinite
    chk_m = 0.0
    low = np.inf  # smallest used precision
    wn = np.inf  # relative pivot so far, as the fraction wn / wd (wd > 0): no division per frame
    wd = 1.0
    # Partial sums of the band rows of frames t-1 (p*), t (q*) and t+1 (s*).
    p00 = p01 = p02 = pr = 0.0
    q00 = q01 = qr = 0.0
    s00 = sr = 0.0
    # Factor and forward substitution of the two frames before u (u-1: *1, u-2: *2).
    l1_1 = l2_1 = d_1 = z_1 = 0.0
    l2_2 = d_2 = z_2 = 0.0
    ex_m = False
    ex_0 = complete or _exists(0, T, length, has_mask, mask, b, d)
    for t in range(T + 1):
        ex_p = complete or _exists(t + 1, T, length, has_mask, mask, b, d)
        if t < T and ex_0:
            every = complete and 1 <= t <= T - 2  # every window's row at t is used
            pb = po + t * ps1
            mb = mo + t * ms1
            for k in range(K):
                if not every:
                    lk = left[k]
                    rk = right[k]
                    if t - lk < 0 or t + rk > T - 1 or (lk > 0 and not ex_m) or (rk > 0 and not ex_p):
                        continue
                pv = pf[pb + k * ps2]
                qv = pv * mf[mb + k * ms2]
                chk_p += pv * 0.0
                chk_m += qv * 0.0
                low = min(low, pv)
                p00 += cf[k, 0] * pv
                p01 += cf[k, 1] * pv
                p02 += cf[k, 2] * pv
                pr += cf[k, 3] * qv
                q00 += cf[k, 4] * pv
                q01 += cf[k, 5] * pv
                qr += cf[k, 6] * qv
                s00 += cf[k, 7] * pv
                sr += cf[k, 8] * qv
        if t >= 1:  # frame u = t-1 is complete: factor it and substitute it forward
            u = t - 1
            a00 = p00 if ex_m else p00 + 1.0
            dj = (a00 - l2_2 * d_2 * l2_2) - l1_1 * d_1 * l1_1
            a01 = p01 - l1_1 * d_1 * l2_1
            if wn != wn:  # a NaN pivot so far: it stays
                pass
            elif a00 > 0:
                if not (dj * wd >= wn * a00):  # d_u / R[u, u] below the smallest so far (or NaN)
                    wn = dj
                    wd = a00
            elif not (dj > 0) and not (dj * wd >= wn):  # no diagonal to compare with: a NaN or non-positive pivot
                wn = dj
                wd = 1.0
            inv = 1.0 / dj if dj > 0 else 0.0
            l1 = a01 * inv
            l2 = p02 * inv
            z = (-(l2_2 * z_2) - l1_1 * z_1) + pr
            l1s[u] = l1
            l2s[u] = l2
            ds[u] = dj
            y[u] = z / dj
            l2_2, d_2, z_2 = l2_1, d_1, z_1
            l1_1, l2_1, d_1, z_1 = l1, l2, dj, z
        p00, p01, p02, pr = q00, q01, 0.0, qr
        q00, q01, qr = s00, 0.0, sr
        s00 = sr = 0.0
        ex_m, ex_0 = ex_0, ex_p
    x1 = x2 = 0.0
    for j in range(T - 1, -1, -1):
        x = (y[j] - l1s[j] * x1) - l2s[j] * x2
        y[j] = x
        x2, x1 = x1, x
    if not (chk_p == 0.0):
        flags = 1
    else:
        flags = (2 if low < 0.0 else 0) | (0 if chk_m == 0.0 else 4)
    return flags, wn / wd


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _acc(pv, qv, cf, k, p00, p01, p02, pr, q00, q01, qr, s00, sr):
    """Window ``k``'s row (``pe = pv``, ``pm = qv``) added to the partial band sums (see :func:`_forward_system`)."""
    return (p00 + cf[k, 0] * pv, p01 + cf[k, 1] * pv, p02 + cf[k, 2] * pv, pr + cf[k, 3] * qv, q00 + cf[k, 4] * pv,
            q01 + cf[k, 5] * pv, qr + cf[k, 6] * qv, s00 + cf[k, 7] * pv, sr + cf[k, 8] * qv)

@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _assemble(mf, mo, ms1, ms2, pf, po, ps1, ps2, T, cf, left, right, seed, band):
    """The band rows of a *complete* system (every frame exists; ``mo, po``: flat offsets of its first
    element), summed exactly as :func:`_forward_system` sums them: ``band[:, u] = R[u, u], R[u, u+1],
    R[u, u+2], r[u]`` (``band (4, T)``). Returns the flags of :func:`_forward_system`. Inside the sequence
    every window's row is used; three windows (the usual set) are then unrolled.

    ``seed``: the three windows have the zero products of the seed's (window 0 static, ``w_0[-1] = w_0[1] = 0``;
    window 1 a Δ, ``w_1[0] = 0``): their 11 zero terms are left out, 16 of the 27 multiply-adds remain. A zero
    term adds an exact zero to a finite sum, so the band is the same bit for bit, as long as the rows are
    finite (a system with flags is recomputed by :func:`_forward_system`)."""
    K = cf.shape[0]
    chk_p = 0.0
    chk_m = 0.0
    low = np.inf
    p00 = p01 = p02 = pr = 0.0
    q00 = q01 = qr = 0.0
    s00 = sr = 0.0
    three = K == 3
    for t in range(T + 1):
        if t < T:
            every = 1 <= t <= T - 2  # every window's row at t is used
            pb = po + t * ps1
            mb = mo + t * ms1
            if every and three:
                p0 = pf[pb]
                q0 = p0 * mf[mb]
                p1 = pf[pb + ps2]
                q1 = p1 * mf[mb + ms2]
                p2 = pf[pb + 2 * ps2]
                q2 = p2 * mf[mb + 2 * ms2]
                chk_p += p0 * 0.0
                chk_m += q0 * 0.0
                chk_p += p1 * 0.0
                chk_m += q1 * 0.0
                chk_p += p2 * 0.0
                chk_m += q2 * 0.0
                low = min(low, p0)
                low = min(low, p1)
                low = min(low, p2)
                if seed:  # the nonzero terms, in the order of the general sums
                    p00 += cf[1, 0] * p1
                    p00 += cf[2, 0] * p2
                    p01 += cf[2, 1] * p2
                    p02 += cf[1, 2] * p1
                    p02 += cf[2, 2] * p2
                    pr += cf[1, 3] * q1
                    pr += cf[2, 3] * q2
                    q00 += cf[0, 4] * p0
                    q00 += cf[2, 4] * p2
                    q01 += cf[2, 5] * p2
                    qr += cf[0, 6] * q0
                    qr += cf[2, 6] * q2
                    s00 += cf[1, 7] * p1
                    s00 += cf[2, 7] * p2
                    sr += cf[1, 8] * q1
                    sr += cf[2, 8] * q2
                else:
                    p00, p01, p02, pr, q00, q01, qr, s00, sr = _acc(p0, q0, cf, 0, p00, p01, p02, pr, q00, q01, qr,
                                                                    s00, sr)
                    p00, p01, p02, pr, q00, q01, qr, s00, sr = _acc(p1, q1, cf, 1, p00, p01, p02, pr, q00, q01, qr,
                                                                    s00, sr)
                    p00, p01, p02, pr, q00, q01, qr, s00, sr = _acc(p2, q2, cf, 2, p00, p01, p02, pr, q00, q01, qr,
                                                                    s00, sr)
            else:
                for k in range(K):
                    if not every and (t - left[k] < 0 or t + right[k] > T - 1):
                        continue
                    pv = pf[pb + k * ps2]
                    qv = pv * mf[mb + k * ms2]
                    chk_p += pv * 0.0
                    chk_m += qv * 0.0
                    low = min(low, pv)
                    p00, p01, p02, pr, q00, q01, qr, s00, sr = _acc(pv, qv, cf, k, p00, p01, p02, pr, q00, q01, qr,
                                                                    s00, sr)
        if t >= 1:
            u = t - 1
            band[0, u] = p00
            band[1, u] = p01
            band[2, u] = p02
            band[3, u] = pr
        p00, p01, p02, pr = q00, q01, 0.0, qr
        q00, q01, qr = s00, 0.0, sr
        s00 = sr = 0.0
    if not (chk_p == 0.0):
        return 1
    return (2 if low < 0.0 else 0) | (0 if chk_m == 0.0 else 4)


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _factor_solve_two(T, band_a, l1a, l2a, da, ya, band_b, l1b, l2b, db, yb):
    """Factor and solve two assembled systems (:func:`_assemble`) in one loop, with the arithmetic of
    :func:`_forward_system`: their chains of dependent divisions overlap in the pipeline, which one system
    alone, latency bound, cannot fill. Writes the factors ``l1, l2, d (T,)`` and the solutions ``y (T,)``
    (any strides); returns the two relative pivots."""
    al1_1 = al2_1 = ad_1 = al2_2 = ad_2 = az_1 = az_2 = 0.0
    bl1_1 = bl2_1 = bd_1 = bl2_2 = bd_2 = bz_1 = bz_2 = 0.0
    wna = wnb = np.inf
    wda = wdb = 1.0
    for u in range(T):
        a00 = band_a[0, u]
        dj = (a00 - al2_2 * ad_2 * al2_2) - al1_1 * ad_1 * al1_1
        a01 = band_a[1, u] - al1_1 * ad_1 * al2_1
        if wna != wna:  # a NaN pivot so far: it stays
            pass
        elif a00 > 0:
            if not (dj * wda >= wna * a00):
                wna = dj
                wda = a00
        elif not (dj > 0) and not (dj * wda >= wna):  # a NaN or non-positive pivot
            wna = dj
            wda = 1.0
        inv = 1.0 / dj if dj > 0 else 0.0
        l1 = a01 * inv
        l2 = band_a[2, u] * inv
        z = (-(al2_2 * az_2) - al1_1 * az_1) + band_a[3, u]
        l1a[u] = l1
        l2a[u] = l2
        da[u] = dj
        ya[u] = z / dj
        al2_2, ad_2, az_2 = al2_1, ad_1, az_1
        al1_1, al2_1, ad_1, az_1 = l1, l2, dj, z
        b00 = band_b[0, u]
        dj = (b00 - bl2_2 * bd_2 * bl2_2) - bl1_1 * bd_1 * bl1_1
        b01 = band_b[1, u] - bl1_1 * bd_1 * bl2_1
        if wnb != wnb:  # a NaN pivot so far: it stays
            pass
        elif b00 > 0:
            if not (dj * wdb >= wnb * b00):
                wnb = dj
                wdb = b00
        elif not (dj > 0) and not (dj * wdb >= wnb):  # a NaN or non-positive pivot
            wnb = dj
            wdb = 1.0
        inv = 1.0 / dj if dj > 0 else 0.0
        l1 = b01 * inv
        l2 = band_b[2, u] * inv
        z = (-(bl2_2 * bz_2) - bl1_1 * bz_1) + band_b[3, u]
        l1b[u] = l1
        l2b[u] = l2
        db[u] = dj
        yb[u] = z / dj
        bl2_2, bd_2, bz_2 = bl2_1, bd_1, bz_1
        bl1_1, bl2_1, bd_1, bz_1 = l1, l2, dj, z
    xa1 = xa2 = xb1 = xb2 = 0.0
    for j in range(T - 1, -1, -1):
        x = (ya[j] - l1a[j] * xa1) - l2a[j] * xa2
        ya[j] = x
        xa2, xa1 = xa1, x
        x = (yb[j] - l1b[j] * xb1) - l2b[j] * xb2
        yb[j] = x
        xb2, xb1 = xb1, x
    return wna / wda, wnb / wdb


@_Kernel.compiled(scale=32, error_model="numpy")
def mlpg_forward(mf, ms, pf, ps, shape, lengths, has_mask, mask, cf, left, right, seed, keep, lower, diag,
                 rel_pivot, c, status):
    """Solve every system ``n = b D + d`` (see the module docstring for the layouts; ``cf`` as for
    :func:`_forward_system`, ``seed`` as for :func:`_assemble`).

    Writes ``c (B, T, D)``, ``rel_pivot (B, D)`` and ``status (B*D,)`` (input flags); with ``keep`` also the
    factor ``lower (B, w, T, D)``, ``diag (B, T, D)`` (otherwise those arguments are unused). Systems with a
    non-positive pivot get ``c = 0``. Returns ``(flags, worst)``: the OR of the flags and the smallest relative
    pivot (NaN if one is NaN), so that the caller needs no pass over ``status`` or ``rel_pivot`` when all is
    well. Complete systems are solved in pairs (see the module docstring), the others one at a time.
    """
    B, T, D = shape[0], shape[1], shape[3]
    w = lower.shape[1]
    N = B * D
    ms1, ms2, ps1, ps2 = ms[1], ms[2], ps[1], ps[2]
    for q in prange((N + 1) // 2):
        n0 = 2 * q
        n1 = min(n0 + 1, N - 1)
        scratch = np.empty((2, 7, T))  # bands (4, T) and, without keep, the factors (3, T) of the two systems
        b0 = n0 // D
        d0 = n0 - b0 * D
        b1 = n1 // D
        d1 = n1 - b1 * D
        pair = n1 > n0 and _complete(T, lengths[b0], has_mask, mask, b0, d0) and _complete(
            T, lengths[b1], has_mask, mask, b1, d1)
        if pair:
            # two complete systems (the usual case): assembled one after the other, then factored and solved
            # side by side
            band_a = scratch[0, :4]
            band_b = scratch[1, :4]
            fa = _assemble(mf, b0 * ms[0] + d0 * ms[3], ms1, ms2, pf, b0 * ps[0] + d0 * ps[3], ps1, ps2, T, cf,
                           left, right, seed, band_a)
            fb = _assemble(mf, b1 * ms[0] + d1 * ms[3], ms1, ms2, pf, b1 * ps[0] + d1 * ps[3], ps1, ps2, T, cf,
                           left, right, seed, band_b)
            wa, wb = _factor_solve_two(
                T, band_a, lower[b0, 1, :, d0] if keep and w > 1 else scratch[0, 4],
                lower[b0, 2, :, d0] if keep and w > 2 else scratch[0, 5], diag[b0, :, d0] if keep else scratch[0, 6],
                c[b0, :, d0], band_b, lower[b1, 1, :, d1] if keep and w > 1 else scratch[1, 4],
                lower[b1, 2, :, d1] if keep and w > 2 else scratch[1, 5], diag[b1, :, d1] if keep else scratch[1, 6],
                c[b1, :, d1])
            if seed and (fa or fb):  # non-finite rows: the general sums (zero terms included), one at a time
                pair = False
            else:
                _finish_system(fa, wa, b0, d0, n0, keep, lower, c, rel_pivot, status)
                _finish_system(fb, wb, b1, d1, n1, keep, lower, c, rel_pivot, status)
        if not pair:
            for i in range(n1 - n0 + 1):
                b = b1 if i else b0
                d = d1 if i else d0
                flags, worst = _forward_system(
                    mf, ms, pf, ps, T, cf, left, right, lengths[b], has_mask, mask, b, d,
                    lower[b, 1, :, d] if keep and w > 1 else scratch[i, 4],
                    lower[b, 2, :, d] if keep and w > 2 else scratch[i, 5],
                    diag[b, :, d] if keep else scratch[i, 6], c[b, :, d])
                _finish_system(flags, worst, b, d, n0 + i, keep, lower, c, rel_pivot, status)
    flags = 0
    worst = np.inf
    for n in range(N):
        flags |= status[n]
        b = n // D
        r = rel_pivot[b, n - b * D]
        if r != r or r < worst:  # a NaN-propagating minimum: once NaN, no comparison replaces it
            worst = r if worst == worst else worst
    return flags, worst


@njit(cache=True, error_model="numpy")
def _finish_system(flags, worst, b, d, n, keep, lower, c, rel_pivot, status):
    """Record the flags and relative pivot of system ``n = (b, d)``; zero its solution if it is singular and
    set the unit diagonal of its kept factor."""
    T = c.shape[1]
    status[n] = flags
    rel_pivot[b, d] = worst
    if not (worst > 0):
        for t in range(T):
            c[b, t, d] = 0.0
    if keep:
        for t in range(T):
            lower[b, 0, t, d] = 1.0


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _gradients_system(mf, ms, pf, ps, T, taps, left, right, length, has_mask, mask, b, d, l1s, l2s, ds, cs, gs,
                      gm, gp, lam):
    """Backward of system ``(b, d)``: factor ``l1s, l2s, ds (T,)``, solution ``cs (T,)``, upstream gradient
    ``gs (T,)``; writes ``gm, gp (T, K)`` (any strides); ``lam (T,)`` is scratch."""
    K = taps.shape[0]
    complete = _complete(T, length, has_mask, mask, b, d)
    # L z = g, lam = D^{-1} z ...
    l1_1 = l2_2 = z_1 = z_2 = 0.0
    for u in range(T):
        g = gs[u] if complete or _exists(u, T, length, has_mask, mask, b, d) else 0.0
        z = (-(l2_2 * z_2) - l1_1 * z_1) + g
        lam[u] = z / ds[u]
        l2_2 = l2s[u - 1] if u >= 1 else 0.0
        l1_1 = l1s[u]
        z_2, z_1 = z_1, z
    # ... then L^T lam = lam from the last frame up; row t = j+1 is finished once lam_j is.
    ms1, ms2, ps1, ps2 = ms[1], ms[2], ps[1], ps[2]
    mo = b * ms[0] + d * ms[3]
    po = b * ps[0] + d * ps[3]
    x1 = x2 = 0.0  # lam_{t}, lam_{t+1} for row t = j+1
    c1 = c2 = 0.0  # c_{t}, c_{t+1}
    ex_p = False  # frame t+1 exists
    ex_0 = False  # frame t
    for j in range(T - 1, -2, -1):
        if j >= 0:
            x = (lam[j] - l1s[j] * x1) - l2s[j] * x2
            lam[j] = x
            c0 = cs[j]
            ex_m = complete or _exists(j, T, length, has_mask, mask, b, d)
        else:
            x = 0.0
            c0 = 0.0
            ex_m = False
        t = j + 1
        if t <= T - 1:
            every = complete and 1 <= t <= T - 2  # every window's row at t is used
            pb = po + t * ps1
            mb = mo + t * ms1
            for k in range(K):
                if not every:
                    lk = left[k]
                    rk = right[k]
                    if (not ex_0 or t - lk < 0 or t + rk > T - 1 or (lk > 0 and not ex_m)
                            or (rk > 0 and not ex_p)):
                        gm[t, k] = 0.0
                        gp[t, k] = 0.0
                        continue
                # (W_k lam)_t and (W_k c)_t over the taps -1, 0, 1 (zero outside the window), in that order.
                wl = (taps[k, 0] * x + taps[k, 1] * x1) + taps[k, 2] * x2
                wc = (taps[k, 0] * c0 + taps[k, 1] * c1) + taps[k, 2] * c2
                gm[t, k] = pf[pb + k * ps2] * wl
                gp[t, k] = wl * (mf[mb + k * ms2] - wc)
        x2, x1 = x1, x
        c2, c1 = c1, c0
        ex_p, ex_0 = ex_0, ex_m


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _solve_two(T, l1a, l2a, da, ga, lama, l1b, l2b, db, gb, lamb):
    """``lam = R^{-1} g`` for two factored systems, their substitutions side by side (the arithmetic of
    :func:`_gradients_system`)."""
    al1_1 = al2_2 = az_1 = az_2 = 0.0
    bl1_1 = bl2_2 = bz_1 = bz_2 = 0.0
    for u in range(T):
        z = (-(al2_2 * az_2) - al1_1 * az_1) + ga[u]
        lama[u] = z / da[u]
        al2_2 = l2a[u - 1] if u >= 1 else 0.0
        al1_1 = l1a[u]
        az_2, az_1 = az_1, z
        z = (-(bl2_2 * bz_2) - bl1_1 * bz_1) + gb[u]
        lamb[u] = z / db[u]
        bl2_2 = l2b[u - 1] if u >= 1 else 0.0
        bl1_1 = l1b[u]
        bz_2, bz_1 = bz_1, z
    xa1 = xa2 = xb1 = xb2 = 0.0
    for j in range(T - 1, -1, -1):
        x = (lama[j] - l1a[j] * xa1) - l2a[j] * xa2
        lama[j] = x
        xa2, xa1 = xa1, x
        x = (lamb[j] - l1b[j] * xb1) - l2b[j] * xb2
        lamb[j] = x
        xb2, xb1 = xb1, x


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _gradient_row(mf, mb, ms2, pf, pb, ps2, ta, tb, tc, k, x, x1, x2, c0, c1, c2, gm, gp, t):
    """Window ``k``'s gradients at row ``t`` (taps ``ta, tb, tc`` = ``w_k[-1], w_k[0], w_k[1]``) from ``lam``
    and ``c`` at frames ``t-1, t, t+1``: (W_k lam)_t and (W_k c)_t over the taps in that order, then
    ``gm[t, k] = p (W_k lam)_t``, ``gp[t, k] = (W_k lam)_t (mu - (W_k c)_t)``."""
    wl = (ta * x + tb * x1) + tc * x2
    wc = (ta * c0 + tb * c1) + tc * c2
    gm[t, k] = pf[pb + k * ps2] * wl
    gp[t, k] = wl * (mf[mb + k * ms2] - wc)


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _gradient_rows_two(mf, ms, pf, ps, T, taps, left, right, moa, poa, lam_a, ca, gma, gpa, mob, pob, lam_b, cb, gmb,
                       gpb):
    """The gradient rows of two complete systems (every frame exists; ``mo, po``: flat offsets of their first
    element) from ``lam = R^{-1} dL/dc`` and ``c`` (``lam, c (T,)``), with the arithmetic of
    :func:`_gradients_system`, zero on unused rows. There is no chain from row to row (the rows pipeline),
    and both systems go frame by frame together, so that the cache lines they share are visited once; three
    windows (the usual set) are unrolled inside the sequence."""
    K = taps.shape[0]
    ms1, ms2, ps1, ps2 = ms[1], ms[2], ps[1], ps[2]
    three = K == 3
    t00, t01, t02 = taps[0, 0], taps[0, 1], taps[0, 2]
    t10 = t11 = t12 = t20 = t21 = t22 = 0.0
    if three:
        t10, t11, t12, t20, t21, t22 = taps[1, 0], taps[1, 1], taps[1, 2], taps[2, 0], taps[2, 1], taps[2, 2]
    for t in range(T):
        if three and t == 1 and T >= 3:  # the inside, every window used: its own loop below
            _gradient_inside_two(mf, ms, pf, ps, T, t00, t01, t02, t10, t11, t12, t20, t21, t22, moa, poa, lam_a, ca,
                                 gma, gpa, mob, pob, lam_b, cb, gmb, gpb)
            continue
        if three and 1 <= t <= T - 2:
            continue
        xa = lam_a[t - 1] if t >= 1 else 0.0
        ya = ca[t - 1] if t >= 1 else 0.0
        xa1 = lam_a[t]
        ya1 = ca[t]
        xa2 = lam_a[t + 1] if t + 1 < T else 0.0
        ya2 = ca[t + 1] if t + 1 < T else 0.0
        xb = lam_b[t - 1] if t >= 1 else 0.0
        yb = cb[t - 1] if t >= 1 else 0.0
        xb1 = lam_b[t]
        yb1 = cb[t]
        xb2 = lam_b[t + 1] if t + 1 < T else 0.0
        yb2 = cb[t + 1] if t + 1 < T else 0.0
        pa = poa + t * ps1
        ma = moa + t * ms1
        pb = pob + t * ps1
        mb = mob + t * ms1
        every = 1 <= t <= T - 2
        for k in range(K):
            if not every and (t - left[k] < 0 or t + right[k] > T - 1):
                gma[t, k] = 0.0
                gpa[t, k] = 0.0
                gmb[t, k] = 0.0
                gpb[t, k] = 0.0
                continue
            ta, tb, tc = taps[k, 0], taps[k, 1], taps[k, 2]
            _gradient_row(mf, ma, ms2, pf, pa, ps2, ta, tb, tc, k, xa, xa1, xa2, ya, ya1, ya2, gma, gpa, t)
            _gradient_row(mf, mb, ms2, pf, pb, ps2, ta, tb, tc, k, xb, xb1, xb2, yb, yb1, yb2, gmb, gpb, t)


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def _gradient_inside_two(mf, ms, pf, ps, T, t00, t01, t02, t10, t11, t12, t20, t21, t22, moa, poa, lam_a, ca, gma,
                         gpa, mob, pob, lam_b, cb, gmb, gpb):
    """The rows ``1 .. T-2`` of :func:`_gradient_rows_two` for three windows (taps ``t{k}{s}``), where every
    window is used: no edge tests, and ``lam``, ``c`` at ``t-1, t, t+1`` slide through registers."""
    ms1, ms2, ps1, ps2 = ms[1], ms[2], ps[1], ps[2]
    xa, xa1, ya, ya1 = lam_a[0], lam_a[1], ca[0], ca[1]
    xb, xb1, yb, yb1 = lam_b[0], lam_b[1], cb[0], cb[1]
    for t in range(1, T - 1):
        xa2 = lam_a[t + 1]
        ya2 = ca[t + 1]
        xb2 = lam_b[t + 1]
        yb2 = cb[t + 1]
        pa = poa + t * ps1
        ma = moa + t * ms1
        pb = pob + t * ps1
        mb = mob + t * ms1
        _gradient_row(mf, ma, ms2, pf, pa, ps2, t00, t01, t02, 0, xa, xa1, xa2, ya, ya1, ya2, gma, gpa, t)
        _gradient_row(mf, mb, ms2, pf, pb, ps2, t00, t01, t02, 0, xb, xb1, xb2, yb, yb1, yb2, gmb, gpb, t)
        _gradient_row(mf, ma, ms2, pf, pa, ps2, t10, t11, t12, 1, xa, xa1, xa2, ya, ya1, ya2, gma, gpa, t)
        _gradient_row(mf, mb, ms2, pf, pb, ps2, t10, t11, t12, 1, xb, xb1, xb2, yb, yb1, yb2, gmb, gpb, t)
        _gradient_row(mf, ma, ms2, pf, pa, ps2, t20, t21, t22, 2, xa, xa1, xa2, ya, ya1, ya2, gma, gpa, t)
        _gradient_row(mf, mb, ms2, pf, pb, ps2, t20, t21, t22, 2, xb, xb1, xb2, yb, yb1, yb2, gmb, gpb, t)
        xa, xa1, ya, ya1 = xa1, xa2, ya1, ya2
        xb, xb1, yb, yb1 = xb1, xb2, yb1, yb2


@_Kernel.compiled(scale=32, error_model="numpy")
def mlpg_gradients(mf, ms, pf, ps, shape, lengths, has_mask, mask, taps, left, right, lower, diag, c, grad_c,
                   grad_mean, grad_prec):
    """Backward of MLPG: ``lam = R^{-1} dL/dc`` with the kept factor (``grad_c (B, T, D)``, taken as zero at
    frames that do not exist), then on used rows ``grad_mean[b,t,k,d] = p (W_k lam)_t`` and
    ``grad_prec[b,t,k,d] = (W_k lam)_t (mu - (W_k c)_t)``, zero elsewhere (``(B, T, K, D)``, every entry written).
    ``taps (K, 3)``: ``w_k[-1], w_k[0], w_k[1]``; ``lower, diag``: the factor kept by :func:`mlpg_forward`;
    ``c (B, T, D)``: its solution. The rows are finished during the back substitution, as soon as their three
    ``lam`` are known (one system at a time); complete systems go in pairs, ``lam`` first (:func:`_solve_two`),
    then the rows (:func:`_gradient_rows_two`)."""
    B, T, D = shape[0], shape[1], shape[3]
    w = lower.shape[1]
    N = B * D
    for q in prange((N + 1) // 2):
        n0 = 2 * q
        n1 = min(n0 + 1, N - 1)
        scratch = np.zeros((2, 3, T))
        b0 = n0 // D
        d0 = n0 - b0 * D
        b1 = n1 // D
        d1 = n1 - b1 * D
        if n1 > n0 and _complete(T, lengths[b0], has_mask, mask, b0, d0) and _complete(T, lengths[b1], has_mask,
                                                                                      mask, b1, d1):
            lam_a = scratch[0, 2]
            lam_b = scratch[1, 2]
            l1a = lower[b0, 1, :, d0] if w > 1 else scratch[0, 0]
            l2a = lower[b0, 2, :, d0] if w > 2 else scratch[0, 1]
            l1b = lower[b1, 1, :, d1] if w > 1 else scratch[1, 0]
            l2b = lower[b1, 2, :, d1] if w > 2 else scratch[1, 1]
            _solve_two(T, l1a, l2a, diag[b0, :, d0], grad_c[b0, :, d0], lam_a, l1b, l2b, diag[b1, :, d1],
                       grad_c[b1, :, d1], lam_b)
            _gradient_rows_two(mf, ms, pf, ps, T, taps, left, right, b0 * ms[0] + d0 * ms[3], b0 * ps[0] + d0 * ps[3],
                               lam_a, c[b0, :, d0], grad_mean[b0, :, :, d0], grad_prec[b0, :, :, d0],
                               b1 * ms[0] + d1 * ms[3], b1 * ps[0] + d1 * ps[3], lam_b, c[b1, :, d1],
                               grad_mean[b1, :, :, d1], grad_prec[b1, :, :, d1])
            continue
        for i in range(n1 - n0 + 1):
            b = b1 if i else b0
            d = d1 if i else d0
            _gradients_system(mf, ms, pf, ps, T, taps, left, right, lengths[b], has_mask, mask, b, d,
                              lower[b, 1, :, d] if w > 1 else scratch[i, 0],
                              lower[b, 2, :, d] if w > 2 else scratch[i, 1], diag[b, :, d], c[b, :, d],
                              grad_c[b, :, d], grad_mean[b, :, :, d], grad_prec[b, :, :, d], scratch[i, 2])

