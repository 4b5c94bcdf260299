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

Modules: the input checks in :mod:`~torchlip.functional._hmm_inputs`, the tensor recursion in
:mod:`~torchlip.functional._hmm_recursion`, the compiled engine in :mod:`~torchlip.functional._hmm_compiled`
and the emission densities in :mod:`~torchlip.functional.densities` (re-exported here).
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence, Union

import torch
from torch import Tensor

from torchlip.functional._hmm_compiled import (_compiled_forward_backward, _compiled_viterbi, _engine, _kernel_fits,
                                               _kernel_inputs, _needs_grad)
from torchlip.functional._hmm_inputs import _Chain, _prepare, check_lengths
from torchlip.functional._hmm_recursion import (_apply_log_partition, _backward_pass, _flush_subnormals,
                                                _forward_pass, _forward_weights, _last, _scan)
from torchlip.functional.densities import diag_gmm_log_likelihood, msd_log_likelihood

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
        return Viterbi(*_compiled_viterbi(log_emissions, log_transitions, log_initial, lengths, log_final, banded))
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
