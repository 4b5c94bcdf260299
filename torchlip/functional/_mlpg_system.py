r"""The normal equations of MLPG, ``R c = r`` with ``R = W^T P W`` and ``r = W^T P mu``, for every batch element and
dimension: the checked inputs (:class:`_Inputs`) and the assembled, factored and solved systems (:class:`_System`)
that :mod:`~torchlip.functional.paramgen`, :mod:`~torchlip.functional.trajectory`,
:mod:`~torchlip.functional.mlpg_mixture` and :mod:`~torchlip.functional.gv` build on.

Layout, windows, the boundary / MSD rule and float64 arithmetic are those of :mod:`torchlip.functional.paramgen`.
``R`` is banded with half-bandwidth ``p = max_k (left_k + right_k)``: ``R[u, u+o] = sum_k sum_s w_k[s] w_k[s+o]
pe_k[u-s]`` with ``pe`` the precisions of the rows the boundary / MSD rule keeps; it is factored by
:class:`~torchlip.functional.banded.BandedSPD` (on CPU in one compiled pass with assembly and solve).
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from torchlip.functional.banded import BandedSPD, SingularSystemError
from torchlip.windows import as_windows, window_mask


def _check_tensor(x, name: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x)
    if not (x.is_floating_point()):
        raise ValueError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    return x


class _Inputs:
    """Validated, batched views: ``mean``/``precision`` ``(B, T, K, D)`` and ``valid (B, T, D)``."""

    def __init__(self, mean, precision, windows, lengths, mask, mean_name="mean", precision_name="precision",
                 engine: str | None = None):
        if engine not in (None, "sweep", "cr"):
            raise ValueError(f"engine: expected None, 'sweep' or 'cr', got {engine!r}")
        self.engine = engine
        mean = _check_tensor(mean, mean_name)
        precision = _check_tensor(precision, precision_name)
        self.given = (mean, precision)  # as passed (validated tensors): what gradients flow back to
        self.windows = as_windows(windows)
        K = len(self.windows)
        if mean.dim() not in (2, 3):
            raise ValueError(f"{mean_name}: expected (B, T, K*D) or (T, K*D), got shape {tuple(mean.shape)}")
        self.unbatched = mean.dim() == 2
        if self.unbatched:
            mean = mean.unsqueeze(0)
            if precision.dim() == 3:
                raise ValueError(
                    f"{precision_name}: shape {tuple(precision.shape)} has a batch dimension but {mean_name} "
                    f"{tuple(mean.shape[1:])} has none"
                )
        B, T, KD = mean.shape
        if KD % K:
            raise ValueError(f"{mean_name}: last dimension {KD} is not a multiple of the {K} windows")
        D = KD // K
        if T == 0:
            raise ValueError(f"{mean_name}: zero frames")
        try:
            if precision.shape != (B, T, KD):
                precision = precision.expand(B, T, KD) if precision.dim() <= 3 else None
        except RuntimeError:
            precision = None
        if precision is None:
            raise ValueError(
                f"{precision_name}: cannot broadcast to the shape of {mean_name} {(B, T, KD)}; use (B, T, K*D), "
                f"(T, K*D) or a global (K*D,)"
            )
        dtype = torch.promote_types(mean.dtype, precision.dtype)
        self.dtype = dtype
        self.B, self.T, self.K, self.D = B, T, K, D
        self.mean = (mean if mean.dtype == dtype else mean.to(dtype)).reshape(B, T, K, D)
        self.precision = (precision if precision.dtype == dtype else precision.to(dtype)).reshape(B, T, K, D)

        self.lengths = None
        if lengths is not None:
            lengths = torch.as_tensor(lengths, device=mean.device)
            if lengths.dim() != 1 or lengths.shape[0] != B:
                raise ValueError(f"lengths: expected shape ({B},), got {tuple(lengths.shape)}")
            if lengths.is_floating_point() or lengths.is_complex() or lengths.dtype == torch.bool:
                raise ValueError("lengths: expected integers")
            if bool(((lengths < 0) | (lengths > T)).any()):
                raise ValueError(f"lengths: values must lie in [0, {T}], got {lengths.tolist()}")
            self.lengths = lengths.to(torch.int64)
        self.mask = None
        if mask is not None:
            mask = torch.as_tensor(mask, device=mean.device)
            if mask.dtype != torch.bool:
                raise ValueError(f"mask: expected a boolean tensor, got dtype {mask.dtype}")
            if self.unbatched:
                mask = mask.unsqueeze(0)
            if mask.dim() == 2:
                mask = mask.unsqueeze(-1)
            if mask.dim() != 3 or mask.shape[0] != B or mask.shape[1] != T or mask.shape[2] not in (1, D):
                raise ValueError(f"mask: expected (B, T) or (B, T, D) = ({B}, {T}[, {D}]), got {tuple(mask.shape)}")
            self.mask = mask.expand(B, T, D)
        self._valid = None

    @property
    def valid(self) -> torch.Tensor:
        """``(B, T, D)`` bool: frames that exist (inside ``lengths`` and ``mask``)."""
        if self._valid is None:
            B, T, D = self.B, self.T, self.D
            valid = torch.ones(B, T, D, dtype=torch.bool, device=self.mean.device)
            if self.lengths is not None:
                valid &= (torch.arange(T, device=valid.device)[None, :] < self.lengths[:, None])[..., None]
            if self.mask is not None:
                valid &= self.mask
            self._valid = valid
        return self._valid


@functools.lru_cache(maxsize=64)
def _window_arrays(windows: tuple) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, int]:
    """``coef (K, 2h+1)`` with ``coef[k, h + s] = w_k[s]``, ``left, right (K,)``, ``h`` and the half-bandwidth
    ``p = max(left + right)`` of a (validated, hashable) window set; CPU tensors, shared: do not modify."""
    K = len(windows)
    h = max(max(w.left, w.right) for w in windows)
    coef = torch.zeros(K, 2 * h + 1, dtype=torch.float64)
    for k, w in enumerate(windows):
        coef[k, h - w.left : h + w.right + 1] = torch.tensor(w.coefficients, dtype=torch.float64)
    left = torch.tensor([w.left for w in windows], dtype=torch.int64)
    right = torch.tensor([w.right for w in windows], dtype=torch.int64)
    return coef, left, right, h, max(w.left + w.right for w in windows)


@functools.lru_cache(maxsize=64)
def _three_taps(windows: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For a window set reaching at most one frame to each side: ``taps (K, 3)``, the ``w_k[-1], w_k[0],
    w_k[1]`` (zero outside window ``k``); ``products (K, 9)``, per window ``w[-1]^2, w[-1]w[0], w[-1]w[1],
    w[-1], w[0]^2, w[0]w[1], w[0], w[1]^2, w[1]`` (see :mod:`torchlip.functional._mlpg_kernel`);
    ``left, right (K,)``. NumPy, shared: do not modify."""
    taps = np.zeros((len(windows), 3))
    for k, w in enumerate(windows):
        taps[k, 1 - w.left : 2 + w.right] = w.coefficients
    cm, c0, cp = taps.T
    products = np.stack([cm * cm, cm * c0, cm * cp, cm, c0 * c0, c0 * cp, c0, cp * cp, cp], axis=1)
    left = np.array([w.left for w in windows], dtype=np.int64)
    right = np.array([w.right for w in windows], dtype=np.int64)
    return taps, np.ascontiguousarray(products), left, right


@functools.lru_cache(maxsize=64)
def _seed_like(windows: tuple) -> bool:
    """Three windows with the zero products of the seed's (static, Δ with ``w[0] = 0``, any third): the
    streaming kernel then leaves those terms out (``seed`` of :func:`~torchlip.functional._mlpg_kernel._assemble`)."""
    _, products, _, _ = _three_taps(windows)
    return (len(windows) == 3 and not products[0, [0, 1, 2, 3, 5, 7, 8]].any()
            and not products[1, [1, 4, 5, 6]].any())


_NO_MASK = np.ones((1, 1, 1), dtype=np.bool_)  # placeholder: the three-tap kernels read no mask

# The streaming kernel runs one system at a time (two when complete); with many dimensions the band kernel,
# which advances the D systems of a batch element side by side over contiguous lanes, catches up. Measured
# with one thread, B = 10, T = 1000, band time / streaming time, forward + backward (forward alone): D = 2 2.1-3.2,
# D = 3 1.9, D = 4 1.6, D = 6 1.3 (1.5), D = 8 1.0 (1.05), D = 10 0.86, D = 12 0.73 (0.81), D = 24 0.60-0.75.
_STREAM_BELOW_D = 8


def _f64(x: torch.Tensor) -> torch.Tensor:
    """``x`` detached, as float64 (no copy, and no cast node, when it is float64 already)."""
    x = x.detach()
    return x if x.dtype == torch.float64 else x.to(torch.float64)


def _raise_flags(flags: int, mean_name: str, precision_name: str) -> None:
    """Raise for the input flags of the MLPG kernels (1: non-finite precision, 2: negative precision, 4:
    non-finite mean, all in used rows; ``flags`` may combine several)."""
    if flags & 1:
        raise ValueError(f"{precision_name}: contains NaN or Inf")
    if flags & 2:
        raise ValueError(f"{precision_name}: must be non-negative")
    if flags & 4:
        raise ValueError(f"{mean_name}: contains NaN or Inf")


def _flat(x: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """A CPU tensor with non-negative strides as its flat storage (NumPy, no copy) and element strides:
    ``x[i0, i1, ...] = flat[sum_j i_j strides[j]]`` (broadcast dimensions have stride 0)."""
    strides = x.stride()
    if x.is_contiguous():
        return x.view(-1).numpy(), np.array(strides, dtype=np.int64)
    n = 1 + sum((size - 1) * st for size, st in zip(x.shape, strides)) if x.numel() else 0
    return torch.as_strided(x, (n,), (1,), x.storage_offset()).numpy(), np.array(strides, dtype=np.int64)


class _PivotsOnly:
    """What is left of a factor that was not kept: its relative pivots, for the singularity check
    (``worst``: their minimum when the kernel knows it, see :meth:`BandedSPD.check`)."""

    def __init__(self, relative_pivot: torch.Tensor, shape, worst: float | None = None):
        self.relative_pivot = relative_pivot
        self.shape = shape
        self.worst = worst

    check = BandedSPD.check


class _System:
    """The normal equations ``R c = r``, ``R = W^T P W``, ``r = W^T P mu``, of ``B x D`` sequences.

    Everything stays in the natural layout: ``(B, T, K, D)`` rows, ``(B, T, D)`` frames, and the band of
    ``R`` by diagonals as ``(B, p+1, T, D)``; float64, on the input's device. On CPU one compiled kernel assembles,
    factors and solves (:mod:`~torchlip.functional._mlpg_kernel` streams each system for three-tap windows and
    fewer than 8 dimensions, :mod:`~torchlip.functional._ldl_sweep` otherwise); elsewhere the tensor
    expressions below assemble and cyclic reduction solves (the same equations; the tests check the kernels
    and engines against each other and against dense solves).
    """

    def __init__(self, inp: _Inputs, check_finite: bool = True, mean_name="mean", precision_name="precision",
                 engine: str | None = None, keep_factor: bool = True):
        B, T, K, D = inp.B, inp.T, inp.K, inp.D
        dev = inp.mean.device
        f64 = torch.float64
        self.inp = inp
        self.B, self.T, self.K, self.D = B, T, K, D
        windows = inp.windows
        coef, self.left, self.right, h, self.p = _window_arrays(windows)
        self.h = h
        coef = coef if dev.type == "cpu" else coef.to(dev)
        self.coef = coef  # coef[k, h + s] = w_k[s]
        engine = engine if engine is not None else inp.engine
        self.engine = engine if engine is not None else ("sweep" if dev.type == "cpu" else "cr")
        if self.engine == "sweep" and dev.type != "cpu":
            raise ValueError(f"engine: 'sweep' runs on CPU tensors only, got device {dev}")
        self.mean = _f64(inp.mean)  # (B, T, K, D), any strides (a global precision stays a view)
        self.precision = _f64(inp.precision)
        self._fac = self._c = self._pe = self._mu = self._ok = self._band = self._rhs = None
        w_ = self.p + 1

        if self.engine == "sweep":
            # One compiled pass per system: validity from lengths/mask, checks of the used rows, assembly,
            # factorisation and solve. The factor is kept only when asked for (gradients, the likelihood, the
            # posterior variance); otherwise it lives in the kernel's scratch space. With three-tap windows (the
            # usual ones) and fewer than _STREAM_BELOW_D dimensions each system streams through registers
            # (_mlpg_kernel, two systems per thread); otherwise the band kernel (_ldl_sweep) advances the D
            # systems of a batch element together (one batch element per thread).
            from torchlip.functional import _ldl_sweep, _mlpg_kernel

            self.taps = _three_taps(windows) if h <= 1 and D < _STREAM_BELOW_D else None
            if self.taps is not None:
                # Per call only what the kernel needs: NumPy views of the inputs (no copies), fresh outputs, and
                # the kernel's own summary of the input flags and the worst relative pivot (no scans here).
                lengths = inp.lengths.numpy() if inp.lengths is not None else np.full(B, T, dtype=np.int64)
                mask = inp.mask.numpy() if inp.mask is not None else _NO_MASK
                nl = np.empty((B, w_, T, D) if keep_factor else (1, 1, 1, 1))
                nd = np.empty((B, T, D) if keep_factor else (1, 1, 1))
                nc = np.empty((B, T, D))
                nr = np.empty((B, D))
                status = np.empty(B * D, dtype=np.int64)
                _, products, left, right = self.taps
                self._views = (*_flat(self.mean), *_flat(self.precision), np.array((B, T, K, D)))
                flags, worst = _mlpg_kernel.mlpg_forward(
                    *self._views, lengths, inp.mask is not None, mask, products, left, right, _seed_like(windows),
                    keep_factor, nl, nd, nr, nc, status, work=B * T * D, groups=B * D,
                )
                self._lengths, self._mask = lengths, mask
                self._arrays = (nl, nd, nc)  # the factor and the solution, as the gradient kernel reads them
                if check_finite:
                    _raise_flags(flags, mean_name, precision_name)
                rel = torch.from_numpy(nr)
                if keep_factor:
                    self._fac = BandedSPD.from_ldl(torch.from_numpy(nl), torch.from_numpy(nd), rel, worst)
                else:
                    self._fac = _PivotsOnly(rel, (B, w_, T, D), worst)
                self._c = torch.from_numpy(nc)
                return
            else:
                lengths = inp.lengths if inp.lengths is not None else torch.full((B,), T, dtype=torch.int64)
                mask = inp.mask if inp.mask is not None else torch.ones(1, 1, 1, dtype=torch.bool).expand(B, T, D)
                shape = (B, w_, T, D) if keep_factor else (1, 1, 1, 1)
                lower = torch.empty(shape, dtype=f64)
                diag = torch.empty(shape[0], shape[2], shape[3], dtype=f64)
                c = torch.empty(B, T, D, dtype=f64)
                rel = torch.empty(B, D, dtype=f64)
                status = np.zeros(B, dtype=np.int64)
                lengths, mask = lengths.numpy(), mask.numpy()
                _ldl_sweep.mlpg_forward(
                    self.mean.numpy(), self.precision.numpy(), lengths, mask, coef.numpy(), self.left.numpy(),
                    self.right.numpy(), keep_factor, lower.numpy(), diag.numpy(), rel.numpy(), c.numpy(), status,
                    work=B * T * D, groups=B,
                )
            self._lengths, self._mask = lengths, mask
            if check_finite and status.size:
                _raise_flags(int(status.max()), mean_name, precision_name)
            self._fac = BandedSPD.from_ldl(lower, diag, rel) if keep_factor else _PivotsOnly(rel, (B, w_, T, D))
            self._c = c
            return

        if check_finite:
            self._check(mean_name, precision_name)

    @property
    def ok(self) -> torch.Tensor:
        """``(B, T, K, D)`` bool: rows used, i.e. whose window support lies inside existing frames."""
        if self._ok is None:  # the HTS boundary / MSD rule
            self._ok = window_mask(self.valid, self.inp.windows, dim=1, edges="outside", taps="all").movedim(-1, 2)
        return self._ok

    @property
    def band(self) -> torch.Tensor:
        """Band of ``R`` by diagonals, ``(B, p+1, T, D)``, identity rows for frames that do not exist."""
        if self._band is None:
            h, J, K, w_ = self.h, 2 * self.h + 1, self.K, self.p + 1
            coef = self.coef
            # R[u, u+o] = sum_k sum_s w_k[s] w_k[s+o] pe_k[u-s]   (pair[k, j, o] with s = h - j)
            pair = torch.zeros(K, J, w_, dtype=torch.float64, device=coef.device)
            for o in range(w_):
                for j in range(J):
                    s = h - j
                    if h + s + o < J:
                        pair[:, j, o] = coef[:, h + s] * coef[:, h + s + o]
            unf = torch.nn.functional.pad(self.pe, (0, 0, 0, 0, h, h)).unfold(1, J, 1)  # (B, T, K, D, J)
            band = torch.einsum("btkdj,kjo->botd", unf, pair)
            band[:, 0] += (~self.valid).to(torch.float64)  # frames that do not exist: identity rows
            self._band = band
        return self._band

    @property
    def rdiag(self) -> torch.Tensor:
        """Diagonal of ``R``, ``(B, T, D)``."""
        return self.band[:, 0]

    @property
    def rhs(self) -> torch.Tensor:
        """``r = W^T P mu``, ``(B, T, D)``."""
        if self._rhs is None:
            self._rhs = self.WT(self.pe * self.mu)
        return self._rhs

    @property
    def valid(self) -> torch.Tensor:
        """``(B, T, D)`` bool: frames that exist."""
        return self.inp.valid

    def _check(self, mean_name: str, precision_name: str) -> None:
        """NaN/Inf or negative values in the rows that are used are errors; unused rows may hold anything.

        A sum is finite only if every term is, so one pass over each input settles the common case; only
        when that fails are the used rows looked at one by one.
        """
        for x, name in ((self.precision, precision_name), (self.mean, mean_name)):
            if not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(torch.where(self.ok, x, 0.0)).all()):
                raise ValueError(f"{name}: contains NaN or Inf")
        if bool(self.precision.min() < 0) and bool((torch.where(self.ok, self.precision, 0.0) < 0).any()):
            raise ValueError(f"{precision_name}: must be non-negative")

    @property
    def pe(self) -> torch.Tensor:
        """Effective precision ``(B, T, K, D)``: zero on rows cut by the boundary/MSD rule."""
        if self._pe is None:
            self._pe = torch.where(self.ok, self.precision, 0.0)
        return self._pe

    @property
    def mu(self) -> torch.Tensor:
        """Means ``(B, T, K, D)``, zero on unused rows."""
        if self._mu is None:
            self._mu = torch.where(self.ok, self.mean, 0.0)
        return self._mu

    def W(self, x: torch.Tensor) -> torch.Tensor:
        """``(W x)_k[t] = sum_s w_k[s] x[t+s]``: ``(B, T, D) -> (B, T, K, D)``, zero outside the sequence."""
        unf = torch.nn.functional.pad(x, (0, 0, self.h, self.h)).unfold(1, 2 * self.h + 1, 1)
        return torch.einsum("btdj,kj->btkd", unf, self.coef)

    def WT(self, y: torch.Tensor) -> torch.Tensor:
        """``(W^T y)[u] = sum_k sum_s w_k[s] y_k[u-s]``: ``(B, T, K, D) -> (B, T, D)``."""
        unf = torch.nn.functional.pad(y, (0, 0, 0, 0, self.h, self.h)).unfold(1, 2 * self.h + 1, 1)
        return torch.einsum("btkdj,kj->btd", unf, self.coef.flip(-1))

    def factor(self, name: str = "precision") -> BandedSPD:
        """The checked factor of ``R`` (raises :class:`SingularSystemError` naming the sequence)."""
        if getattr(self, "fac", None) is not None:
            return self.fac  # checked already
        fac = self._fac if self._fac is not None else BandedSPD(self.band, engine=self.engine)
        try:
            fac.check(name=name)
        except SingularSystemError:
            tol = max(1e-13, 16 * self.T * torch.finfo(torch.float64).eps)
            bad = (~(fac.relative_pivot > tol)).nonzero()
            b, d = (int(v) for v in bad[0])
            raise SingularSystemError(
                f"{name}: the system W^T P W is singular for batch element {b}, dimension {d} "
                f"({bad.shape[0]} sequence(s) in all): some existing frame has no usable information "
                f"(e.g. zero static precision, with the dynamic rows cut by the boundary rule)",
                bad,
            ) from None
        self.fac = fac
        self._fac = fac
        return fac

    def solution(self) -> torch.Tensor:
        """``c̄ = R^{-1} r``, ``(B, T, D)`` float64."""
        self.factor()
        if self._c is None:
            self._c = self.solve(self.rhs)
        return self._c

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """``R^{-1} rhs`` with the stored factor, ``(B, T, D) -> (B, T, D)``."""
        return self.fac.solve(rhs)

    def logdet(self) -> torch.Tensor:
        """``log det R`` per sequence, ``(B, D)``."""
        return self.fac.logdet()

    def inverse_band(self) -> torch.Tensor:
        """Band of ``R^{-1}`` by diagonals, ``(B, p+1, T, D)``."""
        return self.fac.inverse_band()

    def quad(self, c: torch.Tensor) -> torch.Tensor:
        """``(W c - mu)^T P (W c - mu)`` per sequence, ``(B, D)``."""
        e = self.W(c) - self.mu
        return (self.pe * e * e).sum((1, 2))


def _finish(x: torch.Tensor, inp: _Inputs) -> torch.Tensor:
    return x.squeeze(0) if inp.unbatched else x
