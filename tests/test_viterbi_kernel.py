"""The compiled Viterbi lane kernel (``_hmm_kernel._viterbi_group``) and its wrapper, against enumeration of
every path and the tensor recursion: every branch of the step (no, one, two and many predecessors), groups of
lanes at any offset, exact ties, and the model arrays remembered between calls."""

import itertools
import math

import pytest
import torch

from torchlip.functional import _hmm_compiled as HC
from torchlip.functional.hmm import viterbi

NEG = float("-inf")


def brute_force(em, A, init, final, L, banded):
    """``max_q log p(O, q)`` and the path the recursions return: among the best paths, the one with the lowest
    last state, then the lowest state before it, and so on (the backtrace's choice when every tie is exact)."""
    S = em.shape[-1]
    if banded:
        W, A = A, torch.full((S, S), NEG, dtype=A.dtype)
        for i in range(S):
            for k in range(W.shape[-1]):
                if i + k < S:
                    A[i, i + k] = W[i, k]
    best, arg = NEG, None
    for q in itertools.product(range(S), repeat=L):
        s = float(init[q[0]]) + float(em[0, q[0]])
        for t in range(1, L):
            s += float(A[q[t - 1], q[t]]) + float(em[t, q[t]])
        s += float(final[q[-1]])
        if s > best or (s == best and s > NEG and q[::-1] < arg[::-1]):
            best, arg = s, q
    return best, arg


def integer_problem(kind, B, T, S, seed, dtype, shared):
    """Log weights that are small integers (every sum is exact, so ties are exact in float32 and float64),
    with ``-inf`` holes in the emissions (sequence 1: no path), ragged lengths and ``-inf`` entry / exit weights.

    ``kind``: ``"chain"`` (self-loop + next: one or two predecessors per state), ``"skip"`` (+ a skip: three),
    ``"ergodic"`` (dense, every state a predecessor, one column without any: a state no lane can enter);
    ``"chain"`` and ``"skip"`` come banded ``(S, K)``, ``"ergodic"`` dense ``(S, S)``."""
    g = torch.Generator().manual_seed(seed)
    lead = () if shared else (B,)
    if kind == "ergodic":
        A = -torch.randint(0, 3, (*lead, S, S), generator=g).double()
        A[..., :, 1] = NEG  # state 1: no predecessor
        A = torch.where(torch.rand(A.shape, generator=g) < 0.15, torch.full_like(A, NEG), A)
    else:
        A = -torch.randint(0, 3, (*lead, S, 3 if kind == "skip" else 2), generator=g).double()
    em = -torch.randint(0, 3, (B, T, S), generator=g).double()
    em = torch.where(torch.rand(B, T, S, generator=g) < 0.08, torch.full_like(em, NEG), em)
    em[1, 0] = NEG  # a frame no state emits: no path
    init = -torch.randint(0, 2, (S,), generator=g).double()
    init[S - 1] = NEG
    final = -torch.randint(0, 2, (B, S), generator=g).double()
    final[:, 0] = NEG
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    lengths[0] = T
    return [x.to(dtype) for x in (em, A, init, final)] + [lengths]


@pytest.mark.parametrize("kind", ["chain", "skip", "ergodic"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("lanes", [64, 3])
@pytest.mark.slow
def test_lanes_match_enumeration_with_exact_ties(kind, dtype, shared, lanes, monkeypatch):
    """Scores and paths, ties included, equal to enumeration of every path; groups of 3 lanes put groups at
    offsets 3, 6, ... and a last partial group."""
    monkeypatch.setattr(HC, "_VITERBI_LANES", lanes)
    banded = kind != "ergodic"
    B, T, S = 11, 5, 4
    em, A, init, final, lengths = integer_problem(kind, B, T, S, 7 + lanes, dtype, shared)
    v = viterbi(em, A, init, lengths, log_final=final, banded=banded)
    assert v.best_log_likelihood.dtype == dtype and v.paths.dtype == torch.long
    for b in range(B):
        L = int(lengths[b])
        best, path = brute_force(em[b].double(), (A if shared else A[b]).double(), init.double(),
                                 final[b].double(), L, banded)
        assert float(v.best_log_likelihood[b]) == best
        assert bool((v.paths[b, L:] == -1).all())
        assert v.paths[b, :L].tolist() == (list(path) if best > NEG else [-1] * L)
    assert v.best_log_likelihood[1] == NEG
    ref = viterbi(em, A, init, lengths, log_final=final, banded=banded, engine="tensor")
    assert torch.equal(v.paths, ref.paths)
    assert torch.equal(v.best_log_likelihood, ref.best_log_likelihood)


@pytest.mark.parametrize("banded", [False, True])
@pytest.mark.slow
def test_left_to_right_many_lanes_match_the_tensor_recursion(banded):
    """The benchmark's model (5 states, self-loop + next, dense or banded) on more than one group of lanes,
    ragged, real-valued: the branch-free one- and two-predecessor steps against the tensor recursion."""
    g = torch.Generator().manual_seed(11)
    B, T, S = 150, 60, 5
    P = torch.zeros(S, S, dtype=torch.float64)
    for i in range(S):
        P[i, i] = 0.9 if i < S - 1 else 1.0
        if i < S - 1:
            P[i, i + 1] = 0.1
    A = P.log()
    if banded:
        A = torch.stack([torch.diagonal(A), torch.cat([torch.diagonal(A, 1), A.new_full((1,), NEG)])], 1)
    em = -50 + 3 * torch.randn(B, T, S, generator=g, dtype=torch.float64)
    em[5, 7] = NEG  # no path
    init = torch.tensor([0.0] + [NEG] * (S - 1), dtype=torch.float64)
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    for dtype in (torch.float64, torch.float32):
        a = viterbi(em.to(dtype), A.to(dtype), init.to(dtype), lengths, banded=banded)
        b = viterbi(em.to(dtype), A.to(dtype), init.to(dtype), lengths, banded=banded, engine="tensor")
        assert torch.equal(a.paths, b.paths)
        ok = torch.isfinite(b.best_log_likelihood)
        assert torch.equal(ok, torch.isfinite(a.best_log_likelihood)) and not bool(ok[5])
        tol = 1e-4 if dtype == torch.float32 else 1e-10
        torch.testing.assert_close(a.best_log_likelihood[ok], b.best_log_likelihood[ok], rtol=tol, atol=tol)


def test_low_precision_scores_are_the_float64_scores_rounded():
    """The kernel works in float64 whatever the dtype: a float32 (or float16) decode is the float64 decode of
    the same values, its scores rounded once."""
    g = torch.Generator().manual_seed(2)
    B, T, S = 9, 30, 6
    em = torch.randn(B, T, S, generator=g)
    A = torch.log_softmax(torch.randn(S, 3, generator=g), -1)
    init = torch.log_softmax(torch.randn(S, generator=g), -1)
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    for dtype in (torch.float32, torch.float16):
        x = [t.to(dtype) for t in (em, A, init)]
        low = viterbi(*x, lengths, banded=True)
        wide = viterbi(*(t.double() for t in x), lengths, banded=True)
        assert low.best_log_likelihood.dtype == dtype
        assert torch.equal(low.paths, wide.paths)
        assert torch.equal(low.best_log_likelihood, wide.best_log_likelihood.to(dtype))


@pytest.mark.slow
def test_remembered_model_follows_the_values():
    """The model arrays are remembered by value: equal values in new tensors decode alike, changed values (in
    place too) are seen, non-contiguous views and per-sequence entry weights are keyed by their values, and
    bad values raise on every call."""
    g = torch.Generator().manual_seed(4)
    B, T, S = 6, 20, 5
    em = torch.randn(B, T, S, generator=g, dtype=torch.float64)
    A = torch.log_softmax(torch.randn(S, S, generator=g, dtype=torch.float64), -1)
    init = torch.log_softmax(torch.randn(S, generator=g, dtype=torch.float64), -1)

    def check(A, init, final=None):
        a = viterbi(em, A, init, log_final=final)
        b = viterbi(em, A, init, log_final=final, engine="tensor")
        assert torch.equal(a.paths, b.paths)
        torch.testing.assert_close(a.best_log_likelihood, b.best_log_likelihood, rtol=1e-12, atol=1e-12)
        return a

    first = check(A, init)
    again = check(A.clone(), init.clone())
    assert torch.equal(first.paths, again.paths) and torch.equal(first.best_log_likelihood, again.best_log_likelihood)
    A[:, 2] = NEG  # in place: another model
    changed = check(A, init)
    assert not bool((changed.paths == 2).any())
    check(A.t().contiguous().t(), init)  # a transposed view of the same values
    check(A, init.expand(B, S).clone() + torch.arange(B, dtype=torch.float64)[:, None] * 0.1)
    check(A, init, torch.zeros(S, dtype=torch.float64))
    saved = init.clone()
    init[1] -= 3.0  # in place, after its values were remembered ...
    check(A, init)
    check(A, saved)  # ... the remembered arrays hold the values they were made from
    bad = init.clone()
    bad[0] = math.nan
    for _ in range(2):
        with pytest.raises(ValueError, match="log_initial: contains NaN"):
            viterbi(em, A, bad)
    bad_final = torch.zeros(S, dtype=torch.float64)
    bad_final[1] = math.inf
    for _ in range(2):
        with pytest.raises(ValueError, match=r"log_final: contains \+inf"):
            viterbi(em, A, init, log_final=bad_final)
