"""The compiled CPU engine of :mod:`torchlip.functional.hmm`: the calls into the numba kernels of
:mod:`torchlip.functional._hmm_kernel`.

The kernels run the same recursions as the tensor engine in float64 whatever the input dtype, every state
visiting only the range of its predecessors with finite ``log a_ij``. Their inputs are checked here on small
numpy copies (the kernels check the emission frames they read, ``t < L``, for NaN / ``+inf``); large batches
are spread over numba's thread pool. With an input that requires grad, ``log p(O)`` is a
:class:`torch.autograd.Function` (:class:`_CompiledLogPartition`) whose backward returns the posteriors the
kernel computed: ``d log p(O) / d log b_j(o_t) = gamma_t(j)``, ``d / d log a = xi``.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Optional

import torch
from torch import Tensor

from torchlip.functional._hmm_inputs import (_NEG_INF, _check_emissions, _check_transitions, _check_vector,
                                             check_lengths)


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
    """``x`` as a float64 C-contiguous array, with a leading batch dim of 1 if it has ``batched_dims - 1`` dims: a
    view of ``x`` when it is float64 and C-contiguous already (no copy, no cast), else a converted copy."""
    x = x.detach()
    if x.dtype != torch.float64 or not x.is_contiguous():
        x = x.to(torch.float64).contiguous()
    a = x.numpy()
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
    # copies (_np64 may return a view of the caller's tensor, which may change after it is remembered)
    init_np = _np_values_checked("log_initial", _np64(initial, 2).copy())
    final_np = np.zeros((1, S)) if final is None else _np_values_checked("log_final", _np64(final, 2).copy())
    ilo, inn, wf, bad = _hmm_kernel.transition_structure(_np64(A, 3), banded)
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


def _compiled_viterbi(log_emissions, log_transitions, log_initial, lengths, log_final, banded) -> tuple:
    """The CPU path of :func:`~torchlip.functional.hmm.viterbi`, ``(best (B,), paths (B, T))``: the checks of :func:`_kernel_inputs` (the kernel checks the emissions it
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
    return best if best.dtype == dtype else best.to(dtype), torch.from_numpy(paths)
