"""Symmetric positive-definite banded systems: factor once, then solve, ``log det`` and the band of the inverse.

:class:`BandedSPD` is the one interface. It has two interchangeable engines, chosen by device:

* CPU tensors: a compiled band ``LDL^T`` sweep (``_ldl_sweep``, numba), one system per thread. On a CPU the
  sequential sweep does the least work (``O(T p^2)`` flops, no extra memory traffic) and is the fastest;
* any other device (CUDA, MPS, ...): *block cyclic reduction* in pure tensor ops, described below, which
  trades a constant factor of work for ``O(log T)`` sequential steps and so suits massively parallel devices.

Both are exact direct methods, checked against dense solves in the tests; ``engine=`` forces either.

Block cyclic reduction
----------------------

A symmetric matrix ``A`` of size ``T`` with half-bandwidth ``p`` (``A[i, j] = 0`` for ``|i - j| > p``) is
block tridiagonal once its rows are grouped in blocks of ``q = max(p, 1)`` rows::

        | D_0  E_1^T                |
        | E_1  D_1  E_2^T           |         D_i = A[iq:(i+1)q, iq:(i+1)q]     (q x q, SPD)
    A = |      E_2  D_2  E_3^T      |         E_i = A[iq:(i+1)q, (i-1)q:iq]     (q x q)
        |           ...  ...   ...  |

*Cyclic reduction* (odd-even elimination) removes the odd-numbered blocks at once: for odd ``i``,
``x_i = D_i^{-1} (b_i - E_i x_{i-1} - E_{i+1}^T x_{i+1})``; substituting into the even rows gives a new
block-tridiagonal system of half the size with

    D'_j = D_{2j} - E_{2j+1}^T D_{2j+1}^{-1} E_{2j+1} - E_{2j} D_{2j-1}^{-1} E_{2j}^T
    E'_j = -E_{2j} D_{2j-1}^{-1} E_{2j-1}
    b'_j = b_{2j} - E_{2j+1}^T D_{2j+1}^{-1} b_{2j+1} - E_{2j} D_{2j-1}^{-1} b_{2j-1}

and so on for ``ceil(log2(T / q))`` levels. This is Gaussian elimination of ``A`` in a permuted order, so for
an SPD matrix every pivot block is an SPD Schur complement (as stable as Cholesky, no pivoting needed), and
``log det A = sum of log det of all pivot blocks``. Every level is a handful of element-wise tensor ops over
*all* systems and all blocks of that level at once: the cost is ``O(T q^3)`` work per system but only
``O(log T)`` sequential steps, so thousands of systems of thousands of frames are solved by a few hundred
kernel launches, on any device, without a loop over frames or over systems.

The factor keeps every level, so further right-hand sides (the backward pass of MLPG) cost one cheap sweep,
and :func:`inverse_band` recovers the band of ``A^{-1}`` (the posterior covariance of a trajectory, and the
gradient of ``log det A``) by running the elimination tree backwards (selected inversion, Takahashi et al.).

Internal layout of the cyclic reduction: small block dimensions first, ``(q, q, N, n)`` for ``N``
independent systems of ``n`` blocks ("block-major"), so every element-wise op runs over long contiguous
``(N, n)`` planes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["BandedSPD", "SingularSystemError"]

_CPU = torch.device("cpu")
_EPS64 = torch.finfo(torch.float64).eps


class SingularSystemError(ValueError):
    """The banded system is singular (or numerically so); ``systems`` holds the flat system indices."""

    def __init__(self, message: str, systems: torch.Tensor):
        super().__init__(message)
        self.systems = systems


def _mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Block-major batched matrix product: ``(i, k, ...) @ (k, j, ...) -> (i, j, ...)``."""
    if a.shape[1] == 1:
        return a * b
    return (a.unsqueeze(2) * b.unsqueeze(0)).sum(1)


def _mT(a: torch.Tensor) -> torch.Tensor:
    return a.transpose(0, 1)


def _spd_inverse(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of block-major SPD matrices ``(q, q, ...)`` by Gauss-Jordan elimination without pivoting.

    Returns ``(inverse (q, q, ...), pivots (q, ...))``; the pivots are the ``D`` of ``A = L D L^T``, so
    ``log det A = sum(log pivots)``, and a non-positive pivot means ``A`` is not positive definite.
    """
    q = a.shape[0]
    if q == 1:
        return 1.0 / a, a[0]
    if q == 2:
        a00, a01, a11 = a[0, 0], a[0, 1], a[1, 1]
        s = a11 - a01 * a01 / a00
        inv_s = 1.0 / s
        off = -a01 / a00 * inv_s
        inv = torch.stack(
            [torch.stack([1.0 / a00 + (a01 / a00) ** 2 * inv_s, off]), torch.stack([off, inv_s])]
        )
        return inv, torch.stack([a00, s])
    m = a.clone()
    pivots = []
    for k in range(q):
        piv = m[k, k].clone()
        pivots.append(piv)
        f = m[:, k].clone()
        f[k] = 0.0
        m[:, k] = 0.0
        m[k, k] = 1.0
        m[k] = m[k] / piv
        m = m - f.unsqueeze(1) * m[k].unsqueeze(0)
    return m, torch.stack(pivots)


@dataclass
class _Level:
    dinv: torch.Tensor  # (q, q, N, m) inverse of the odd pivot blocks D_{2i+1}
    e_odd: torch.Tensor  # (q, q, N, m) E_{2i+1}: odd block i -> even block i (left neighbour)
    e_even: torch.Tensor  # (q, q, N, m_even) E_{2j}: even block j -> odd block j-1 (left neighbour)
    f: torch.Tensor  # (q, q, N, m) D^{-1}_{2i+1} E_{2i+1}
    g: torch.Tensor  # (q, q, N, m) D^{-1}_{2i+1} E_{2i+2}^T
    n: int  # blocks at this level before elimination (after padding to even)
    pivots: torch.Tensor  # (q, N, m)


@dataclass
class BandedFactor:
    """Cyclic-reduction factor of ``N`` block-tridiagonal SPD systems (see the module docstring)."""

    levels: list[_Level]
    root_inv: torch.Tensor  # (q, q, N, 1)
    root_pivots: torch.Tensor  # (q, N, 1)
    n_blocks: int
    q: int

    @property
    def pivots(self) -> list[torch.Tensor]:
        return [lv.pivots for lv in self.levels] + [self.root_pivots]


def band_to_blocks(band: torch.Tensor, q: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Block-tridiagonal blocks from upper band storage.

    Args:
        band: ``(N, T, p+1)`` with ``band[..., t, o] = A[t, t+o]`` (entries past the end are ignored).
        q: block size, ``q >= p``.

    Returns:
        ``D, E`` of shape ``(q, q, N, n)`` with ``n = ceil(T / q)``; rows past ``T`` are padded with the
        identity, so the padded unknowns decouple and solve to zero for a zero right-hand side.
    """
    N, T, w = band.shape
    p = w - 1
    if p > q:
        raise ValueError(f"band: half-bandwidth {p} exceeds block size {q}")
    n = -(-T // q)
    Tp = n * q
    # Zero the band entries that reach past the end, then pad to whole blocks with identity rows.
    o = torch.arange(w, device=band.device)
    t = torch.arange(T, device=band.device)
    band = band.masked_fill((t[:, None] + o[None, :]) >= T, 0.0)
    if Tp > T:
        pad = torch.zeros(N, Tp - T, w, dtype=band.dtype, device=band.device)
        pad[..., 0] = 1.0
        band = torch.cat([band, pad], dim=1)
    # Gather A[r, c] for the diagonal (c in the same block) and sub-diagonal (c in the previous block).
    a = torch.arange(q, device=band.device)
    rows = torch.arange(n, device=band.device)[:, None, None] * q + a[None, :, None]  # (n, q, 1)
    cols_d = torch.arange(n, device=band.device)[:, None, None] * q + a[None, None, :]  # (n, 1, q)
    cols_e = cols_d - q

    def gather(r, c):
        lo = torch.minimum(r, c)
        off = (r - c).abs()
        valid = (off <= p) & (c >= 0)
        vals = band[:, lo.clamp(min=0), off.clamp(max=p)]  # (N, n, q, q)
        return vals * valid

    D = gather(rows, cols_d).permute(2, 3, 0, 1)
    E = gather(rows, cols_e).permute(2, 3, 0, 1)
    return D.contiguous(), E.contiguous()


def _shift_right(x: torch.Tensor) -> torch.Tensor:
    """``y[..., i] = x[..., i-1]``, zero at ``i = 0``."""
    return torch.nn.functional.pad(x[..., :-1], (1, 0))


def _shift_left(x: torch.Tensor, size: int) -> torch.Tensor:
    """``y[..., i] = x[..., i+1]`` for ``i < size``, zero past the end of ``x``."""
    y = x[..., 1 : size + 1]
    return torch.nn.functional.pad(y, (0, size - y.shape[-1]))


def _pad_even(x: torch.Tensor, identity: bool) -> torch.Tensor:
    if x.shape[-1] % 2 == 0:
        return x
    extra = torch.zeros(x.shape[:-1] + (1,), dtype=x.dtype, device=x.device)
    if identity:
        extra[range(x.shape[0]), range(x.shape[0])] = 1.0
    return torch.cat([x, extra], dim=-1)


def factor(D: torch.Tensor, E: torch.Tensor, rhs: torch.Tensor | None = None):
    """Cyclic-reduction factorisation of block-tridiagonal SPD systems, optionally solving one RHS on the way.

    Args:
        D: ``(q, q, N, n)`` diagonal blocks.
        E: ``(q, q, N, n)`` sub-diagonal blocks, ``E[..., i]`` couples block ``i`` to block ``i-1``
           (``E[..., 0]`` is ignored).
        rhs: optional ``(q, R, N, n)`` right-hand sides.

    Returns:
        the :class:`BandedFactor`, or ``(factor, x)`` with ``x (q, R, N, n)`` when ``rhs`` is given.
    """
    q = D.shape[0]
    n_blocks = D.shape[-1]
    E = torch.cat([torch.zeros_like(E[..., :1]), E[..., 1:]], dim=-1)
    levels: list[_Level] = []
    rhs_stack = []
    while D.shape[-1] > 1:
        D = _pad_even(D, identity=True)
        E = _pad_even(E, identity=False)
        n = D.shape[-1]
        m = n // 2
        d_even, d_odd = D[..., 0::2], D[..., 1::2]
        e_even, e_odd = E[..., 0::2], E[..., 1::2]
        e_next = _shift_left(e_even, m)  # E_{2i+2}: couples even block i+1 to odd block i
        dinv, piv = _spd_inverse(d_odd)
        parts = [e_odd, _mT(e_next)]
        if rhs is not None:
            rhs = _pad_even(rhs, identity=False)
            b_even, b_odd = rhs[..., 0::2], rhs[..., 1::2]
            parts.append(b_odd)
        x = _mm(dinv, torch.cat(parts, dim=1))
        f, g = x[:, :q], x[:, q : 2 * q]
        # Contributions of each odd block to its right (same index) and left (index + 1) even neighbours.
        right = _mm(_mT(e_odd), torch.cat([f, x[:, 2 * q :]], dim=1) if rhs is not None else f)
        left = _mm(e_even, _shift_right(x))
        D = d_even - right[:, :q] - left[:, q : 2 * q]
        D = 0.5 * (D + _mT(D))
        E = -left[:, :q]
        if rhs is not None:
            rhs_stack.append(x[:, 2 * q :])
            rhs = b_even - right[:, q:] - left[:, 2 * q :]
        levels.append(_Level(dinv, e_odd, e_even, f, g, n, piv))
    root_inv, root_piv = _spd_inverse(D)
    fac = BandedFactor(levels, root_inv, root_piv, n_blocks, q)
    if rhs is None:
        return fac
    x = _mm(root_inv, rhs)
    x = _back_substitute(fac, x, rhs_stack)
    return fac, x


def _back_substitute(fac: BandedFactor, x: torch.Tensor, reduced: list[torch.Tensor]) -> torch.Tensor:
    for lv, y in zip(reversed(fac.levels), reversed(reduced)):
        m = lv.n // 2
        x = x[..., :m]
        x_next = _shift_left(x, m)
        x_odd = y - _mm(lv.f, x) - _mm(lv.g, x_next)
        x = torch.stack([x, x_odd], dim=-1).flatten(-2)
    return x[..., : fac.n_blocks]


def solve(fac: BandedFactor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve ``A x = rhs`` with a stored factor; ``rhs (q, R, N, n) -> x (q, R, N, n)``."""
    reduced = []
    for lv in fac.levels:
        rhs = _pad_even(rhs, identity=False)
        b_even, b_odd = rhs[..., 0::2], rhs[..., 1::2]
        y = _mm(lv.dinv, b_odd)
        reduced.append(y)
        rhs = b_even - _mm(_mT(lv.e_odd), y) - _mm(lv.e_even, _shift_right(y))
    x = _mm(fac.root_inv, rhs)
    return _back_substitute(fac, x, reduced)


def logdet(fac: BandedFactor) -> torch.Tensor:
    """``log det A`` per system, ``(N,)``: the sum of the log pivots (padding blocks contribute 0)."""
    total = fac.root_pivots.log().sum((0, 2))
    for lv in fac.levels:
        total = total + lv.pivots.log().sum((0, 2))
    return total


def inverse_band(fac: BandedFactor) -> tuple[torch.Tensor, torch.Tensor]:
    """Diagonal and sub-diagonal blocks of ``S = A^{-1}`` (selected inversion), no dense inverse formed.

    With the odd blocks eliminated first, ``A = [[A_oo, C], [C^T, A_ee]]``, ``H = A_oo^{-1} C`` (the ``F``/``G``
    blocks) and the reduced matrix ``S_ee = (A_ee - C^T H)^{-1}``:

        S_oe = -H S_ee,        S_oo = A_oo^{-1} - H S_eo

    and only the band of ``S_ee`` is needed for the band of ``S``; so the levels are unwound from the root.

    Returns:
        ``(S_diag, S_sub)`` of shape ``(q, q, N, n)``: ``S_diag[..., i] = S[block i, block i]`` and
        ``S_sub[..., i] = S[block i, block i-1]`` (zero for ``i = 0``).
    """
    s_diag = fac.root_inv
    s_sub = torch.zeros_like(s_diag)
    for lv in reversed(fac.levels):
        m = lv.n // 2
        s_diag, s_sub = s_diag[..., :m], s_sub[..., :m]
        # Band of S_ee at this level, with even block m (one past the end) taken as absent.
        d0 = s_diag  # S[e_i, e_i]
        d1 = _shift_left(s_diag, m)  # S[e_{i+1}, e_{i+1}]
        s1 = _shift_left(s_sub, m)  # S[e_{i+1}, e_i]
        # S[o_i, e_i] and S[o_i, e_{i+1}] for odd block i (between even i and i+1).
        s_oe_l = -(_mm(lv.f, d0) + _mm(lv.g, s1))
        s_oe_r = -(_mm(lv.f, _mT(s1)) + _mm(lv.g, d1))
        s_oo = lv.dinv - _mm(s_oe_l, _mT(lv.f)) - _mm(s_oe_r, _mT(lv.g))
        s_oo = 0.5 * (s_oo + _mT(s_oo))
        # Interleave: diag blocks e_0 o_0 e_1 o_1 ...; sub-diagonal: S[o_i, e_i] and S[e_{i+1}, o_i].
        s_diag = torch.stack([d0, s_oo], dim=-1).flatten(-2)
        s_sub = torch.stack([_mT(_shift_right(s_oe_r)), s_oe_l], dim=-1).flatten(-2)
    n = fac.n_blocks
    return s_diag[..., :n], s_sub[..., :n]


# ---------------------------------------------------------------------------------------------------------
# The one interface.


class BandedSPD:
    """Factorisation of a batch of independent symmetric positive-definite banded systems.

    Systems are indexed ``(b, l)`` as in feature tensors ``(B, T, L)`` (time second, features last), so
    MLPG's ``B x D`` sequences need no transposes.

    Args:
        band: ``(B, p+1, T, L)`` upper band by diagonals, ``band[b, o, t, l] = A_{b,l}[t, t+o]`` (entries that
            reach past ``T`` are ignored); computed in float64.
        engine: ``"sweep"`` (compiled LDL^T, CPU), ``"cr"`` (cyclic reduction, any device) or ``None``
            (sweep on CPU, cyclic reduction elsewhere).

    Attributes:
        relative_pivot: ``(B, L)`` smallest pivot of the elimination relative to the matrix diagonal; a value
            ``<= 0`` (or tiny) means the system is singular. :meth:`check` turns that into an error.
    """

    def __init__(self, band: torch.Tensor, engine: str | None = None):
        if band.dim() != 4:
            raise ValueError(f"band: expected (B, p+1, T, L), got shape {tuple(band.shape)}")
        if engine is None:
            engine = "sweep" if band.device.type == "cpu" else "cr"
        if engine not in ("sweep", "cr"):
            raise ValueError(f"engine: expected 'sweep', 'cr' or None, got {engine!r}")
        self.engine = engine
        self.device = band.device
        self.worst = None
        band = band.detach().to(torch.float64)
        B, w, T, L = band.shape
        self.shape = (B, w, T, L)
        if engine == "sweep":
            from torchlip.functional import _ldl_sweep

            b = band.cpu().contiguous()
            self._lower = torch.empty_like(b)
            self._diag = torch.empty(B, T, L, dtype=torch.float64)
            rel = torch.ones(B, L, dtype=torch.float64)
            if b.numel():
                _ldl_sweep.ldl_factor(b.numpy(), self._lower.numpy(), self._diag.numpy(), rel.numpy(),
                                      work=B * T * L, groups=B)
            self.relative_pivot = rel.to(self.device)
        else:
            q = max(w - 1, 1)
            self._q = q
            flat = band.permute(0, 3, 2, 1).reshape(B * L, T, w)
            D, E = band_to_blocks(flat, q)
            self._factor = factor(D, E)
            scale = flat[..., 0].amax(-1).clamp_min(torch.finfo(torch.float64).tiny)
            worst = torch.stack([p.amin((0, 2)) for p in self._factor.pivots]).amin(0)
            self.relative_pivot = (worst / scale).reshape(B, L)

    @classmethod
    def from_ldl(cls, lower: torch.Tensor, diag: torch.Tensor, relative_pivot: torch.Tensor,
                 worst: float | None = None) -> "BandedSPD":
        """Wrap an ``LDL^T`` factor computed by a fused CPU kernel (``_ldl_sweep.mlpg_forward`` or
        ``_mlpg_kernel.mlpg_forward``): ``lower (B, p+1, T, L)``, ``diag (B, T, L)``, ``relative_pivot (B, L)``;
        ``worst``: ``min relative_pivot`` (NaN if one is NaN) when the kernel returned it, which saves
        :meth:`check` a pass."""
        self = cls.__new__(cls)
        self.engine = "sweep"
        self.device = _CPU
        self.shape = tuple(lower.shape)
        self._lower, self._diag, self.relative_pivot = lower, diag, relative_pivot
        self.worst = worst
        return self

    def check(self, tolerance: float | None = None, name: str = "system") -> None:
        """Raise :class:`SingularSystemError` naming the singular systems (pivot below ``tolerance``).

        The default tolerance, ``max(1e-13, 16 T eps)``, sits well above the round-off left in the pivot of an
        exactly singular system and far below any system that carries information at every frame.
        """
        B, _, T, L = self.shape
        if tolerance is None:
            tolerance = max(1e-13, 16 * T * _EPS64)
        if self.worst is not None and self.worst > tolerance:
            return  # the common case, known from the kernel
        if self.relative_pivot.device.type == "cpu" and bool((self.relative_pivot.numpy() > tolerance).all()):
            return  # the common case, without a round of tensor ops
        bad = ~(self.relative_pivot > tolerance)
        if bool(bad.any()):
            idx = bad.nonzero().cpu()
            b, l = (int(v) for v in idx[0])
            raise SingularSystemError(
                f"{name}: singular (relative pivot {float(self.relative_pivot[b, l]):.3g} <= {tolerance:.3g}) "
                f"for {idx.shape[0]} of {B * L} systems, first at batch element {b}, lane {l}",
                idx,
            )

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """``A^{-1} rhs`` for ``rhs (B, T, L)`` (float64, same device)."""
        B, w, T, L = self.shape
        rhs = rhs.detach().to(torch.float64)
        if self.engine == "sweep":
            r = rhs.cpu().contiguous()
            out = torch.empty_like(r)
            if r.numel():
                from torchlip.functional import _ldl_sweep

                _ldl_sweep.ldl_solve(self._lower.numpy(), self._diag.numpy(), r.numpy(), out.numpy(), work=B * T * L, groups=B)
            return out.to(self.device)
        q = self._q
        n = self._factor.n_blocks
        flat = rhs.permute(0, 2, 1).reshape(B * L, T)
        padded = torch.nn.functional.pad(flat, (0, n * q - T))
        blocks = padded.reshape(B * L, n, q, 1).permute(2, 3, 0, 1)
        x = solve(self._factor, blocks)
        x = x.permute(2, 3, 0, 1).reshape(B * L, n * q)[:, :T]
        return x.reshape(B, L, T).permute(0, 2, 1)

    def logdet(self) -> torch.Tensor:
        """``log det A`` per system, ``(B, L)``."""
        B, w, T, L = self.shape
        if self.engine == "sweep":
            return self._diag.log().sum(1).to(self.device)
        return logdet(self._factor).reshape(B, L)

    def inverse_band(self) -> torch.Tensor:
        """Band of ``A^{-1}`` in the input's storage, ``(B, p+1, T, L)``: ``out[b, o, t, l] = S[t, t+o]``."""
        B, w, T, L = self.shape
        if self.engine == "sweep":
            out = torch.empty(B, w, T, L, dtype=torch.float64)
            if out.numel():
                from torchlip.functional import _ldl_sweep

                _ldl_sweep.ldl_inverse_band(self._lower.numpy(), self._diag.numpy(), out.numpy(), work=B * T * L, groups=B)
            return out.to(self.device)
        q = self._q
        N = B * L
        s_diag, s_sub = inverse_band(self._factor)  # (q, q, N, n)
        n = s_diag.shape[-1]
        # Dense rows of the block band, then read the upper band out of them.
        rows = torch.cat([s_sub, s_diag], dim=1)  # (q, 2q, N, n): columns (i-1)q .. (i+1)q - 1
        rows = rows.permute(2, 3, 0, 1).reshape(N, n * q, 2 * q)  # row r, column (block(r) - 1) q + c
        r = torch.arange(n * q, device=rows.device)
        o = torch.arange(w, device=rows.device)
        c = (r % q)[:, None] + q + o[None, :]  # column of S[r, r + o] within row r's window
        inside = c < 2 * q
        out = torch.where(inside, rows.gather(2, c.clamp(max=2 * q - 1).expand(N, -1, -1)), 0.0)
        # Entries reaching into the next block row: S[r, r+o] = S[r+o, r], read from that row's window.
        rr = r[:, None] + o[None, :]
        nxt = ~inside & (rr < n * q)
        if bool(nxt.any()):
            cc = r[:, None] - (rr // q - 1) * q  # column of r inside row rr's window
            out = torch.where(nxt, rows[:, rr.clamp(max=n * q - 1), cc.clamp(0, 2 * q - 1)], out)
        return out[:, :T].reshape(B, L, T, w).permute(0, 3, 2, 1)
