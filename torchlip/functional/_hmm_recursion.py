"""The tensor recursion of :mod:`torchlip.functional.hmm`, written once over a semiring.

One left-to-right scan ``v_t(j) = e_t(j) + reduce_k(v_{t-1}(src(j, k)) + W(j, k))`` (:func:`_scan`) gives, with
``reduce = logsumexp``, the forward variables ``alpha_t(j) = log b_j(o_t) + logsumexp_i(alpha_{t-1}(i) + log a_ij)``
and, run on the time-reversed chain with transposed transitions, the backward variables ``beta``; with
``reduce = max`` it gives Viterbi. The posteriors are ``gamma_t(j) = softmax_j(alpha_t(j) + beta_t(j))`` and
``sum_t xi_t(i, j) = sum_t exp(alpha_t(i) + log a_ij + log b_j(o_{t+1}) + beta_{t+1}(j) - log Z_t)``;
:class:`_LogPartition` is ``log p(O)`` with the beta recursion as its backward pass
(``d log p(O) / d log b = gamma``). The running variables are renormalised every ``_RENORM`` frames, and
subnormal floats are flushed while a scan runs.
"""

from __future__ import annotations

import contextlib
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from torchlip.functional._hmm_inputs import _NEG_INF, _Chain

# Elements per chunk when summing transition posteriors over time.
_CHUNK_ELEMENTS = 1 << 23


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
