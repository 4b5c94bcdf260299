r"""Maximum-likelihood parameter generation (MLPG; Tokuda et al. 2000), differentiable and batched.

Given per-frame Gaussian statistics of static and dynamic features, ``o = W c`` with ``o_t = [c_t, Δc_t, Δ²c_t]``,
the most likely static trajectory is (the seed paper's eq. 9-11)

.. math::  c^* = \arg\max_c \mathcal N(Wc;\ \mu, P^{-1}) = (W^\top P W)^{-1} W^\top P \mu

for every batch element and feature dimension independently (diagonal precisions ``P``). ``W^T P W`` is
symmetric, positive definite and banded, with half-bandwidth ``p = max_k (left_k + right_k)`` (2 for the
seed's windows), so it is factored once by :class:`~torchlip.functional.banded.BandedSPD` in ``O(T p^2)``.

Layout conventions (HTS / nnmnkwii):

* ``mean``, ``precision``: ``(B, T, K*D)`` (or unbatched ``(T, K*D)``), features ordered
  ``[static D | Δ D | Δ² D]`` for ``K`` windows; ``precision`` may be anything that broadcasts to that
  shape, e.g. a global ``(K*D,)`` vector. Precision ``0`` means "no information".
* windows: ``(left, right, coefficients)`` triples (:mod:`torchlip.windows`); the default
  :data:`~torchlip.windows.DELTA_WINDOWS` are the seed's ``[1]``, ``[-0.5, 0, 0.5]``, ``[1, -2, 1]``
  (the paper prints ``+2 x_t`` in the last one: a typo).
* ``lengths (B,)``: ragged batches; frames ``t >= lengths[b]`` have no influence and come out as zeros.
* ``mask (B, T)`` or ``(B, T, D)``, boolean: frames that exist (e.g. voiced frames of an MSD stream).

Boundary and MSD rule (as in HTS): a window row at frame ``t`` whose support ``t-left .. t+right`` reaches
outside the sequence or touches an excluded frame gets zero precision. Excluded frames are therefore cut out
completely, each voiced region is generated on its own, and excluded frames return ``0``. Values of ``mean``
and ``precision`` in rows that are not used are ignored (they may be NaN).

Everything is computed in float64 internally and returned in the input dtype.
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import numpy as np
import torch

from torchlip.functional.banded import BandedSPD, SingularSystemError
from torchlip.windows import DELTA_WINDOWS, as_windows, window_mask

__all__ = ["mlpg", "mlpg_variance", "trajectory_log_likelihood", "mlpg_em", "mlpg_gv", "global_variance",
           "gv_statistics"]

_LOG_2PI = math.log(2.0 * math.pi)


# ---------------------------------------------------------------------------------------------------------
# Input handling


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


# ---------------------------------------------------------------------------------------------------------
# MLPG


class _MLPGFunction(torch.autograd.Function):
    """``c = R^{-1} r``; backward with one more banded solve on the stored factor:

    with ``lam = R^{-1} dL/dc``:  ``dL/dmu_k[t] = p_k[t] (W_k lam)[t]``,
    ``dL/dp_k[t] = (W_k lam)[t] (mu_k[t] - (W_k c)[t])`` (zero for rows cut by the boundary/MSD rule).

    The inputs are ``mean`` and ``precision`` as the caller gave them (no reshaping or casting nodes in the
    graph); the gradients come back as ``(B, T, K*D)`` float64, and autograd sums a broadcast precision's over
    the broadcast dimensions and casts to the inputs' dtypes.
    """

    @staticmethod
    def forward(ctx, mean, precision, inp):
        sys_ = _System(inp, keep_factor=any(ctx.needs_input_grad[:2]))
        ctx.sys = sys_
        ctx.given_shapes = (tuple(mean.shape), tuple(precision.shape))
        c = sys_.solution()
        c = c if c.dtype == inp.dtype else c.to(inp.dtype)
        return c.squeeze(0) if inp.unbatched else c

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_c):
        sys_ = ctx.sys
        if sys_.inp.unbatched:
            grad_c = grad_c.unsqueeze(0)
        if sys_.engine == "sweep":
            from torchlip.functional import _ldl_sweep, _mlpg_kernel

            B, T, K, D = sys_.B, sys_.T, sys_.K, sys_.D
            if sys_.taps is not None:
                # The factor and solution as the forward kernel left them; the gradients written straight into
                # (B, T, K*D) arrays (every entry written), returned in the callers' shapes without copies.
                g = _f64(grad_c)  # any strides (a broadcast gradient stays a view)
                taps, _, left, right = sys_.taps
                gm, gp = np.empty((B, T, K * D)), np.empty((B, T, K * D))
                _mlpg_kernel.mlpg_gradients(
                    *sys_._views, sys_._lengths, sys_.inp.mask is not None, sys_._mask, taps, left, right,
                    *sys_._arrays, g.numpy(), gm.reshape(B, T, K, D), gp.reshape(B, T, K, D), work=B * T * D,
                    groups=B * D,
                )
                return _as_given(torch.from_numpy(gm), ctx, 0), _as_given(torch.from_numpy(gp), ctx, 1), None
            c = sys_.solution()
            fac = sys_.fac
            gm = torch.empty(sys_.mean.shape, dtype=torch.float64)
            gp = torch.empty(sys_.mean.shape, dtype=torch.float64)
            g = grad_c.to(torch.float64, copy=True).contiguous()  # overwritten by the kernel
            _ldl_sweep.mlpg_gradients(
                sys_.mean.numpy(), sys_.precision.numpy(), sys_._lengths, sys_._mask, sys_.coef.numpy(),
                sys_.left.numpy(), sys_.right.numpy(), fac._lower.numpy(), fac._diag.numpy(), c.numpy(),
                g.numpy(), gm.numpy(), gp.numpy(), work=B * T * D, groups=B,
            )
            return _as_given(gm.flatten(-2), ctx, 0), _as_given(gp.flatten(-2), ctx, 1), None
        c = sys_.solution()
        g = grad_c.to(torch.float64) * sys_.valid
        wl = sys_.W(sys_.solve(g))
        grad_mean = _as_given((sys_.pe * wl).flatten(-2), ctx, 0) if ctx.needs_input_grad[0] else None
        grad_prec = None
        if ctx.needs_input_grad[1]:
            grad_prec = _as_given((wl * (sys_.mu - sys_.W(c)) * sys_.ok).flatten(-2), ctx, 1)
        return grad_mean, grad_prec, None


def _as_given(grad: torch.Tensor, ctx, i: int) -> torch.Tensor:
    """A ``(B, T, K*D)`` gradient for input ``i`` of ``ctx``: unbatched inputs get ``(T, K*D)``; broadcast ones
    are left to autograd, which sums over the broadcast dimensions."""
    shape = ctx.given_shapes[i]
    return grad.view(shape) if grad.numel() == math.prod(shape) else grad


def _finish(x: torch.Tensor, inp: _Inputs) -> torch.Tensor:
    return x.squeeze(0) if inp.unbatched else x


def mlpg(
    mean: torch.Tensor,
    precision: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    engine: str | None = None,
) -> torch.Tensor:
    r"""Maximum-likelihood trajectory ``c* = (W^T P W)^{-1} W^T P mu`` (see the module docstring).

    Args:
        mean: ``(B, T, K*D)`` or ``(T, K*D)``, ``[static | Δ | Δ² ...]`` means.
        precision: inverse variances, broadcastable to ``mean`` (per frame ``(B, T, K*D)`` or global ``(K*D,)``).
        windows: ``K`` windows ``(left, right, coefficients)``.
        lengths: optional ``(B,)`` valid lengths.
        mask: optional boolean ``(B, T)`` / ``(B, T, D)``: frames that exist (MSD voiced frames).
        engine: banded solver, ``None`` (compiled sweep on CPU, cyclic reduction elsewhere), ``"sweep"``
            or ``"cr"`` (see :class:`~torchlip.functional.banded.BandedSPD`).

    Returns:
        ``(B, T, D)`` (or ``(T, D)``) static trajectory, zero at frames that do not exist.
        Differentiable with respect to ``mean`` and ``precision``.

    Raises:
        ValueError: bad shapes, NaN/Inf or negative precision in used rows, bad ``lengths``/``mask``, or a
            singular system (:class:`~torchlip.functional.banded.SingularSystemError`).

    Example:
        >>> import torch
        >>> mean = torch.zeros(5, 3); mean[:, 0] = torch.tensor([0., 1., 0., 1., 0.])
        >>> c = mlpg(mean, torch.ones(3))            # smoothed by the Δ, Δ² = 0 constraints
        >>> bool((c.squeeze(-1)[1] < 1.0) and (c.squeeze(-1)[1] > 0.0))
        True
    """
    inp = _Inputs(mean, precision, windows, lengths, mask, engine=engine)
    return _MLPGFunction.apply(*inp.given, inp)


@torch.no_grad()
def mlpg_variance(
    precision: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    engine: str | None = None,
) -> torch.Tensor:
    r"""Posterior variance of the trajectory, ``diag((W^T P W)^{-1})``: ``(B, T, K*D) -> (B, T, D)``.

    This is the per-frame uncertainty of the MLPG output under the trajectory model (zero at frames that do
    not exist); ``precision`` must be a full-shape tensor (the mean is not needed).
    """
    precision = _check_tensor(precision, "precision")
    inp = _Inputs(torch.zeros_like(precision), precision, windows, lengths, mask, engine=engine)
    sys_ = _System(inp)
    sys_.factor()
    var = sys_.inverse_band()[:, 0] * sys_.valid
    return _finish(var.to(inp.dtype), inp)


# ---------------------------------------------------------------------------------------------------------
# Trajectory-HMM likelihood


class _TrajectoryLLFunction(torch.autograd.Function):
    r"""``log N(c; c̄, R^{-1})`` per batch element, with closed-form gradients (envelope theorem):

    ``dLL/dc = -W^T P (W c - mu)``, ``dLL/dmu = P W (c - c̄)``,
    ``dLL/dp_k[t] = -1/2 [(W_k c - mu_k)^2 - (W_k c̄ - mu_k)^2][t] + 1/2 (W_k R^{-1} W_k^T)[t, t]``;
    the last term needs only the band of ``R^{-1}`` (selected inversion of the same factor).
    """

    @staticmethod
    def forward(ctx, c, mean, precision, inp):
        sys_ = _System(inp)
        cbar = sys_.solution()
        cn = c.detach().to(torch.float64) * sys_.valid
        q = sys_.quad(cn) - sys_.quad(cbar)
        n_valid = sys_.valid.sum(1).to(torch.float64)
        ll = -0.5 * q + 0.5 * sys_.logdet() - 0.5 * n_valid * _LOG_2PI  # (B, D)
        ctx.sys, ctx.c, ctx.cbar = sys_, cn, cbar
        return ll.sum(-1).to(inp.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_ll):
        sys_, c, cbar = ctx.sys, ctx.c, ctx.cbar
        g = grad_ll.to(torch.float64)[:, None, None, None]  # (B, 1, 1, 1)
        dt = grad_ll.dtype
        wc, wcb = sys_.W(c), sys_.W(cbar)
        grad_c = grad_mean = grad_prec = None
        if ctx.needs_input_grad[0]:
            gc = -sys_.WT(sys_.pe * (wc - sys_.mu)) * sys_.valid
            grad_c = (gc * g[..., 0]).to(dt)
        if ctx.needs_input_grad[1]:
            grad_mean = (sys_.pe * (wc - wcb) * g).flatten(-2).to(dt)
        if ctx.needs_input_grad[2]:
            wsw = _diag_w_s_wt(sys_, sys_.inverse_band())
            gp = (-0.5 * ((wc - sys_.mu) ** 2 - (wcb - sys_.mu) ** 2) + 0.5 * wsw) * sys_.ok
            grad_prec = (gp * g).flatten(-2).to(dt)
        return grad_c, grad_mean, grad_prec, None


def _diag_w_s_wt(sys_: _System, s_band: torch.Tensor) -> torch.Tensor:
    """``(W_k S W_k^T)[t, t] = sum_{s1, s2} w_k[s1] w_k[s2] S[t+s1, t+s2]`` from the band of ``S``.

    ``s_band (B, p+1, T, D)`` with ``s_band[b, o, u, d] = S[u, u+o]`` -> ``(B, T, K, D)``.
    """
    h = sys_.h
    J = 2 * h + 1
    w_ = s_band.shape[1]
    # S[t + s1, t + s1 + o] for every shift s1 = j - h and offset o, zero outside the sequence.
    shifted = torch.nn.functional.pad(s_band.transpose(1, 2), (0, 0, 0, 0, h, h)).unfold(1, J, 1)  # (B,T,w,D,J)
    coef = sys_.coef
    pair = torch.zeros(sys_.K, J, w_, dtype=torch.float64, device=coef.device)
    for j in range(J):
        for o in range(w_):
            if j + o < J:
                pair[:, j, o] = coef[:, j] * coef[:, j + o] * (1.0 if o == 0 else 2.0)
    return torch.einsum("btodj,kjo->btkd", shifted, pair)


def trajectory_log_likelihood(
    c: torch.Tensor,
    mean: torch.Tensor,
    precision: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    engine: str | None = None,
) -> torch.Tensor:
    r"""Trajectory-HMM log-likelihood (Zen, Tokuda & Kitamura 2007) of static trajectories ``c``.

    The static features are modelled as ``c ~ N(c̄, R^{-1})`` with ``R = W^T P W``, ``c̄ = R^{-1} W^T P mu``:

    .. math:: \log p(c) = -\tfrac12 (c - \bar c)^\top R (c - \bar c) + \tfrac12 \log\det R - \tfrac{N}{2}\log 2\pi

    i.e. ``log N(Wc; mu, P^{-1})`` renormalised over ``c`` (a proper density in ``c``). ``log det R`` comes from
    the same banded factor as MLPG. Summed over the existing frames and dimensions of each sequence.

    Args:
        c: ``(B, T, D)`` (or ``(T, D)``) trajectories.
        mean, precision, windows, lengths, mask, engine: as for :func:`mlpg`.

    Returns:
        ``(B,)`` (or scalar) log-likelihoods; differentiable w.r.t. ``c``, ``mean`` and ``precision``.
    """
    inp = _Inputs(mean, precision, windows, lengths, mask, engine=engine)
    c = _check_tensor(c, "c")
    if inp.unbatched:
        c = c.unsqueeze(0)
    if tuple(c.shape) != (inp.B, inp.T, inp.D):
        raise ValueError(f"c: expected shape {(inp.B, inp.T, inp.D)}, got {tuple(c.shape)}")
    if not bool(torch.isfinite(c[inp.valid]).all()):
        raise ValueError("c: contains NaN or Inf")
    out = _TrajectoryLLFunction.apply(c.to(inp.dtype), inp.mean.flatten(-2), inp.precision.flatten(-2), inp)
    return out.squeeze(0) if inp.unbatched else out


# ---------------------------------------------------------------------------------------------------------
# Mixtures: EM over component posteriors (Tokuda et al. 2000, case 3)


def _mixture_frame_loglik(sys_o: torch.Tensor, means, precs, ok, log_w):
    """``log w_m + log N(o_t; mu_m, P_m^{-1})`` over the used rows: ``(B, T, M)``.

    ``sys_o``: ``(B, T, K, D)`` observation ``W c``; ``means``/``precs``: ``(B, T, M, K, D)``; ``ok``:
    ``(B, T, K, D)`` rows used. Rows with zero precision contribute nothing.
    """
    use = ok.unsqueeze(2) & (precs > 0)
    e = sys_o.unsqueeze(2) - means
    safe_p = torch.where(use, precs, torch.ones_like(precs))
    term = torch.where(use, safe_p.log() - _LOG_2PI - safe_p * e * e, torch.zeros_like(precs))
    return log_w + 0.5 * term.sum((-1, -2))


@torch.no_grad()
def mlpg_em(
    log_weights: torch.Tensor,
    means: torch.Tensor,
    precisions: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    max_iterations: int = 50,
    tolerance: float = 1e-8,
    init: str = "weights",
    return_statistics: bool = False,
) -> tuple:
    r"""MLPG for Gaussian-mixture outputs by EM (the seed's §5.2; Tokuda et al. 2000).

    Maximises ``L(c) = sum_t log sum_m w_tm N((Wc)_t; mu_tm, P_tm^{-1})`` by alternating

    * E-step: component posteriors ``gamma_tm ∝ w_tm N((Wc)_t; mu_tm, P_tm^{-1})``;
    * M-step: one MLPG solve with the posterior-weighted statistics
      ``P̄_t = sum_m gamma_tm P_tm`` and ``P̄_t mū_t = sum_m gamma_tm P_tm mu_tm``.

    Each iteration cannot decrease ``L`` (EM), and it stops when the gain per frame falls below ``tolerance``.

    Args:
        log_weights: ``(B, T, M)`` log mixture weights per frame (need not be normalised).
        means, precisions: ``(B, T, M, K*D)``; ``precisions`` may broadcast.
        windows, lengths, mask: as for :func:`mlpg`.
        init: ``"weights"`` (start from the prior weights) or ``"max"`` (start from the heaviest component).
        return_statistics: also return the single-Gaussian statistics at the solution.

    Returns:
        ``(c (B, T, D), history (I, B))``: the trajectory and ``L`` after every iteration (non-decreasing);
        with ``return_statistics``, a third item ``(mean (B, T, K*D), precision (B, T, K*D))``: ``mū_t``, ``P̄_t``
        of the posteriors ``gamma_tm`` at the returned ``c`` (the boundary/MSD rule applied as in the
        iterations), so that ``mlpg(mean, precision) == c`` and a caller can go on from them, e.g. with
        :func:`mlpg_gv`, without recomputing the posteriors.
    """
    means = _check_tensor(means, "means")
    log_weights = _check_tensor(log_weights, "log_weights")
    if means.dim() != 4:
        raise ValueError(f"means: expected (B, T, M, K*D), got shape {tuple(means.shape)}")
    B, T, M, KD = means.shape
    if tuple(log_weights.shape) != (B, T, M):
        raise ValueError(f"log_weights: expected shape {(B, T, M)}, got {tuple(log_weights.shape)}")
    if torch.isnan(log_weights).any():
        raise ValueError("log_weights: contains NaN")
    try:
        precisions = _check_tensor(precisions, "precisions").expand(B, T, M, KD)
    except RuntimeError:
        raise ValueError(f"precisions: cannot broadcast to {(B, T, M, KD)}") from None
    if init not in ("weights", "max"):
        raise ValueError(f"init: expected 'weights' or 'max', got {init!r}")
    dtype = means.dtype
    windows = as_windows(windows)
    K = len(windows)
    if KD % K:
        raise ValueError(f"means: last dimension {KD} is not a multiple of the {K} windows")
    D = KD // K
    f64 = torch.float64
    mu = means.to(f64).reshape(B, T, M, K, D)
    pr = precisions.to(f64).reshape(B, T, M, K, D)
    lw = log_weights.to(f64)
    if bool((pr < 0).any()) or not bool(torch.isfinite(pr).all()):
        raise ValueError("precisions: must be finite and non-negative")
    if not bool(torch.isfinite(mu).all()):
        raise ValueError("means: contains NaN or Inf")
    if init == "weights":
        gamma = torch.softmax(lw, dim=-1)
    else:
        gamma = torch.nn.functional.one_hot(lw.argmax(-1), M).to(f64)

    history = []
    c = None
    n_frames = None
    prev = None
    for _ in range(max_iterations):
        g = gamma[..., None, None]
        p_bar = (g * pr).sum(2)
        pm = (g * pr * mu).sum(2)
        mu_bar = torch.where(p_bar > 0, pm / torch.where(p_bar > 0, p_bar, torch.ones_like(p_bar)), 0.0)
        inp = _Inputs(mu_bar.reshape(B, T, KD), p_bar.reshape(B, T, KD), windows, lengths, mask)
        sys_ = _System(inp, check_finite=False, keep_factor=False)
        cn = sys_.solution()
        o = sys_.W(cn)
        ll_tm = _mixture_frame_loglik(o, mu, pr, sys_.ok, lw - torch.logsumexp(lw, -1, keepdim=True))
        frame_valid = inp.valid.any(-1)  # (B, T)
        L = (torch.logsumexp(ll_tm, -1) * frame_valid).sum(-1)
        if n_frames is None:
            n_frames = frame_valid.sum(-1).clamp_min(1).to(f64)
        if prev is not None and bool((L < prev).any()):
            # An EM step never decreases L in exact arithmetic; keep the better trajectory on round-off.
            cn = torch.where((L < prev)[:, None, None], c, cn)
            L = torch.maximum(L, prev)
        c = cn
        history.append(L)
        gamma = torch.softmax(ll_tm, dim=-1)
        if prev is not None and bool((((L - prev) / n_frames) < tolerance).all()):
            break
        prev = L
    if not return_statistics:
        return c.to(dtype), torch.stack(history).to(dtype)
    # the E-step at the returned trajectory (c may be the previous iterate where round-off was kept out)
    ll_tm = _mixture_frame_loglik(sys_.W(c), mu, pr, sys_.ok, lw - torch.logsumexp(lw, -1, keepdim=True))
    g = torch.softmax(ll_tm, dim=-1)[..., None, None]
    p_bar = (g * pr).sum(2)
    mu_bar = torch.where(p_bar > 0, (g * pr * mu).sum(2) / torch.where(p_bar > 0, p_bar, torch.ones_like(p_bar)), 0.0)
    stats = (mu_bar.reshape(B, T, KD).to(dtype), p_bar.reshape(B, T, KD).to(dtype))
    return c.to(dtype), torch.stack(history).to(dtype), stats


# ---------------------------------------------------------------------------------------------------------
# Global variance (Toda & Tokuda 2007)


def global_variance(c: torch.Tensor, lengths: torch.Tensor | None = None, mask: torch.Tensor | None = None):
    """Per-sequence variance over time of each dimension, ``v_d = mean_t (c_td - mean_t c_td)^2``.

    ``c (B, T, D) -> (B, D)`` over existing frames (``lengths``/``mask`` as for :func:`mlpg`).
    """
    if c.dim() != 3:
        raise ValueError(f"c: expected (B, T, D), got shape {tuple(c.shape)}")
    B, T, D = c.shape
    valid = torch.ones(B, T, D, dtype=torch.bool, device=c.device)
    if lengths is not None:
        valid &= (torch.arange(T, device=c.device)[None, :] < torch.as_tensor(lengths)[:, None])[..., None]
    if mask is not None:
        valid &= mask if mask.dim() == 3 else mask[..., None]
    w = valid.to(c.dtype)
    n = w.sum(1).clamp_min(1)
    m = (c * w).sum(1) / n
    return (((c - m[:, None]) ** 2) * w).sum(1) / n


def gv_statistics(statics: Sequence[torch.Tensor], floor: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """The global-variance Gaussian of a training set (Toda & Tokuda 2007): the mean and the variance, over
    utterances, of each utterance's variance ``v = global_variance(c)``.

    Args:
        statics: ``(T_i, D)`` static trajectories, valid frames only; utterances with fewer than two frames are
            left out.
        floor: lower bound of both results.

    Returns:
        ``(mean (D,), variance (D,))`` float64, for :func:`mlpg_gv`'s ``gv_mean`` and ``1 / variance`` as its
        ``gv_precision``. With a single utterance the spread over utterances is undefined; ``mean²`` stands in
        (a broad prior: a coefficient of variation of 1).
    """
    vs = [global_variance(torch.as_tensor(c).double()[None])[0] for c in statics if c.shape[0] >= 2]
    if not vs:
        raise ValueError("statics: no utterance with two or more frames")
    V = torch.stack(vs)  # (N, D)
    mean = V.mean(0)
    var = V.var(0, unbiased=False) if V.shape[0] > 1 else mean ** 2
    return mean.clamp_min(floor), var.clamp_min(floor)


@torch.no_grad()
def mlpg_gv(
    mean: torch.Tensor,
    precision: torch.Tensor,
    gv_mean: torch.Tensor,
    gv_precision: torch.Tensor,
    windows: Sequence = DELTA_WINDOWS,
    lengths: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    gv_weight: float = 1.0,
    iterations: int = 20,
    step: float = 0.1,
    compiled: bool | None = None,
) -> torch.Tensor:
    r"""Parameter generation considering global variance (Toda & Tokuda 2007), as in HTS Engine.

    Maximises, per sequence and dimension,

    .. math:: J(c) = \frac{1}{K T} \Big(-\tfrac12 c^\top R c + c^\top r\Big)
                     - \frac{\omega}{2} \sigma_v^{-2} \big(v(c) - \mu_v\big)^2

    (the first term is ``log N(Wc; mu, P^{-1})`` up to a constant, normalised by the number of rows as HTS
    does; ``v(c)`` is the :func:`global_variance`), starting from the MLPG solution rescaled to the target
    variance (``c <- sqrt(mu_v / v) (c - mean c) + mean c``) and taking Newton steps with HTS's diagonal
    Hessian approximation and adaptive step size (x1.2 on improvement, x0.5 otherwise).

    Args:
        mean, precision, windows, lengths, mask: as for :func:`mlpg`.
        gv_mean: ``(D,)`` or ``(B, D)`` target variances ``mu_v``; gv_precision: their precisions ``sigma_v^-2``.
        gv_weight: ``omega``; ``0`` returns the plain MLPG trajectory.
        iterations: Newton iterations (HTS Engine uses 5); step: the initial step size.
        compiled: run the iterations in the compiled kernel (:mod:`~torchlip.functional._gv_kernel`, one
            system at a time, equal to the tensor recursion to rounding); default: on CPU tensors.

    Returns:
        ``(B, T, D)`` trajectory (zero at frames that do not exist). Not differentiable.
    """
    inp = _Inputs(mean, precision, windows, lengths, mask)
    sys_ = _System(inp, keep_factor=False)
    c = sys_.solution().clone()  # (B, T, D)
    B, D = inp.B, inp.D
    f64 = torch.float64
    gv_m = _check_tensor(gv_mean, "gv_mean").to(f64)
    gv_p = _check_tensor(gv_precision, "gv_precision").to(f64)
    try:
        gv_m = gv_m.expand(B, D)
        gv_p = gv_p.expand(B, D)
    except RuntimeError:
        raise ValueError(f"gv_mean, gv_precision: expected (D,) or (B, D) with D = {D}") from None
    if not bool((gv_m > 0).all() & (gv_p >= 0).all() & torch.isfinite(gv_m).all() & torch.isfinite(gv_p).all()):
        raise ValueError("gv_mean must be positive and gv_precision non-negative, both finite")
    if gv_weight == 0 or iterations <= 0:
        return _finish(c.to(inp.dtype), inp)
    valid = sys_.valid.to(f64)  # (B, T, D)
    n = valid.sum(1).clamp_min(1.0)  # (B, D)
    w = (1.0 / (inp.K * n))[:, None]
    r_diag = sys_.rdiag  # (B, T, D)
    gm, gp = gv_m[:, None], gv_p[:, None]

    def stats(x):
        m = (x * valid).sum(1) / n
        v = (((x - m[:, None]) ** 2) * valid).sum(1) / n
        return m[:, None], v[:, None]  # (B, 1, D)

    # Variance-rescaled start (HTS_PStream_conv_gv).
    m, v = stats(c)
    ratio = torch.where(v > 0, torch.sqrt(gm / v.clamp_min(1e-300)), torch.ones_like(v))
    c = torch.where(sys_.valid, ratio * (c - m) + m, c)

    def objective_and_direction(x):
        m, v = stats(x)
        rc = sys_.WT(sys_.pe * sys_.W(x))
        hmm = (w * (sys_.rhs - 0.5 * rc) * x * valid).sum(1)
        gv = (-0.5 * gv_weight * gp * (v - gm) ** 2)[:, 0]
        dv = -2.0 * gp * (v - gm) / n[:, None]
        grad = w * (sys_.rhs - rc) + gv_weight * dv * (x - m)
        nn_ = n[:, None]
        hess = -w * r_diag - gv_weight * 2.0 / (nn_ * nn_) * ((nn_ - 1) * gp * (v - gm) + 2.0 * gp * (x - m) ** 2)
        # Newton direction -grad / hess where the diagonal Hessian is negative, plain gradient otherwise.
        direction = torch.where(hess < 0, -grad / torch.where(hess < 0, hess, -torch.ones_like(hess)), grad)
        return hmm + gv, direction * valid

    if compiled if compiled is not None else c.device.type == "cpu":
        from torchlip.functional._gv_kernel import gv_iterate

        c = c.contiguous()
        arrays = [x.detach().to(f64).contiguous().numpy() for x in (sys_.rhs, sys_.pe, r_diag, valid)]
        gv_iterate(c.numpy(), *arrays, sys_.coef.numpy(), int(sys_.h), w[:, 0].expand(B, D).contiguous().numpy(),
                   gv_m.contiguous().numpy(), gv_p.contiguous().numpy(), float(gv_weight),
                   n.expand(B, D).contiguous().numpy(), int(iterations), float(step))
        return _finish((c * valid).to(inp.dtype), inp)

    obj, d = objective_and_direction(c)
    steps = torch.full((B, 1, D), float(step), dtype=f64, device=c.device)
    for _ in range(iterations):
        cand = c + steps * d
        obj_new, d_new = objective_and_direction(cand)
        better = (obj_new >= obj)[:, None]
        # Accept improving steps and grow the step; otherwise reject and halve it. (HTS Engine keeps a
        # worsening step; rejecting it makes the objective monotone.)
        c = torch.where(better, cand, c)
        d = torch.where(better, d_new, d)
        obj = torch.where(better[:, 0], obj_new, obj)
        steps = torch.where(better, steps * 1.2, steps * 0.5)
    return _finish((c * valid).to(inp.dtype), inp)
