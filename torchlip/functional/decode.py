"""Recognition: time-synchronous Viterbi decoding over a loop of unit HMMs with a bigram language model.

The search network is HTK's word loop (HVite with a bigram): from the sentence start any unit may follow,
after any unit any unit (or the sentence end) may follow. A hypothesis is a unit sequence ``u_1 .. u_n``
(``n >= 1``) with a state path ``q_0 .. q_{L-1}`` through the concatenated unit HMMs; its score is

    sum_t log b_{q_t}(o_t)
  + sum_i [ log a(entry -> j_i) + sum of the within-unit log a(i -> i + k) + log a(last_i -> exit) ]
  + sum_i [ lm_scale log P(u_i | u_{i-1}) + insertion_penalty ] + lm_scale log P(</s> | u_n),     u_0 = <s>,

i.e. at every unit boundary HTK's ``a(i -> exit) a(entry' -> j)``, with the first unit entered through
``log_entry`` and the last one left through the exit column of ``log_transitions``.

Unit ``i`` occupies the frames ``[start_i, end_i)``: it is entered at ``start_i`` through one of its first
``entry_width`` states and left after frame ``end_i - 1`` through its exit state, so the next unit's first
frame is ``end_i`` (every unit emits at least one frame; there are no tee models).

:func:`unit_loop_viterbi` returns the exact maximum over all unit sequences and state paths (unless a beam
is given). Because the bigram's history is the current unit, which the HMM state determines, the
``(max, +)`` recursion over the ``N`` emitting states plus one token per unit exit is exact:
``O(T (N K + U^2))`` time per sequence (see :mod:`torchlip.functional._decode_kernel` for the recursion).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor

from torchlip.functional import _decode_kernel
from torchlip.functional._hmm_inputs import _check_finite_or_neg_inf, check_lengths

__all__ = ["Decoded", "unit_loop_viterbi"]

_NEG_INF = float("-inf")


class Decoded(NamedTuple):
    """Result of :func:`unit_loop_viterbi` for a batch of ``B`` sequences padded to ``T`` frames.

    * ``units``: ``B`` lists of unit ids, in order;
    * ``starts`` / ``ends``: ``B`` lists of frame indices, unit ``i`` occupying frames ``[starts[i], ends[i])``
      (``starts[0] = 0``, ``ends[i] = starts[i + 1]``, ``ends[-1] = L``);
    * ``scores (B,)`` float64: the best total score (acoustic + transitions + scaled LM + penalties);
    * ``state_paths (B, T)`` long: the global emitting state of every frame, ``-1`` on padding.

    A sequence with no complete path (e.g. fewer frames than any unit sequence needs) has score ``-inf``,
    empty lists and a state path of ``-1``.
    """

    units: list
    starts: list
    ends: list
    scores: Tensor
    state_paths: Tensor


def _float_tensor(name: str, x, shape: tuple) -> Tensor:
    if not isinstance(x, Tensor):
        x = torch.as_tensor(x)
    if not x.dtype.is_floating_point:
        raise ValueError(f"{name}: expected a floating dtype, got {x.dtype}")
    if tuple(x.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(x.shape)}")
    x = x.detach().cpu().to(torch.float64)
    _check_finite_or_neg_inf(name, x)
    return x


def _int_vector(name: str, x) -> Tensor:
    x = torch.as_tensor(x)
    if x.dtype.is_floating_point or x.dtype == torch.bool or x.is_complex() or x.dim() != 1 or x.numel() == 0:
        raise ValueError(f"{name}: expected a non-empty 1-D integer tensor, got {tuple(x.shape)} {x.dtype}")
    return x.detach().cpu().long()


def unit_loop_viterbi(
    log_emissions: Tensor,
    log_transitions: Tensor,
    log_entry: Tensor,
    unit_offset: Tensor,
    unit_num_states: Tensor,
    log_bigram: Tensor,
    lengths: Union[None, Tensor, Sequence[int]] = None,
    *,
    lm_scale: float = 1.0,
    insertion_penalty: float = 0.0,
    entry_width: int = 1,
    beam: Optional[float] = None,
) -> Decoded:
    """Best unit sequence and state path through a loop of unit HMMs with a bigram (HVite-style decoding).

    Args:
        log_emissions: ``(B, T, N)`` ``log b_g(o_t)`` of every emitting state ``g`` of the unit set
            (``N = sum_u E_u``); float32 or float64 (read as is, accumulated in float64); ``-inf`` allowed.
            Padding frames (``t >= lengths[b]``) are never read.
        log_transitions: ``(N, K)`` banded, ``[g, k] = log a(i -> i + k)`` for the state ``g`` at position ``i``
            of its unit; ``i + k == E_u`` is the exit state, entries with ``i + k > E_u`` are ignored.
        log_entry: ``(N,)`` ``log a(entry -> i)`` of each state's unit; used for positions ``i < entry_width``.
        unit_offset: ``(U,)`` first global state of each unit (``cumsum(E) - E``).
        unit_num_states: ``(U,)`` emitting states ``E_u >= 1`` of each unit.
        log_bigram: ``(U + 1, U + 1)`` natural-log bigram, index ``U`` the sentence boundary:
            ``[U, v] = log P(v | <s>)``, ``[u, U] = log P(</s> | u)``, ``[u, v] = log P(v | u)``
            (``[U, U]`` is not used; ``-inf`` forbids a transition). See :func:`torchlip.lm.bigram_matrix`.
        lengths: ``(B,)`` frames per sequence, ``1 <= L <= T``; ``None``: all ``T``.
        lm_scale: ``s >= 0``, multiplies every LM log probability (HVite ``-s``).
        insertion_penalty: ``p``, added once per unit (HVite ``-p``; negative values penalise insertions).
        entry_width: how many first states of a unit its entry state may reach (as :class:`~torchlip.hmm.HMMSet`).
        beam: ``None`` (default): exact search. Otherwise, after every frame the states scoring more than
            ``beam`` below the frame's best are dropped (faster hypotheses die, the result may be suboptimal).

    Returns:
        :class:`Decoded` ``(units, starts, ends, scores (B,), state_paths (B, T))``; see its docstring. Ties
        between equally scoring predecessors go to the smallest jump ``k`` / the lowest unit id, and a
        within-unit predecessor wins a tie against a unit entry.

    Cost: ``O(L (N K + U^2))`` time per sequence (the ``U^2`` term: for every next unit ``v``,
    ``max_u exit_u(t) + s log P(v | u)`` over the units whose exit token is alive), sequences of a batch in
    parallel threads. Memory per sequence being decoded: backpointers of ``L (N + 8 U)`` bytes (int8 per
    state and frame, two int32 per unit and frame: e.g. 39 MB for ``L = 60 000``, ``U = 50``, ``N = 250``),
    plus the outputs. Contiguous float32/float64 CPU emissions are read in place (a ragged batch makes one
    masked copy for validation).
    """
    if not isinstance(log_emissions, Tensor):
        raise ValueError("log_emissions: expected a tensor of shape (B, T, N)")
    if log_emissions.dim() != 3 or not log_emissions.dtype.is_floating_point:
        raise ValueError(
            f"log_emissions: expected a floating tensor of shape (B, T, N), got {tuple(log_emissions.shape)} "
            f"{log_emissions.dtype}"
        )
    B, T, N = log_emissions.shape
    if B == 0 or T == 0 or N == 0:
        raise ValueError(f"log_emissions: empty dimension in shape {tuple(log_emissions.shape)}")
    device = log_emissions.device
    lengths = check_lengths(lengths, B, T).cpu()

    E = _int_vector("unit_num_states", unit_num_states)
    U = E.numel()
    if int(E.min()) < 1:
        raise ValueError(f"unit_num_states: every unit needs >= 1 emitting state, got {E.tolist()}")
    if int(E.sum()) != N:
        raise ValueError(f"unit_num_states: sum {int(E.sum())} does not match the {N} states of log_emissions")
    offsets = _int_vector("unit_offset", unit_offset)
    if offsets.shape != (U,) or not torch.equal(offsets, torch.cumsum(E, 0) - E):
        raise ValueError(f"unit_offset: expected cumsum(unit_num_states) - unit_num_states, got {offsets.tolist()}")
    if not isinstance(entry_width, (int, np.integer)) or isinstance(entry_width, bool) or entry_width < 1:
        raise ValueError(f"entry_width: expected an integer >= 1, got {entry_width!r}")

    A = torch.as_tensor(log_transitions)
    if A.dim() != 2 or A.shape[0] != N or not 1 <= A.shape[1] <= 127:
        raise ValueError(f"log_transitions: expected shape ({N}, K) with 1 <= K <= 127, got {tuple(A.shape)}")
    K = A.shape[1]
    A = _float_tensor("log_transitions", A, (N, K))
    entry = _float_tensor("log_entry", log_entry, (N,))
    lp = _float_tensor("log_bigram", log_bigram, (U + 1, U + 1))

    for name, value in (("lm_scale", lm_scale), ("insertion_penalty", insertion_penalty)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"{name}: expected a real number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name}: must be finite, got {value}")
    if lm_scale < 0:
        raise ValueError(f"lm_scale: must be >= 0, got {lm_scale}")
    if beam is None:
        beam_value = math.inf
    else:
        if isinstance(beam, bool) or not isinstance(beam, (int, float, np.integer, np.floating)) or not beam > 0:
            raise ValueError(f"beam: expected None or a positive number, got {beam!r}")
        beam_value = float(beam)

    # emissions: validated on the frames that are read; passed to the kernel without a copy when possible
    em = log_emissions.detach().cpu()
    if em.dtype not in (torch.float32, torch.float64):
        em = em.to(torch.float64)
    em = em.contiguous()
    if bool((lengths != T).any()):
        inside = torch.arange(T)[None, :] < lengths[:, None]
        _check_finite_or_neg_inf("log_emissions", torch.where(inside[..., None], em, em.new_zeros(())))
    else:
        _check_finite_or_neg_inf("log_emissions", em)

    unit = torch.repeat_interleave(torch.arange(U), E)
    pos = torch.arange(N) - offsets[unit]
    # LM scale: a forbidden transition stays forbidden (also for s = 0)
    slm = torch.where(lp == _NEG_INF, lp, lp * float(lm_scale))

    path = np.full((B, T), -1, np.int64)
    seg_unit = np.empty((B, T), np.int64)
    seg_start = np.empty((B, T), np.int64)
    scores = np.empty(B, np.float64)
    counts = np.empty(B, np.int64)
    _decode_kernel.unit_loop_decode(
        em.numpy(), lengths.numpy(), A.numpy(), entry.numpy(), unit.numpy(), pos.numpy(), offsets.numpy(),
        E.numpy(), slm.numpy(), float(insertion_penalty), int(entry_width), beam_value,
        path, seg_unit, seg_start, scores, counts,
        # threads pay off from roughly 2^18 state/unit updates (a fraction of a millisecond)
        work=int(lengths.sum()) * (N * K + U * U) // 64, groups=B,
    )
    units, starts, ends = [], [], []
    for b in range(B):
        n = int(counts[b])
        units.append(seg_unit[b, :n].tolist())
        s = seg_start[b, :n].tolist()
        starts.append(s)
        ends.append(s[1:] + [int(lengths[b])] if n else [])
    return Decoded(units, starts, ends, torch.from_numpy(scores).to(device), torch.from_numpy(path).to(device))
