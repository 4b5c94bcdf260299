"""Forward-backward and Viterbi against brute-force enumeration of all state paths; layouts, padding, bad input."""

import itertools

import pytest
import torch

from torchlip.functional.hmm import forward_backward, log_partition, viterbi

from hmm_problems import long_chain

NEG = float("-inf")


def random_problem(B, T, S, seed, dtype=torch.float64, sparse=False):
    g = torch.Generator().manual_seed(seed)
    em = torch.randn(B, T, S, generator=g, dtype=dtype) * 2
    A = torch.log_softmax(torch.randn(B, S, S, generator=g, dtype=dtype), -1)
    init = torch.log_softmax(torch.randn(B, S, generator=g, dtype=dtype), -1)
    final = torch.log_softmax(torch.randn(B, S, generator=g, dtype=dtype), -1)
    if sparse:
        A = torch.where(torch.rand(B, S, S, generator=g) < 0.3, torch.full_like(A, NEG), A)
        em = torch.where(torch.rand(B, T, S, generator=g) < 0.2, torch.full_like(em, NEG), em)
    return em, A, init, final


def brute_force(em, A, init, final, L):
    """All S^L paths of one sequence: (log Z, gamma (L, S), xi (S, S), best score, best path)."""
    S = em.shape[-1]
    paths = torch.tensor(list(itertools.product(range(S), repeat=L)), dtype=torch.long)  # (P, L)
    score = init[paths[:, 0]] + final[paths[:, -1]] + em[torch.arange(L), paths].sum(-1)
    if L > 1:
        score = score + A[paths[:, :-1], paths[:, 1:]].sum(-1)
    log_z = torch.logsumexp(score, 0)
    w = torch.exp(score - log_z) if torch.isfinite(log_z) else torch.zeros_like(score)
    gamma = torch.zeros(L, S, dtype=em.dtype)
    xi = torch.zeros(S, S, dtype=em.dtype)
    for t in range(L):
        gamma[t].index_add_(0, paths[:, t], w)
    for t in range(L - 1):
        xi.view(-1).index_add_(0, paths[:, t] * S + paths[:, t + 1], w)
    best = int(score.argmax())
    return log_z, gamma, xi, score[best], paths[best]


def dense_to_band(A, K):
    """(B, S, S) -> (B, S, K) with [i, k] = A[i, i + k]."""
    B, S, _ = A.shape
    out = torch.full((B, S, K), NEG, dtype=A.dtype)
    for k in range(K):
        out[:, : S - k, k] = torch.diagonal(A, offset=k, dim1=1, dim2=2)
    return out


def band_to_dense(W):
    B, S, K = W.shape
    A = torch.full((B, S, S), NEG, dtype=W.dtype)
    for k in range(K):
        idx = torch.arange(S - k)
        A[:, idx, idx + k] = W[:, : S - k, k]
    return A


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("method", ["backward", "autograd"])
def test_brute_force_dense(seed, method):
    B, T = 3, 6
    S = 2 + seed % 3
    em, A, init, final = random_problem(B, T, S, seed, sparse=seed % 2 == 1)
    lengths = torch.tensor([T, T - 2, 1 + seed % 4])
    fb = forward_backward(em, A, init, lengths, log_final=final, return_transitions=True, method=method)
    vt = viterbi(em, A, init, lengths, log_final=final)
    for b in range(B):
        L = int(lengths[b])
        log_z, gamma, xi, best, path = brute_force(em[b], A[b], init[b], final[b], L)
        torch.testing.assert_close(fb.log_likelihood[b], log_z, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(fb.state_posteriors[b, :L], gamma, rtol=1e-9, atol=1e-10)
        assert torch.all(fb.state_posteriors[b, L:] == 0)
        torch.testing.assert_close(fb.transition_posteriors[b], xi, rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(vt.best_log_likelihood[b], best, rtol=1e-10, atol=1e-10)
        if torch.isfinite(best):
            # the returned path attains the best score (robust to ties)
            p = vt.paths[b, :L]
            score = init[b, p[0]] + final[b, p[-1]] + em[b, torch.arange(L), p].sum() + A[b, p[:-1], p[1:]].sum()
            torch.testing.assert_close(score, best, rtol=1e-10, atol=1e-10)
            assert torch.equal(p, path) or torch.isclose(score, best)
        assert torch.all(vt.paths[b, L:] == -1)


@pytest.mark.parametrize("seed", range(4))
def test_brute_force_banded_free_end(seed):
    B, T, S, K = 2, 5, 4, 3
    em, A, init, _ = random_problem(B, T, S, seed)
    W = torch.log_softmax(torch.randn(B, S, K, dtype=torch.float64), -1)
    Ad = band_to_dense(W)
    zero = torch.zeros(B, S, dtype=torch.float64)
    lengths = torch.tensor([T, 3])
    fb = forward_backward(em, W, init, lengths, banded=True, return_transitions=True)
    vt = viterbi(em, W, init, lengths, banded=True)
    for b in range(B):
        L = int(lengths[b])
        log_z, gamma, xi, best, _ = brute_force(em[b], Ad[b], init[b], zero[b], L)
        torch.testing.assert_close(fb.log_likelihood[b], log_z)
        torch.testing.assert_close(fb.state_posteriors[b, :L], gamma)
        torch.testing.assert_close(band_to_dense(fb.transition_posteriors)[b].nan_to_num(neginf=0.0), xi)
        torch.testing.assert_close(vt.best_log_likelihood[b], best)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("K", [2, 3])
def test_banded_equals_dense(dtype, K):
    g = torch.Generator().manual_seed(K)
    B, T, S = 4, 40, 9
    em = torch.randn(B, T, S, generator=g, dtype=dtype) * 3
    W = torch.log_softmax(torch.randn(B, S, K, generator=g, dtype=dtype), -1)
    init = torch.full((S,), NEG, dtype=dtype)
    init[0] = 0.0
    final = torch.full((B, S), NEG, dtype=dtype)
    final[:, -1] = -0.5
    lengths = torch.tensor([40, 33, 12, 27])
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    fb_b = forward_backward(em, W, init, lengths, log_final=final, banded=True, return_transitions=True)
    fb_d = forward_backward(em, band_to_dense(W), init, lengths, log_final=final, return_transitions=True)
    torch.testing.assert_close(fb_b.log_likelihood, fb_d.log_likelihood, **tol)
    torch.testing.assert_close(fb_b.state_posteriors, fb_d.state_posteriors, **tol)
    torch.testing.assert_close(dense_to_band(fb_d.transition_posteriors, K).nan_to_num(neginf=0.0),
                               fb_b.transition_posteriors, **tol)
    vb = viterbi(em, W, init, lengths, log_final=final, banded=True)
    vd = viterbi(em, band_to_dense(W), init, lengths, log_final=final)
    torch.testing.assert_close(vb.best_log_likelihood, vd.best_log_likelihood, **tol)
    assert torch.equal(vb.paths, vd.paths)
    assert fb_b.log_likelihood.dtype == dtype and fb_b.state_posteriors.dtype == dtype


@pytest.mark.parametrize("banded", [False, True])
def test_padding_invariance(banded):
    g = torch.Generator().manual_seed(1)
    B, T, S = 3, 20, 5
    em = torch.randn(B, T, S, generator=g, dtype=torch.float64)
    A = torch.log_softmax(torch.randn(S, 3 if banded else S, generator=g, dtype=torch.float64), -1)
    init = torch.log_softmax(torch.randn(S, generator=g, dtype=torch.float64), -1)
    lengths = torch.tensor([20, 7, 13])
    padded = em.clone()
    padded[1, 7:] = float("nan")  # never read
    padded[2, 13:] = 1e30
    fb = forward_backward(padded, A, init, lengths, banded=banded, return_transitions=True)
    vt = viterbi(padded, A, init, lengths, banded=banded)
    for b in range(B):
        L = int(lengths[b])
        one = forward_backward(em[b : b + 1, :L], A, init, banded=banded, return_transitions=True)
        torch.testing.assert_close(fb.log_likelihood[b], one.log_likelihood[0])
        torch.testing.assert_close(fb.state_posteriors[b, :L], one.state_posteriors[0])
        torch.testing.assert_close(fb.transition_posteriors[b], one.transition_posteriors[0])
        v1 = viterbi(em[b : b + 1, :L], A, init, banded=banded)
        assert torch.equal(vt.paths[b, :L], v1.paths[0])
        torch.testing.assert_close(vt.best_log_likelihood[b], v1.best_log_likelihood[0])


def test_posteriors_sum_to_one_and_match_gradient():
    g = torch.Generator().manual_seed(3)
    B, T, S = 2, 30, 6
    em = (torch.randn(B, T, S, generator=g) * 4).requires_grad_(True)
    A = torch.log_softmax(torch.randn(S, S, generator=g), -1)
    init = torch.log_softmax(torch.randn(S, generator=g), -1)
    lengths = torch.tensor([30, 18])
    fb = forward_backward(em, A, init, lengths)
    sums = fb.state_posteriors.sum(-1)
    torch.testing.assert_close(sums[0], torch.ones(T), rtol=0, atol=2e-6)
    torch.testing.assert_close(sums[1, :18], torch.ones(18), rtol=0, atol=2e-6)
    (grad,) = torch.autograd.grad(log_partition(em, A, init, lengths).sum(), em)
    torch.testing.assert_close(grad, fb.state_posteriors, rtol=1e-4, atol=1e-5)
    # the returned log-likelihood is differentiable
    (g2,) = torch.autograd.grad(fb.log_likelihood.sum(), em)
    torch.testing.assert_close(g2, grad)


def test_zero_probability_gives_minus_inf_not_nan():
    S, T = 3, 4
    em = torch.zeros(2, T, S, dtype=torch.float64)
    em[0, 2] = NEG  # no state can emit frame 2
    A = torch.log_softmax(torch.zeros(S, S, dtype=torch.float64), -1)
    init = torch.zeros(S, dtype=torch.float64) - 1.0986122886681098
    fb = forward_backward(em, A, init, return_transitions=True)
    assert fb.log_likelihood[0] == NEG and torch.isfinite(fb.log_likelihood[1])
    assert not torch.isnan(fb.state_posteriors).any() and torch.all(fb.state_posteriors[0] == 0)
    assert not torch.isnan(fb.transition_posteriors).any()
    fa = forward_backward(em, A, init, method="autograd", return_transitions=True)
    assert fa.log_likelihood[0] == NEG and not torch.isnan(fa.state_posteriors).any()
    vt = viterbi(em, A, init)
    assert vt.best_log_likelihood[0] == NEG and torch.all(vt.paths[0] == -1)
    # unreachable final state
    final = torch.full((S,), NEG, dtype=torch.float64)
    fb = forward_backward(em[1:], A, init, log_final=final)
    assert fb.log_likelihood[0] == NEG and not torch.isnan(fb.state_posteriors).any()


def test_bad_input():
    S = 3
    em = torch.zeros(2, 4, S)
    A = torch.zeros(S, S)
    init = torch.zeros(S)
    with pytest.raises(ValueError, match="log_emissions.*NaN"):
        bad = em.clone()
        bad[0, 1, 1] = float("nan")
        forward_backward(bad, A, init)
    with pytest.raises(ValueError, match="empty batch"):
        forward_backward(torch.zeros(0, 4, S), A, init)
    with pytest.raises(ValueError, match="zero-length"):
        forward_backward(torch.zeros(2, 0, S), A, init)
    with pytest.raises(ValueError, match="lengths.*zero-length"):
        forward_backward(em, A, init, torch.tensor([4, 0]))
    with pytest.raises(ValueError, match="lengths.*exceeds"):
        viterbi(em, A, init, torch.tensor([5, 1]))
    with pytest.raises(ValueError, match="lengths.*shape"):
        viterbi(em, A, init, torch.tensor([4]))
    with pytest.raises(ValueError, match="log_transitions.*shape"):
        forward_backward(em, torch.zeros(S, S + 1), init)
    with pytest.raises(ValueError, match="log_transitions.*banded"):
        forward_backward(em, torch.zeros(S + 1, 2), init, banded=True)
    with pytest.raises(ValueError, match="log_initial"):
        forward_backward(em, A, torch.zeros(S + 1))
    with pytest.raises(ValueError, match="log_transitions.*NaN"):
        forward_backward(em, torch.full((S, S), float("nan")), init)
    with pytest.raises(ValueError, match="log_emissions.*\\+inf"):
        forward_backward(torch.full((2, 4, S), float("inf")), A, init)
    with pytest.raises(ValueError, match="method"):
        forward_backward(em, A, init, method="magic")


@pytest.mark.slow
def test_float32_long_sequences_match_float64():
    em, W, init, final, lengths = long_chain(4, 1000, 120, [1000, 900, 700, 400])
    r64 = forward_backward(em, W, init, lengths, log_final=final, banded=True)
    r32 = forward_backward(em.float(), W.float(), init.float(), lengths, log_final=final.float(), banded=True)
    torch.testing.assert_close(r32.log_likelihood.double(), r64.log_likelihood, rtol=1e-6, atol=0)
    torch.testing.assert_close(r32.state_posteriors.double(), r64.state_posteriors, rtol=0, atol=1e-3)
    v64 = viterbi(em, W, init, lengths, log_final=final, banded=True)
    v32 = viterbi(em.float(), W.float(), init.float(), lengths, log_final=final.float(), banded=True)
    torch.testing.assert_close(v32.best_log_likelihood.double(), v64.best_log_likelihood, rtol=1e-6, atol=0)


def test_subnormal_mode_is_restored():
    probe = torch.tensor([1e-39], dtype=torch.float32)
    em, A, init, final = random_problem(2, 5, 3, 0)
    assert bool(probe * 1.0 != 0)
    forward_backward(em, A, init)
    viterbi(em, A, init)
    assert bool(probe * 1.0 != 0)  # the caller's (default) mode is back


@pytest.mark.parametrize("banded", [False, True])
def test_log_partition_gradients(banded):
    from torchlip.functional.hmm import _log_partition_tracked

    g = torch.Generator().manual_seed(4)
    B, T, S = 3, 7, 4
    em = torch.randn(B, T, S, generator=g, dtype=torch.float64, requires_grad=True)
    A = torch.log_softmax(torch.randn(S, 3 if banded else S, generator=g, dtype=torch.float64), -1).requires_grad_(True)
    init = torch.log_softmax(torch.randn(S, generator=g, dtype=torch.float64), -1).requires_grad_(True)
    final = torch.randn(B, S, generator=g, dtype=torch.float64, requires_grad=True)
    lengths = torch.tensor([7, 4, 1])
    args = (em, A, init, lengths)
    kw = dict(log_final=final, banded=banded)
    w = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    fast = torch.autograd.grad((log_partition(*args, **kw) * w).sum(), (em, A, init, final))
    ref = torch.autograd.grad((_log_partition_tracked(*args, final, banded) * w).sum(), (em, A, init, final))
    for a, b in zip(fast, ref):
        torch.testing.assert_close(a, b)
    # the log-likelihood returned by forward_backward carries the same gradient
    fb = forward_backward(*args, **kw)
    again = torch.autograd.grad((fb.log_likelihood * w).sum(), (em, A, init, final))
    for a, b in zip(again, ref):
        torch.testing.assert_close(a, b)
    assert torch.autograd.gradcheck(lambda e, a, i, f: log_partition(e, a, i, lengths, log_final=f, banded=banded),
                                    (em, A, init, final))


@pytest.mark.parametrize("banded", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_viterbi_compiled_equals_tensor_recursion(banded, dtype):
    from torchlip.functional import viterbi

    g = torch.Generator().manual_seed(7)
    B, T, S, K = 4, 40, 9, 3
    em = torch.randn(B, T, S, generator=g, dtype=dtype) * 3
    if banded:
        A = torch.log_softmax(torch.randn(B, S, K, generator=g, dtype=dtype), -1)
        A[:, -1, 1:] = float("-inf")
        A[:, -2, 2:] = float("-inf")
    else:
        A = torch.log_softmax(torch.randn(B, S, S, generator=g, dtype=dtype), -1)
    init = torch.full((S,), float("-inf"), dtype=dtype)
    init[:2] = -0.7
    final = torch.full((S,), float("-inf"), dtype=dtype)
    final[-1] = 0.0
    lengths = torch.tensor([40, 31, 1, 17])
    a = viterbi(em, A, init, lengths, log_final=final, banded=banded, engine="compiled")
    b = viterbi(em, A, init, lengths, log_final=final, banded=banded, engine="tensor")
    assert torch.equal(a.paths, b.paths)
    ok = torch.isfinite(b.best_log_likelihood)
    assert torch.equal(ok, torch.isfinite(a.best_log_likelihood))
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    assert torch.allclose(a.best_log_likelihood[ok], b.best_log_likelihood[ok], rtol=tol, atol=tol)
    assert a.paths.dtype == torch.long and bool((a.paths[2, 1:] == -1).all())
    with pytest.raises(ValueError, match="engine"):
        viterbi(em, A, init, lengths, log_final=final, banded=banded, engine="fast")
