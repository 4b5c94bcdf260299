"""HMM recursions in log space: forward-backward, Viterbi and transition posteriors.

Notation (HTK): an HMM with ``S`` emitting states, log transition probabilities ``log a_ij``,
entry probabilities ``log a_{entry,j}`` (``log_initial``), exit probabilities ``log a_{j,exit}``
(``log_final``; all zero when omitted, i.e. the sequence may end in any state, as in hmmlearn) and
log emission densities ``log b_j(o_t)`` (``log_emissions``). A batch holds ``B`` sequences padded on the
right to ``T`` frames; ``lengths`` gives the true number of frames of each. Padding frames are masked:
their values are never read, they contribute nothing and their posteriors are zero.

Transitions come in two layouts that share one recursion:

* dense: ``log_transitions`` of shape ``(S, S)`` or ``(B, S, S)`` with ``[i, j] = log a_ij``; cost
  ``O(B T S^2)``;
* banded (left-to-right: self-loop, next, optional skips), ``banded=True``: ``log_transitions`` of shape
  ``(S, K)`` or ``(B, S, K)`` with ``[i, k] = log a_{i, i+k}``; entries with ``i + k >= S`` are ignored.
  Cost ``O(B T S K)``; this is the layout of composite sentence HMMs.

The recursion is written once, over a semiring: ``(logsumexp, +)`` gives the forward variables
``alpha_t(j) = log b_j(o_t) + logsumexp_i(alpha_{t-1}(i) + log a_ij)``; run on the time-reversed chain
with transposed transitions it gives the backward variables ``beta``; ``(max, +)`` gives Viterbi.
The gradient of :func:`log_partition` is computed by that same backward recursion (``d log p(O) / d log b = gamma``).

Numerics: every frame of ``log_emissions`` is first shifted by its maximum over states and the running
variables are renormalised every few frames (the shifts are added back to ``log p(O)``), so float32 stays
accurate over thousands of frames; posteriors are normalised per frame.

Two engines compute the same quantities (``engine=`` of :func:`forward_backward`, :func:`log_partition`,
:func:`viterbi`): the tensor recursion above (``"tensor"``: the reference implementation, any device, and the
only one for ``method="autograd"``) and compiled CPU kernels (``"compiled"``, :mod:`torchlip.functional._hmm_kernel`,
the default for CPU tensors): float64 arithmetic whatever the input dtype, every state visiting only the
range of predecessors with finite ``log a_ij`` (so a left-to-right model costs ``O(B T S (k + 1))`` for a
maximum skip ``k`` in either layout), sequences spread over numba's thread pool for large batches. With the
compiled engine the gradient of ``log p(O)`` is a :class:`torch.autograd.Function` whose backward returns the
posteriors the kernel computed (the same gradients as the tensor path, up to rounding).
"""

from __future__ import annotations

import contextlib
import functools
import math
from typing import NamedTuple, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "forward_backward",
    "viterbi",
    "log_partition",
    "ForwardBackward",
    "Viterbi",
    "check_lengths",
    "diag_gmm_log_likelihood",
    "msd_log_likelihood",
]

_NEG_INF = float("-inf")
# Elements per chunk when summing transition posteriors over time.
_CHUNK_ELEMENTS = 1 << 23


class ForwardBackward(NamedTuple):
    """Result of :func:`forward_backward`.

    ``log_likelihood (B,)``: ``log p(O_b)``; ``state_posteriors (B, T, S)``: ``gamma_t(j) = p(q_t = j | O_b)``
    (zero on padding frames); ``transition_posteriors``: ``sum_t xi_t(i, j)`` with the layout of
    ``log_transitions`` (``(B, S, S)`` dense or ``(B, S, K)`` banded), or ``None`` if not requested.
    """

    log_likelihood: Tensor
    state_posteriors: Tensor
    transition_posteriors: Optional[Tensor] = None


class Viterbi(NamedTuple):
    """Result of :func:`viterbi`: ``best_log_likelihood (B,)`` and ``paths (B, T)`` (long, -1 on padding)."""

    best_log_likelihood: Tensor
    paths: Tensor


# ----------------------------------------------------------------------------------------------
# input checking
# ----------------------------------------------------------------------------------------------


def check_lengths(lengths: Union[None, Tensor, Sequence[int]], batch: int, frames: int, device=None) -> Tensor:
    """Validate ``lengths`` against a ``(batch, frames, ...)`` tensor; ``None`` means all ``frames``.

    Returns a ``(batch,)`` long tensor; raises ``ValueError`` for wrong shape, zero or too long lengths.
    """
    if lengths is None:
        return torch.full((batch,), frames, dtype=torch.long, device=device)
    lengths = torch.as_tensor(lengths, device=device)
    if lengths.dtype.is_floating_point or lengths.dtype == torch.bool or lengths.is_complex():
        raise ValueError(f"lengths: expected integers, got dtype {lengths.dtype}")
    if lengths.shape != (batch,):
        raise ValueError(f"lengths: expected shape ({batch},), got {tuple(lengths.shape)}")
    lengths = lengths.long()
    if batch and int(lengths.min()) < 1:
        raise ValueError(f"lengths: zero-length sequence (lengths must be >= 1, got min {int(lengths.min())})")
    if batch and int(lengths.max()) > frames:
        raise ValueError(f"lengths: {int(lengths.max())} exceeds the padded length {frames}")
    return lengths


def _check_finite_or_neg_inf(name: str, x: Tensor) -> None:
    total = x.detach().sum()  # NaN or +inf anywhere make the sum NaN or +inf (overflow: checked in full below)
    if bool(torch.isfinite(total)) or float(total) == _NEG_INF:
        return
    if torch.isnan(x).any():
        raise ValueError(f"{name}: contains NaN")
    if (x == float("inf")).any():
        raise ValueError(f"{name}: contains +inf (log probabilities must be <= 0 or finite)")


class _Chain(NamedTuple):
    emissions: Tensor  # (T, B, S) time-major, shifted by the per-frame max; padding frames 0
    initial: Tensor  # (B, S)
    final: Tensor  # (B, S)
    transitions: Tensor  # (B, S, S) dense or (B, S, K) banded (outgoing layout)
    lengths: Tensor  # (B,)
    mask: Optional[Tensor]  # (T, B, 1) bool, None when no padding
    banded: bool
    offset: Tensor  # (B,) sum over frames of the per-frame shifts (no gradient)


def _check_emissions(log_emissions) -> None:
    if not isinstance(log_emissions, Tensor):
        raise ValueError("log_emissions: expected a tensor of shape (B, T, S)")
    if log_emissions.dim() != 3:
        raise ValueError(f"log_emissions: expected shape (B, T, S), got {tuple(log_emissions.shape)}")
    if not log_emissions.dtype.is_floating_point:
        raise ValueError(f"log_emissions: expected a floating dtype, got {log_emissions.dtype}")
    B, T, S = log_emissions.shape
    if B == 0:
        raise ValueError("log_emissions: empty batch (B = 0)")
    if T == 0:
        raise ValueError("log_emissions: zero-length sequences (T = 0)")
    if S == 0:
        raise ValueError("log_emissions: no states (S = 0)")


def _check_vector(name, x, B, S, dtype, device, finite=True) -> Tensor:
    """``log_initial`` / ``log_final``: ``(S,)`` or ``(B, S)``, converted to ``dtype`` (not expanded); values
    checked unless ``finite=False``."""
    x = torch.as_tensor(x, device=device)
    if not x.dtype.is_floating_point:
        raise ValueError(f"{name}: expected a floating dtype, got {x.dtype}")
    x = x.to(dtype)
    if x.shape not in ((S,), (B, S)):
        raise ValueError(f"{name}: expected shape ({S},) or ({B}, {S}), got {tuple(x.shape)}")
    if finite:
        _check_finite_or_neg_inf(name, x)
    return x


def _check_transitions(log_transitions, B, S, dtype, device, banded, finite=True) -> Tensor:
    """``log_transitions`` in ``dtype``, ``(S, S)``/``(B, S, S)`` or, banded, ``(S, K)``/``(B, S, K)`` with the
    entries leaving the chain (``i + k >= S``) set to ``-inf`` (not expanded). With ``finite=False`` only the
    shape is checked (and nothing is masked)."""
    A = torch.as_tensor(log_transitions, device=device)
    if not A.dtype.is_floating_point:
        raise ValueError(f"log_transitions: expected a floating dtype, got {A.dtype}")
    A = A.to(dtype)
    if banded:
        if A.dim() not in (2, 3) or A.shape[-2] != S or (A.dim() == 3 and A.shape[0] != B) or A.shape[-1] < 1:
            raise ValueError(
                f"log_transitions: banded layout expects shape ({S}, K) or ({B}, {S}, K), got {tuple(A.shape)}"
            )
        K = A.shape[-1]
        # entries leaving the chain (i + k >= S) are not transitions
        if K > 1 and finite:
            inside = (torch.arange(S, device=device)[:, None] + torch.arange(K, device=device)[None, :]) < S
            A = torch.where(inside, A, A.new_full((), _NEG_INF))
    else:
        if A.dim() not in (2, 3) or A.shape[-2:] != (S, S) or (A.dim() == 3 and A.shape[0] != B):
            raise ValueError(
                f"log_transitions: dense layout expects shape ({S}, {S}) or ({B}, {S}, {S}), got {tuple(A.shape)}"
            )
    if finite:
        _check_finite_or_neg_inf("log_transitions", A)
    return A


def _prepare(log_emissions, log_transitions, log_initial, lengths, log_final, banded) -> _Chain:
    _check_emissions(log_emissions)
    B, T, S = log_emissions.shape
    dtype, device = log_emissions.dtype, log_emissions.device
    lengths = check_lengths(lengths, B, T, device)

    emissions = log_emissions
    mask = None
    if bool((lengths != T).any()):
        frame_mask = torch.arange(T, device=device)[None, :] < lengths[:, None]  # (B, T)
        emissions = torch.where(frame_mask[..., None], emissions, emissions.new_zeros(()))
        mask = frame_mask.t()[..., None]
    _check_finite_or_neg_inf("log_emissions", emissions)

    initial = _check_vector("log_initial", log_initial, B, S, dtype, device).expand(B, S)
    if log_final is None:
        final = emissions.new_zeros(B, S)
    else:
        final = _check_vector("log_final", log_final, B, S, dtype, device).expand(B, S)
    A = _check_transitions(log_transitions, B, S, dtype, device, banded)
    A = A.expand(B, *A.shape[-2:])
    # Shift every frame by its max over states: the recursions then work on values near 0, which keeps
    # float32 accurate on long sequences; the shifts (constants) are added back to log p(O).
    em = emissions.transpose(0, 1)
    with torch.no_grad():
        shift = em.amax(-1)  # (T, B)
        shift = torch.where(torch.isfinite(shift), shift, shift.new_zeros(()))
        offset = shift.to(torch.float64).sum(0).to(dtype)
    em = em - shift[..., None]
    return _Chain(em, initial, final, A, lengths, mask, banded, offset)


# ----------------------------------------------------------------------------------------------
# the compiled CPU engine
# ----------------------------------------------------------------------------------------------


def _engine(engine: Optional[str], x: Tensor) -> bool:
    """``True`` when the compiled CPU kernels run (``engine``: ``None``, ``"compiled"`` or ``"tensor"``)."""
    if engine not in (None, "compiled", "tensor"):
        raise ValueError(f"engine: expected None, 'compiled' or 'tensor', got {engine!r}")
    cpu = isinstance(x, Tensor) and x.device.type == "cpu"
    if engine == "compiled" and isinstance(x, Tensor) and not cpu:
        raise ValueError("engine: 'compiled' runs on CPU tensors only")
    return engine == "compiled" or (engine is None and cpu)


# Threads for the compiled kernels. A batch is split over numba's thread pool (one sequence, or one group of
# Viterbi lanes, per thread) when it has at least this many frame x state x predecessor updates and torch
# itself may use more than one thread; below that the calling thread runs it (waking the pool costs more than
# it saves, ~0.05 ms: worth it from ~1 ms of work).
_PARALLEL_WORK = {"forward_backward": 1 << 16, "viterbi": 1 << 19}
_VITERBI_LANES = 64


def _kernel_threads(kind: str, groups: int, work: int) -> int:
    """How many threads a compiled ``kind`` kernel over ``groups`` independent groups should use (1: serial)."""
    if groups < 2 or work < _PARALLEL_WORK[kind]:
        return 1
    return min(groups, torch.get_num_threads())


def _numba_threading_layer() -> None:
    """Use numba's ``workqueue`` threading layer unless ``NUMBA_THREADING_LAYER`` says otherwise.

    numba's default on Linux is its OpenMP layer, a second GNU OpenMP runtime next to torch's own whose idle
    threads spin; the workqueue's idle threads sleep, so the torch ops around a parallel kernel keep their
    cores (see ``benchmarks/bench_hmm.py --case threading``). Takes effect if set before numba's first
    parallel launch (importing torchlip does it).
    """
    import os

    if os.environ.get("NUMBA_THREADING_LAYER"):
        return
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return
    numba.config.THREADING_LAYER = "workqueue"


_numba_threading_layer()


class _KernelInputs(NamedTuple):
    emissions: Tensor  # (B, T, S) as given; padding frames never read
    lengths: object  # (B,) int64 numpy array
    initial: Tensor  # (S,) or (B, S), dtype of the emissions
    final: Optional[Tensor]  # (S,) or (B, S), or None (free end)
    transitions: Tensor  # (S, K)/(B, S, K) banded or (S, S)/(B, S, S), dtype of the emissions
    banded: bool
    arrays: tuple  # numpy: float64 init (Bi, S), final (Bf, S), transitions (Bt, S, K) (as given), and their
    #                predecessor structure (ilo, inn, wf) from ``_hmm_kernel.transition_structure``


def _np_values_checked(name: str, a):
    """Raise for NaN / +inf in the float64 array ``a`` (the messages of :func:`_check_finite_or_neg_inf`)."""
    import numpy as np

    total = float(a.sum())
    if not (math.isfinite(total) or total == _NEG_INF):
        if np.isnan(a).any():
            _raise_bad(name, 1)
        if (a == np.inf).any():
            _raise_bad(name, 2)
    return a


def _raise_bad(name: str, status: int) -> None:
    if status == 1:
        raise ValueError(f"{name}: contains NaN")
    raise ValueError(f"{name}: contains +inf (log probabilities must be <= 0 or finite)")


def _np64(x: Tensor, batched_dims: int):
    """``x`` as a float64 C-contiguous array, with a leading batch dim of 1 if it has ``batched_dims - 1`` dims."""
    a = x.detach().to(torch.float64).contiguous().numpy()
    return a.reshape(1, *a.shape) if a.ndim < batched_dims else a


def _kernel_inputs(log_emissions, log_transitions, log_initial, lengths, log_final, banded) -> _KernelInputs:
    """The checks of :func:`_prepare`, on small numpy copies, without the tensor recursion's preprocessing
    (masking, shifts): the kernels read only frames ``t < L`` and check those emissions for NaN / +inf."""
    import numpy as np

    _check_emissions(log_emissions)
    B, T, S = log_emissions.shape
    dtype, device = log_emissions.dtype, log_emissions.device
    if lengths is None:
        lengths_np = np.full(B, T, dtype=np.int64)
    else:
        lengths_np = check_lengths(lengths, B, T, device).numpy()
    initial = _check_vector("log_initial", log_initial, B, S, dtype, device, finite=False)
    final = None if log_final is None else _check_vector("log_final", log_final, B, S, dtype, device, finite=False)
    A = _check_transitions(log_transitions, B, S, dtype, device, banded, finite=False)
    init_np = _np_values_checked("log_initial", _np64(initial, 2))
    final_np = np.zeros((1, S)) if final is None else _np_values_checked("log_final", _np64(final, 2))
    A_np = _np64(A, 3)
    from torchlip.functional import _hmm_kernel

    # the kernels read the transitions through this structure only; it skips (and does not check) the banded
    # entries leaving the chain, i + k >= S
    ilo, inn, wf, bad = _hmm_kernel.transition_structure(A_np, banded)
    if bad:
        _raise_bad("log_transitions", bad)
    return _KernelInputs(log_emissions, lengths_np, initial, final, A, banded, (init_np, final_np, A_np, ilo, inn, wf))


# Largest predecessor-posterior array of one sequence the compiled forward-backward keeps, L S Kf float64
# (only a dense transition matrix with wide rows and long sequences gets near it); beyond it the default
# engine is the tensor recursion.
_KERNEL_MEMORY = 1 << 28


def _kernel_fits(inp: _KernelInputs) -> bool:
    wf = inp.arrays[5]
    return int(inp.lengths.max()) * wf.shape[1] * wf.shape[2] * 8 <= _KERNEL_MEMORY


def _emission_array(em: Tensor):
    """Emissions as a C-contiguous numpy array the kernels read in place (float32 / float64)."""
    em = em.detach()
    if em.dtype not in (torch.float32, torch.float64):
        em = em.to(torch.float64)
    return em.contiguous().numpy()


def _run_kernel(inp: _KernelInputs, want_gamma: bool, want_xi: bool):
    """Run the compiled forward-backward; returns ``(ll (B,), gamma (B, T, S) or None, xi (B, S, Kx) or None)``
    as tensors of the emissions' dtype."""
    import numpy as np

    from torchlip.functional import _hmm_kernel

    B, T, S = inp.emissions.shape
    dtype = inp.emissions.dtype
    em = _emission_array(inp.emissions)
    init, final, A, ilo, inn, wf = inp.arrays
    Kx = A.shape[-1]
    gamma = np.empty((B, T if want_gamma else 0, S), dtype=em.dtype if want_gamma else np.float64)
    xi = np.zeros((B, S, Kx if want_xi else 0))
    ll = np.empty(B)
    status = np.zeros(B, dtype=np.int64)
    work = int(inp.lengths.sum()) * wf.shape[-1] * S
    _hmm_kernel.forward_backward_batch(
        em, inp.lengths, init, final, ilo, inn, wf, inp.banded, want_gamma, want_xi, gamma, xi, ll, status,
        threads=_kernel_threads("forward_backward", B, work),
    )
    _raise_status(status)
    ll_t = torch.from_numpy(ll).to(dtype)
    gamma_t = torch.from_numpy(gamma).to(dtype) if want_gamma else None
    xi_t = torch.from_numpy(xi).to(dtype) if want_xi else None
    return ll_t, gamma_t, xi_t


def _raise_status(status) -> None:
    if status.any():
        _raise_bad("log_emissions", 1 if (status == 1).any() else 2)


def _needs_grad(inp: _KernelInputs) -> bool:
    return torch.is_grad_enabled() and any(
        isinstance(t, Tensor) and t.requires_grad for t in (inp.emissions, inp.initial, inp.final, inp.transitions)
    )


class _CompiledLogPartition(torch.autograd.Function):
    """``log p(O)`` from the compiled kernel, with the posteriors it computes as the gradient:
    ``d log p(O) / d log b_j(o_t) = gamma_t(j)``, ``d / d log a = xi`` (in the layout of the transitions, summed
    over the batch when they are shared), ``d / d log a_{entry,j} = gamma_0(j)``,
    ``d / d log a_{j,exit} = gamma_{L-1}(j)``; zero for sequences with no path. Also returns the posteriors
    (not differentiable). Once differentiable, like :class:`_LogPartition`.
    """

    @staticmethod
    def forward(ctx, emissions, initial, final, transitions, lengths, banded, want_xi, arrays):
        inp = _KernelInputs(emissions, lengths, initial, final, transitions, banded, arrays)
        need_xi = want_xi or ctx.needs_input_grad[3]
        ll, gamma, xi = _run_kernel(inp, True, need_xi)
        ctx.save_for_backward(gamma, xi if need_xi else None)
        ctx.lengths, ctx.shapes = lengths, (initial.shape, None if final is None else final.shape, transitions.shape)
        outs = (ll, gamma) + ((xi,) if need_xi else (gamma.new_zeros(0),))
        ctx.mark_non_differentiable(*outs[1:])
        return outs

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad, _g_gamma, _g_xi):
        gamma, xi = ctx.saved_tensors
        need = ctx.needs_input_grad
        init_shape, final_shape, trans_shape = ctx.shapes
        g = grad[:, None]
        out = [None] * 8
        if need[0]:
            out[0] = gamma * grad[:, None, None]
        if need[1]:
            gi = gamma[:, 0] * g
            out[1] = gi if len(init_shape) == 2 else gi.sum(0)
        if need[2]:
            last = torch.as_tensor(ctx.lengths - 1, dtype=torch.long)
            gf = gamma[torch.arange(gamma.shape[0]), last] * g
            out[2] = gf if len(final_shape) == 2 else gf.sum(0)
        if need[3]:
            gt = xi * grad[:, None, None]
            out[3] = gt if len(trans_shape) == 3 else gt.sum(0)
        return tuple(out)


def _compiled_forward_backward(inp: _KernelInputs, want_gamma: bool, want_xi: bool):
    """``(log p(O) (B,), gamma or None, xi or None)``; ``log p(O)`` differentiable when an input requires grad."""
    if _needs_grad(inp):
        ll, gamma, xi = _CompiledLogPartition.apply(
            inp.emissions, inp.initial, inp.final, inp.transitions, inp.lengths, inp.banded, want_xi, inp.arrays
        )
        return ll, gamma, (xi if want_xi else None)
    return _run_kernel(inp, want_gamma, want_xi)


def _as_np64(x: Tensor, batched_dims: int):
    """:func:`_np64` without the copies and casts when ``x`` is float64 and C-contiguous already."""
    x = x.detach()
    if x.dtype != torch.float64 or not x.is_contiguous():
        x = x.to(torch.float64).contiguous()
    a = x.numpy()
    return a.reshape(1, *a.shape) if a.ndim < batched_dims else a


_MODEL_CACHE: dict = {}
_MODEL_CACHE_SIZE = 32
_MODEL_CACHE_ELEMENTS = 1 << 12  # larger models (all their arrays together) are converted and analysed every call


def _viterbi_model(initial: Tensor, final: Optional[Tensor], A: Tensor, banded: bool, S: int) -> tuple:
    """The model arrays the Viterbi kernel reads: float64 ``init (Bi, S)``, ``final (Bf, S)`` (zeros ``(1, S)``
    for a free end) and the predecessor structure ``(ilo, inn, wf)`` of ``A`` (see
    ``_hmm_kernel.transition_structure``, which skips, and does not check, the banded entries leaving the chain).

    ``initial``, ``final`` and ``A`` are tensors of one dtype with valid shapes. Raises for NaN / +inf. A small
    float32 / float64 model is remembered by value (a model decoded batch after batch is converted, checked
    and analysed once): the arrays returned are shared, read only."""
    import numpy as np

    from torchlip.functional import _hmm_kernel

    key = None
    size = A.numel() + initial.numel() + (0 if final is None else final.numel())
    if size <= _MODEL_CACHE_ELEMENTS and A.dtype in (torch.float32, torch.float64):
        key = (A.dtype, banded, A.shape, initial.shape, None if final is None else final.shape,
               A.detach().numpy().tobytes(), initial.detach().numpy().tobytes(),
               None if final is None else final.detach().numpy().tobytes())
        hit = _MODEL_CACHE.get(key)
        if hit is not None:
            return hit
    # copies (_as_np64 may return a view of the caller's tensor, which may change after it is remembered)
    init_np = _np_values_checked("log_initial", _as_np64(initial, 2).copy())
    final_np = np.zeros((1, S)) if final is None else _np_values_checked("log_final", _as_np64(final, 2).copy())
    ilo, inn, wf, bad = _hmm_kernel.transition_structure(_as_np64(A, 3), banded)
    if bad:
        _raise_bad("log_transitions", bad)
    arrays = (init_np, final_np, ilo, inn, wf)
    if key is not None:
        if len(_MODEL_CACHE) >= _MODEL_CACHE_SIZE:
            _MODEL_CACHE.pop(next(iter(_MODEL_CACHE)))
        _MODEL_CACHE[key] = arrays
    return arrays


@functools.lru_cache(maxsize=16)
def _full_lengths(B: int, T: int):
    """``(B,)`` int64 array of ``T`` (shared, read only): the lengths when none are given."""
    import numpy as np

    return np.full(B, T, dtype=np.int64)


def _compiled_viterbi(log_emissions, log_transitions, log_initial, lengths, log_final, banded) -> "Viterbi":
    """The CPU path of :func:`viterbi`: the checks of :func:`_kernel_inputs` (the kernel checks the emissions it
    reads, frames ``t < L``, for NaN / +inf), then the same recursion, compiled (see ``_hmm_kernel``).

    Few tensor operations per call: inputs already in the emissions' dtype with valid shapes are not converted,
    and a small model's arrays are remembered between calls (:func:`_viterbi_model`)."""
    import numpy as np

    from torchlip.functional import _hmm_kernel

    _check_emissions(log_emissions)
    B, T, S = log_emissions.shape
    dtype, device = log_emissions.dtype, log_emissions.device
    if lengths is None:
        lengths_np = _full_lengths(B, T)
        frames = B * T
    else:
        lengths_np = check_lengths(lengths, B, T, device).numpy()
        frames = int(lengths_np.sum())
    ready = lambda x: isinstance(x, Tensor) and x.dtype == dtype and x.device == device  # noqa: E731
    # tensors already in the emissions' dtype and device with valid shapes need no conversion; anything else
    # goes through the checks (and messages) of _check_vector / _check_transitions
    if ready(log_initial) and log_initial.shape in ((S,), (B, S)):
        initial = log_initial
    else:
        initial = _check_vector("log_initial", log_initial, B, S, dtype, device, finite=False)
    if log_final is None or (ready(log_final) and log_final.shape in ((S,), (B, S))):
        final = log_final
    else:
        final = _check_vector("log_final", log_final, B, S, dtype, device, finite=False)
    A = log_transitions
    if not (ready(A) and A.dim() in (2, 3) and A.shape[-2] == S and (A.dim() == 2 or A.shape[0] == B)
            and (A.shape[-1] >= 1 if banded else A.shape[-1] == S)):
        A = _check_transitions(log_transitions, B, S, dtype, device, banded, finite=False)
    init, final_np, ilo, inn, wf = _viterbi_model(initial, final, A, banded, S)
    em = log_emissions.detach()
    em = (em if dtype in (torch.float32, torch.float64) else em.to(torch.float64)).contiguous().numpy()
    paths = np.empty((B, T), dtype=np.int64)
    best = np.empty(B, dtype=em.dtype)  # the kernel's float64 scores, rounded to the emissions' dtype
    status = np.zeros(B, dtype=np.int64)
    work = frames * wf.shape[-1] * S
    # lanes: sequences decoded side by side (vectorised over the batch); their backpointers (T S lanes int8)
    # are kept within ~32 MB. The lane kernel stores the winning offset in int8: up to 127 predecessors.
    threads = _kernel_threads("viterbi", B, work)
    if wf.shape[-1] > 127:
        lanes = 1
    else:
        lanes = min(_VITERBI_LANES, -(-B // threads), max(1, (1 << 25) // max(1, T * S)))
    threads = _kernel_threads("viterbi", -(-B // lanes), work)
    if _hmm_kernel.viterbi_batch(em, lengths_np, init, final_np, ilo, inn, wf, lanes, paths, best, status,
                                 threads=threads):
        _raise_status(status)
    best = torch.from_numpy(best)
    return Viterbi(best if best.dtype == dtype else best.to(dtype), torch.from_numpy(paths))


# ----------------------------------------------------------------------------------------------
# the recursion
# ----------------------------------------------------------------------------------------------


class _LogSumExp(torch.autograd.Function):
    """``logsumexp`` over the last dim whose gradient is 0 (not NaN) where every input is ``-inf``."""

    @staticmethod
    def forward(ctx, x):
        out = torch.logsumexp(x, -1)
        ctx.save_for_backward(x, out)
        return out

    @staticmethod
    def backward(ctx, grad):
        x, out = ctx.saved_tensors
        finite = torch.isfinite(out)
        safe = torch.where(finite, out, out.new_zeros(()))
        w = torch.exp(x - safe[..., None]) * finite[..., None]
        return grad[..., None] * w


def _logsumexp(x: Tensor) -> Tensor:
    if torch.is_grad_enabled() and x.requires_grad:
        return _LogSumExp.apply(x)
    return torch.logsumexp(x, -1)


_RENORM = 4


@contextlib.contextmanager
def _flush_subnormals():
    """Flush subnormal floats to zero on CPU while the recursion runs.

    ``logaddexp(a, b)`` computes ``exp(-|a - b|)``, which is subnormal when the terms differ by more than
    ~87 (float32) or ~708 (float64) nats -- common in long left-to-right chains -- and subnormal arithmetic
    is several times slower. Flushing changes results by less than 1e-38 relative. The previous mode is
    restored on exit.
    """
    probe = torch.tensor([1e-39], dtype=torch.float32)
    already = bool((probe * 1.0) == 0)
    if already or not torch.set_flush_denormal(True):
        yield
        return
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def _finite_max(x: Tensor) -> Tensor:
    """``max`` over the last dim, 0 where it is not finite."""
    m = x.amax(-1)
    return torch.where(torch.isfinite(m), m, m.new_zeros(()))


def _scan(emissions: Tensor, init: Tensor, weights: Tensor, pad: Optional[tuple], use_max: bool):
    """One left-to-right pass of ``v_t(j) = e_t(j) + reduce_k(v_{t-1}(src(j, k)) + W(j, k))``.

    ``emissions (T, B, S)``; ``init (B, S)``; ``weights W (B, S, K)``; ``pad``: ``None`` for the dense
    layout (``src(j, k) = k``) or ``(left, right)``: ``src(j, k) = j - left + k`` (banded). ``reduce`` is
    logsumexp, or max when ``use_max`` (ties go to the lowest ``k``). Frames beyond a sequence's length are
    computed but never read (the caller reads frame ``L - 1`` and masks the rest).

    Every ``_RENORM`` frames ``post_t`` is shifted by its max over states (so that values stay near 0 and
    float32 keeps its precision over long sequences); ``pre`` is stored before that shift, so ``pre_{t+1}``
    and ``post_t`` always carry the same shift.

    Returns ``(post (T, B, S), pre (T, B, S), argmax (T-1, B, S) or None, shift (T, B))`` with
    ``pre_t = reduce(...)`` (``pre_0 = init``), ``post_t = pre_t + e_t - (shift_t - shift_{t-1})`` and
    ``shift_t`` the total (detached) amount subtracted up to frame ``t``.
    """
    T, B, S = emissions.shape
    K = weights.shape[-1]
    track = torch.is_grad_enabled() and (emissions.requires_grad or weights.requires_grad or init.requires_grad)
    step_shift = emissions.new_zeros(T, B)
    if track:  # differentiable: out-of-place steps, safe logsumexp gradient
        em = emissions.unbind(0)  # one backward node for all frames (indexing would be quadratic)
        post = init + em[0]
        posts, pres, args = [post], [init], []
        for t in range(1, T):
            if pad is None:
                cand = post.unsqueeze(1) + weights
            else:
                padded = F.pad(post, pad, value=_NEG_INF)
                cand = torch.stack([padded[:, k : k + S] for k in range(K)], -1) + weights
            if use_max:
                pre, arg = cand.max(-1)
                args.append(arg)
            else:
                pre = _logsumexp(cand)
            post = pre + em[t]
            if t % _RENORM == 0:
                m = _finite_max(post.detach())
                step_shift[t] = m
                post = post - m[:, None]
            posts.append(post)
            pres.append(pre)
        return torch.stack(posts), torch.stack(pres), (torch.stack(args) if use_max else None), step_shift.cumsum(0)

    # in place: each step reads frame t-1 of a padded buffer (pad columns hold -inf) and writes frame t
    left, right = (0, 0) if pad is None else pad
    buf = emissions.new_full((T, B, S + left + right), _NEG_INF)
    posts = buf[:, :, left : left + S]
    pres = emissions.new_empty(T, B, S)
    pres[0] = init
    torch.add(init, emissions[0], out=posts[0])
    args = torch.empty(max(T - 1, 0), B, S, dtype=torch.long, device=emissions.device) if use_max else None
    w = [weights[:, :, k].contiguous() for k in range(K)] if pad is not None else None
    for t in range(1, T):
        src = buf[t - 1]
        pre = pres[t]
        if pad is None:
            cand = src.unsqueeze(1) + weights
            if use_max:
                torch.max(cand, -1, out=(pre, args[t - 1]))
            else:
                torch.logsumexp(cand, -1, out=pre)
        elif use_max:
            arg = args[t - 1]
            torch.add(src[:, 0:S], w[0], out=pre)
            arg.zero_()
            for k in range(1, K):
                c = src[:, k : k + S] + w[k]
                better = c > pre
                torch.where(better, c, pre, out=pre)
                arg.masked_fill_(better, k)
        else:
            torch.add(src[:, 0:S], w[0], out=pre)
            for k in range(1, K):
                torch.logaddexp(pre, src[:, k : k + S] + w[k], out=pre)
        post = posts[t]
        torch.add(pre, emissions[t], out=post)
        if t % _RENORM == 0:
            m = _finite_max(post)
            step_shift[t] = m
            post.sub_(m[:, None])
    return posts, pres, args, step_shift.cumsum(0)


def _forward_weights(chain: _Chain):
    """Weights and padding of the forward pass (incoming layout)."""
    A = chain.transitions
    if not chain.banded:
        return A.transpose(1, 2), None  # W[j, i] = log a_ij
    B, S, K = A.shape
    # W[j, k'] = log a_{j - (K-1-k'), K-1-k'} with src(j, k') = j - (K-1) + k'
    Apad = F.pad(A, (0, 0, K - 1, 0), value=_NEG_INF)  # (B, S+K-1, K): row r -> state r-(K-1)
    j = torch.arange(S, device=A.device)[:, None]
    kp = torch.arange(K, device=A.device)[None, :]
    k = K - 1 - kp
    rows = (j - k + K - 1).expand(S, K)
    W = Apad[:, rows, k.expand(S, K)]  # (B, S, K)
    return W, (K - 1, 0)


def _reverse_weights(chain: _Chain):
    """Weights and padding of the backward pass run as a forward pass on the reversed chain."""
    A = chain.transitions
    if not chain.banded:
        return A, None  # W[i, j] = log a_ij, src = j
    K = A.shape[-1]
    return A, (0, K - 1)  # src(i, k) = i + k


def _flip_index(lengths: Tensor, T: int) -> Tensor:
    """``(T, B)`` index reversing each sequence within its length (padding frames stay in place)."""
    t = torch.arange(T, device=lengths.device)[:, None]
    L = lengths[None, :]
    return torch.where(t < L, L - 1 - t, t)


def _time_gather(x: Tensor, index: Tensor) -> Tensor:
    """``x (T, B, S)`` gathered along time by ``index (T, B)``."""
    return x.gather(0, index[..., None].expand_as(x))


def _last(x: Tensor, lengths: Tensor) -> Tensor:
    """``x (T, B, ...) -> (B, ...)`` at frame ``lengths - 1`` of each sequence."""
    idx = (lengths - 1).reshape(1, -1, *([1] * (x.dim() - 2)))
    return x.gather(0, idx.expand(1, *x.shape[1:]))[0]


def _forward_pass(chain: _Chain):
    """``alpha (T, B, S)`` (shifted per frame) and ``log p(O) - offset (B,)``."""
    W, pad = _forward_weights(chain)
    with _flush_subnormals():
        alpha, _, _, shift = _scan(chain.emissions, chain.initial, W, pad, use_max=False)
    ll = _logsumexp(_last(alpha, chain.lengths) + chain.final) + _last(shift, chain.lengths)
    return alpha, ll


@torch.no_grad()
def _backward_pass(chain: _Chain, alpha: Tensor, want_xi: bool):
    """The beta recursion (the forward scan on the reversed chain) and the posteriors.

    Returns ``gamma (T, B, S)`` (zero on padding and for sequences with no path) and, if ``want_xi``,
    ``xi (B, S, S)`` / ``(B, S, K)``.
    """
    T = alpha.shape[0]
    flip = None if chain.mask is None else _flip_index(chain.lengths, T)
    rev_em = chain.emissions.flip(0) if flip is None else _time_gather(chain.emissions, flip)
    Wr, padr = _reverse_weights(chain)
    with _flush_subnormals():
        rpost, rpre, _, _ = _scan(rev_em, chain.final, Wr, padr, use_max=False)
    unflip = (lambda x: x.flip(0)) if flip is None else (lambda x: _time_gather(x, flip))
    beta = unflip(rpre)  # beta_t(i), with the same per-frame shift as alpha's partner frame
    ab = alpha + beta
    log_z = torch.logsumexp(ab, -1, keepdim=True)  # (T, B, 1)
    dead = ~torch.isfinite(log_z)
    if chain.mask is not None:
        dead = dead | ~chain.mask
    gamma = torch.where(dead, ab.new_zeros(()), torch.softmax(ab, -1))
    xi = None
    if want_xi:
        log_z_safe = torch.where(dead, log_z.new_zeros(()), log_z)
        xi = _transition_posteriors(chain, alpha, unflip(rpost), log_z_safe, dead)
    return gamma, xi


class _LogPartition(torch.autograd.Function):
    """``log p(O)`` whose backward pass is the beta recursion: ``d log p(O) / d log b_j(o_t) = gamma_t(j)``,
    ``d / d log a = xi``, ``d / d log a_{entry,j} = gamma_0(j)``, ``d / d log a_{j,exit} = gamma_{L-1}(j)``.
    Sequences with no path get zero gradients. Once differentiable.
    """

    @staticmethod
    def forward(ctx, emissions, initial, final, transitions, lengths, mask, banded, precomputed):
        chain = _Chain(emissions, initial, final, transitions, lengths, mask, banded, None)
        alpha, ll = _forward_pass(chain) if precomputed is None else precomputed
        ctx.save_for_backward(emissions, initial, final, transitions, lengths, alpha)
        ctx.mask, ctx.banded = mask, banded
        return ll

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        emissions, initial, final, transitions, lengths, alpha = ctx.saved_tensors
        chain = _Chain(emissions, initial, final, transitions, lengths, ctx.mask, ctx.banded, None)
        need = ctx.needs_input_grad
        gamma, xi = _backward_pass(chain, alpha, want_xi=need[3])
        g = grad[:, None]
        return (
            gamma * grad[None, :, None] if need[0] else None,
            gamma[0] * g if need[1] else None,
            _last(gamma, lengths) * g if need[2] else None,
            xi * grad[:, None, None] if need[3] else None,
            None, None, None, None,
        )


def _apply_log_partition(chain: _Chain, precomputed=None) -> Tensor:
    ll = _LogPartition.apply(
        chain.emissions, chain.initial, chain.final, chain.transitions, chain.lengths, chain.mask, chain.banded,
        precomputed,
    )
    return ll + chain.offset


def log_partition(
    log_emissions: Tensor,
    log_transitions: Tensor,
    log_initial: Tensor,
    lengths: Union[None, Tensor, Sequence[int]] = None,
    *,
    log_final: Optional[Tensor] = None,
    banded: bool = False,
    engine: Optional[str] = None,
) -> Tensor:
    """Differentiable log-likelihood ``log p(O) = logsumexp_j(alpha_{L-1}(j) + log a_{j,exit})``, shape ``(B,)``.

    Shapes: ``log_emissions (B, T, S)``, ``log_transitions`` ``(S, S)``/``(B, S, S)`` (or ``(S, K)``/``(B, S, K)``
    with ``banded=True``), ``log_initial`` and ``log_final`` ``(S,)``/``(B, S)``, ``lengths (B,)``.
    The backward pass is the beta recursion: the gradient with respect to ``log_emissions`` is the state
    posteriors ``gamma``, with respect to ``log_transitions`` the transition posteriors ``sum_t xi_t``.
    ``engine`` as in :func:`forward_backward` (with the compiled engine the posteriors are computed in the
    forward call when an input requires grad, and kept for the backward pass).
    """
    if _engine(engine, log_emissions):
        inp = _kernel_inputs(log_emissions, log_transitions, log_initial, lengths, log_final, banded)
        if engine == "compiled" or _kernel_fits(inp) or not _needs_grad(inp):
            return _compiled_forward_backward(inp, False, False)[0]
    chain = _prepare(log_emissions, log_transitions, log_initial, lengths, log_final, banded)
    if not torch.is_grad_enabled():
        return _forward_pass(chain)[1] + chain.offset
    return _apply_log_partition(chain)


def _log_partition_tracked(log_emissions, log_transitions, log_initial, lengths, log_final, banded) -> Tensor:
    """:func:`log_partition` with autograd recording every step of the recursion (for ``method="autograd"``)."""
    chain = _prepare(log_emissions, log_transitions, log_initial, lengths, log_final, banded)
    return _forward_pass(chain)[1] + chain.offset


def forward_backward(
    log_emissions: Tensor,
    log_transitions: Tensor,
    log_initial: Tensor,
    lengths: Union[None, Tensor, Sequence[int]] = None,
    *,
    log_final: Optional[Tensor] = None,
    banded: bool = False,
    return_transitions: bool = False,
    method: str = "backward",
    engine: Optional[str] = None,
) -> ForwardBackward:
    """Forward-backward in log space.

    Args:
        log_emissions: ``(B, T, S)`` ``log b_j(o_t)``; float32 or float64; padding frames are ignored.
        log_transitions: ``(S, S)`` / ``(B, S, S)`` ``log a_ij``, or with ``banded=True`` ``(S, K)`` /
            ``(B, S, K)`` ``log a_{i,i+k}``.
        log_initial: ``(S,)`` / ``(B, S)`` ``log a_{entry,j}``.
        lengths: ``(B,)`` frames per sequence (``1 <= L <= T``); ``None``: all ``T``.
        log_final: ``(S,)`` / ``(B, S)`` ``log a_{j,exit}``; ``None``: zeros (free end).
        return_transitions: also return ``sum_{t<L-1} xi_t`` in the layout of ``log_transitions``
            (``(B, S, S)`` or ``(B, S, K)``).
        method: ``"backward"`` (hand-written beta recursion: the same scan on the reversed chain) or
            ``"autograd"`` (autograd through every step: ``gamma = d log p(O) / d log_emissions``,
            ``xi = d log p(O) / d log a``; always the tensor recursion).
        engine: for ``"backward"``: ``None`` (the compiled kernel of :mod:`torchlip.functional._hmm_kernel` on
            CPU tensors, the tensor recursion elsewhere), ``"compiled"`` or ``"tensor"`` (the reference
            implementation). Both give the same values, posteriors and gradients up to rounding; the compiled
            kernel works in float64 whatever the input dtype and visits, per state, only the range of
            predecessors with finite ``log a_ij`` (``k + 1`` for a left-to-right model with maximum skip ``k``,
            dense or banded layout): ``O(B T S (k + 1))``.

    Returns:
        :class:`ForwardBackward` ``(log_likelihood (B,), state_posteriors (B, T, S), transition_posteriors)``.
        With ``"backward"``, ``gamma_t(j) = softmax_j(alpha_t(j) + beta_t(j))``, i.e. normalised by
        ``log Z_t = logsumexp_j(alpha_t + beta_t)`` (equal to ``log p(O)`` up to rounding), so that every frame
        sums to 1 to machine precision. A sequence with ``log p(O) = -inf`` (no path) gets zero posteriors,
        never NaN. With ``"backward"`` the log-likelihood is differentiable (as :func:`log_partition`);
        posteriors are not.
    """
    if method not in ("backward", "autograd"):
        raise ValueError(f"method: expected 'backward' or 'autograd', got {method!r}")
    if method == "autograd":
        if engine not in (None, "compiled", "tensor"):
            raise ValueError(f"engine: expected None, 'compiled' or 'tensor', got {engine!r}")
        return _forward_backward_autograd(
            log_emissions, log_transitions, log_initial, lengths, log_final, banded, return_transitions
        )
    if _engine(engine, log_emissions):
        inp = _kernel_inputs(log_emissions, log_transitions, log_initial, lengths, log_final, banded)
        if engine == "compiled" or _kernel_fits(inp):
            ll, gamma, xi = _compiled_forward_backward(inp, True, return_transitions)
            return ForwardBackward(ll, gamma, xi)
    chain = _prepare(log_emissions, log_transitions, log_initial, lengths, log_final, banded)
    with torch.no_grad():
        plain = _Chain(*(t.detach() if isinstance(t, Tensor) else t for t in chain))
        alpha, ll = _forward_pass(plain)
        gamma, xi = _backward_pass(plain, alpha, return_transitions)
    if torch.is_grad_enabled() and any(
        isinstance(t, Tensor) and t.requires_grad for t in (chain.emissions, chain.initial, chain.final, chain.transitions)
    ):
        log_likelihood = _apply_log_partition(chain, precomputed=(alpha, ll))
    else:
        log_likelihood = ll + chain.offset
    return ForwardBackward(log_likelihood, gamma.transpose(0, 1), xi)


def _transition_posteriors(chain: _Chain, alpha: Tensor, ebeta: Tensor, log_z: Tensor, dead: Tensor) -> Tensor:
    """``sum_{t < L-1} exp(alpha_t(i) + log a_ij + log b_j(o_{t+1}) + beta_{t+1}(j) - log Z_t)``.

    ``ebeta_t = log b(o_t) + beta_t`` ``(T, B, S)``. Result ``(B, S, S)`` dense or ``(B, S, K)`` banded.
    """
    T, B, S = alpha.shape
    A = chain.transitions
    K = A.shape[-1]
    out = A.new_zeros(B, S, K)
    if T == 1:
        return out
    # a transition t -> t+1 exists iff t+1 < L; dead frames contribute nothing
    valid = ~dead[:-1]  # (T-1, B, 1)
    if chain.mask is not None:
        valid = valid & chain.mask[1:]
    if chain.banded:
        # each term is a probability (<= 1), so it is exponentiated directly and summed over t
        base = torch.where(valid, alpha[:-1] - log_z[:-1], alpha.new_full((), _NEG_INF))  # (T-1, B, S)
        nxt = ebeta[1:]
        for k in range(min(K, S)):
            lx = base[:, :, : S - k] + nxt[:, :, k:] + A[:, : S - k, k]
            out[:, : S - k, k] = torch.exp(lx).sum(0)
        return out
    step = max(1, _CHUNK_ELEMENTS // max(1, B * S * K))
    for t0 in range(0, T - 1, step):
        t1 = min(T - 1, t0 + step)
        lx = alpha[t0:t1, :, :, None] + A + ebeta[t0 + 1 : t1 + 1, :, None, :] - log_z[t0:t1, :, :, None]
        lx = torch.where(valid[t0:t1, :, :, None], lx, lx.new_full((), _NEG_INF))
        out = out + torch.exp(lx).sum(0)
    return out


def _forward_backward_autograd(log_emissions, log_transitions, log_initial, lengths, log_final, banded, want_xi):
    B = log_emissions.shape[0] if isinstance(log_emissions, Tensor) and log_emissions.dim() == 3 else 0
    with torch.enable_grad():
        em = log_emissions.detach().requires_grad_(True)
        A = torch.as_tensor(log_transitions).detach()
        if want_xi:
            A = A.to(em.dtype).expand(B, *A.shape[-2:]).clone().requires_grad_(True)
        ll = _log_partition_tracked(em, A, log_initial, lengths, log_final, banded)
        ok = torch.isfinite(ll)
        target = torch.where(ok, ll, ll.new_zeros(())).sum()
        with _flush_subnormals():
            grads = torch.autograd.grad(target, (em, A) if want_xi else (em,))
    gamma = torch.where(ok[:, None, None], torch.nan_to_num(grads[0], nan=0.0), grads[0].new_zeros(()))
    xi = None
    if want_xi:
        xi = torch.where(ok[:, None, None], torch.nan_to_num(grads[1], nan=0.0), grads[1].new_zeros(()))
    return ForwardBackward(ll.detach(), gamma, xi)


def viterbi(
    log_emissions: Tensor,
    log_transitions: Tensor,
    log_initial: Tensor,
    lengths: Union[None, Tensor, Sequence[int]] = None,
    *,
    log_final: Optional[Tensor] = None,
    banded: bool = False,
    engine: Optional[str] = None,
) -> Viterbi:
    """Most likely state sequence: the forward recursion in the ``(max, +)`` semiring plus backtracking.

    Shapes as :func:`forward_backward`. Returns :class:`Viterbi` ``(best_log_likelihood (B,), paths (B, T))``
    with ``best = max_q log p(O, q)``; ``paths`` is long, ``-1`` on padding frames and for sequences with no
    path (``best = -inf``). Ties go to the lowest-numbered predecessor.

    ``engine``: ``None`` (compiled recursion on CPU tensors, tensor ops elsewhere), ``"compiled"`` or
    ``"tensor"``; both give the same paths.
    """
    if _engine(engine, log_emissions):
        return _compiled_viterbi(log_emissions, log_transitions, log_initial, lengths, log_final, banded)
    chain = _prepare(log_emissions, log_transitions, log_initial, lengths, log_final, banded)
    T, B, S = chain.emissions.shape
    W, pad = _forward_weights(chain)
    with torch.no_grad():
        with _flush_subnormals():
            delta, _, arg, shift = _scan(chain.emissions, chain.initial, W.detach(), pad, use_max=True)
        best, cur = (_last(delta, chain.lengths) + chain.final).max(-1)  # (B,)
        best = best + _last(shift, chain.lengths)
        best = best + chain.offset
        if pad is not None:  # banded: src(j, k) = j - left + k (outside 0..S-1 only off every path: clamped)
            src = (arg + (torch.arange(S, device=arg.device) - pad[0])[None, None, :]).clamp_(0, S - 1)
        else:
            src = arg
        lengths = chain.lengths
        ok = torch.isfinite(best)
        paths = torch.full((B, T), -1, dtype=torch.long, device=best.device)
        for t in range(T - 1, -1, -1):
            active = t < lengths
            paths[:, t] = torch.where(active & ok, cur, -1)
            if t > 0:
                prev = src[t - 1].gather(1, cur[:, None])[:, 0]
                cur = torch.where(active, prev, cur)
    return Viterbi(best, paths)


# ----------------------------------------------------------------------------------------------
# emission densities
# ----------------------------------------------------------------------------------------------

_LOG_2PI = 1.8378770664093453


def diag_gmm_log_likelihood(
    observations: Tensor,
    means: Tensor,
    log_variances: Tensor,
    log_weights: Tensor,
    *,
    return_components: bool = False,
):
    """Log densities of a pool of diagonal-covariance Gaussian mixtures, computed as matrix products.

    ``log b_j(o) = logsumexp_m [log c_jm + log N(o; mu_jm, diag(sigma^2_jm))]`` with
    ``log N = -1/2 [D log 2 pi + sum_d log sigma^2 + sum_d o_d^2 / sigma^2 - 2 o_d mu_d / sigma^2 + mu_d^2 / sigma^2]``:
    the quadratic form is expanded so that all ``S * M`` components (weights and normalisers included) are two
    ``(N, D) @ (D, S M)`` products (of ``o^2`` and of ``o``) added to the constants.
    Observations and means are first centred on the mean of the means (less cancellation in float32).

    Shapes: ``observations (..., D)``, ``means (S, M, D)``, ``log_variances (S, M, D)``, ``log_weights (S, M)``
    (normalised here with ``log_softmax`` over ``M``; ``-inf`` marks an unused component).
    Returns ``(..., S)``, and with ``return_components`` also the per-component terms
    ``log c_jm + log N_jm(o)`` of shape ``(..., S, M)`` (a transposed view of ``(..., M, S)`` storage).
    """
    S, M, D = means.shape
    if observations.shape[-1] != D:
        raise ValueError(f"observations: expected feature dimension {D}, got {observations.shape[-1]}")
    lead = observations.shape[:-1]
    x = observations.reshape(-1, D)
    centre = means.detach().reshape(-1, D).mean(0)
    x = x - centre
    # component-major layout (N, M, S): the reduction over M then runs on contiguous (N, S) slices
    mu = (means - centre).transpose(0, 1)  # (M, S, D)
    lv = log_variances.transpose(0, 1)
    prec = torch.exp(-lv)
    # log c_jm + log N_jm(o) = const_jm + o^2 . (-prec_jm / 2) + o . (mu_jm prec_jm) for every component
    const = (
        torch.log_softmax(log_weights, -1).t()
        - 0.5 * (D * _LOG_2PI + lv.sum(-1) + (mu * mu * prec).sum(-1))
    )  # (M, S)
    # two products added to the constants (no (N, 2 D + 1) feature copy)
    comp = torch.addmm(const.reshape(1, M * S), x * x, (-0.5 * prec).reshape(M * S, D).t())
    comp = torch.addmm(comp, x, (mu * prec).reshape(M * S, D).t()).reshape(-1, M, S)  # (N, M, S)
    if M <= 4:
        out = comp[:, 0]
        for m in range(1, M):
            out = torch.logaddexp(out, comp[:, m])
    else:
        out = torch.logsumexp(comp, 1)
    out = out.reshape(*lead, S)
    comp = comp.reshape(*lead, M, S).transpose(-1, -2)  # (..., S, M) view of the (..., M, S) storage
    return (out, comp) if return_components else out


def msd_log_likelihood(
    observations: Tensor,
    voiced: Tensor,
    means: Tensor,
    log_variances: Tensor,
    log_weights: Tensor,
    log_space_weights: Tensor,
    *,
    return_components: bool = False,
):
    """Multi-space distribution (Tokuda et al. 2002) with a voiced ``D``-dim space and an unvoiced 0-dim space.

    ``log b_j(o) = log w_j,voiced + log GMM_j(o)`` for voiced frames and ``log w_j,unvoiced`` otherwise.

    Shapes: ``observations (..., D)`` (values on unvoiced frames are ignored), ``voiced (...)`` bool,
    ``means``/``log_variances (S, M, D)``, ``log_weights (S, M)``, ``log_space_weights (S, 2)``
    (``[voiced, unvoiced]``, normalised here with ``log_softmax``). Returns ``(..., S)``; with
    ``return_components`` also ``(..., S, M)`` component terms of the voiced space (``-inf`` on unvoiced frames).
    """
    x = torch.where(voiced[..., None], observations, observations.new_zeros(()))
    gmm, comp = diag_gmm_log_likelihood(x, means, log_variances, log_weights, return_components=True)
    lw = torch.log_softmax(log_space_weights, -1)
    v = voiced[..., None]
    out = torch.where(v, gmm + lw[:, 0], lw[:, 1].expand_as(gmm))
    if not return_components:
        return out
    comp = torch.where(v[..., None], comp + lw[:, 0, None], comp.new_full((), _NEG_INF))
    return out, comp
