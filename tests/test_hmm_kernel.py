"""The compiled CPU kernels (forward-backward, Viterbi) against the tensor recursion and hmmlearn."""

import math
import os

import numpy as np
import pytest
import torch

from torchlip.functional import _hmm_compiled as HC
from torchlip.functional import hmm as H
from torchlip.functional.hmm import forward_backward, log_partition, viterbi

from hmm_problems import long_chain

NEG = float("-inf")


def band_to_dense(W):
    B, S, K = W.shape
    A = torch.full((B, S, S), NEG, dtype=W.dtype)
    for k in range(K):
        idx = torch.arange(S - k)
        A[:, idx, idx + k] = W[:, : S - k, k]
    return A


def problem(B, T, S, seed, *, banded, K=3, dtype=torch.float64, holes=True, shared=False):
    """Random log emissions (with -inf holes), transitions (dense or banded, with -inf entries), entry and
    exit, ragged lengths."""
    g = torch.Generator().manual_seed(seed)
    em = torch.randn(B, T, S, generator=g, dtype=torch.float64) * 3
    lead = () if shared else (B,)
    if banded:
        A = torch.log_softmax(torch.randn(*lead, S, K, generator=g, dtype=torch.float64), -1)
    else:
        A = torch.log_softmax(torch.randn(*lead, S, S, generator=g, dtype=torch.float64), -1)
    if holes:
        em = torch.where(torch.rand(B, T, S, generator=g) < 0.1, torch.full_like(em, NEG), em)
        A = torch.where(torch.rand(A.shape, generator=g) < 0.25, torch.full_like(A, NEG), A)
    init = torch.log_softmax(torch.randn(S, generator=g, dtype=torch.float64), -1)
    init[S // 2 :] = NEG
    final = torch.randn(B, S, generator=g, dtype=torch.float64)
    final[:, : S // 3] = NEG
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    lengths[0] = T
    return [x.to(dtype) for x in (em, A, init, final)] + [lengths]


def assert_fb_close(a, b, tol):
    ok = torch.isfinite(b.log_likelihood)
    assert torch.equal(ok, torch.isfinite(a.log_likelihood))
    assert bool((a.log_likelihood[~ok] == NEG).all())
    torch.testing.assert_close(a.log_likelihood[ok], b.log_likelihood[ok], rtol=tol, atol=tol)
    torch.testing.assert_close(a.state_posteriors, b.state_posteriors, rtol=tol, atol=tol)
    if b.transition_posteriors is not None:
        torch.testing.assert_close(a.transition_posteriors, b.transition_posteriors, rtol=tol, atol=tol)


@pytest.mark.parametrize("banded", [False, True])
@pytest.mark.parametrize("B", [1, 9])
@pytest.mark.parametrize("seed", range(3))
def test_forward_backward_compiled_equals_tensor_float64(banded, B, seed):
    em, A, init, final, lengths = problem(B, 23, 7, seed, banded=banded)
    kw = dict(log_final=final, banded=banded, return_transitions=True)
    a = forward_backward(em, A, init, lengths, engine="compiled", **kw)
    b = forward_backward(em, A, init, lengths, engine="tensor", **kw)
    assert_fb_close(a, b, 1e-10)
    assert a.state_posteriors.dtype == torch.float64 and a.transition_posteriors.shape == b.transition_posteriors.shape
    # padding frames and impossible sequences: exact zeros, never NaN
    for s in range(B):
        assert bool((a.state_posteriors[s, int(lengths[s]) :] == 0).all())
    assert not torch.isnan(a.state_posteriors).any() and not torch.isnan(a.transition_posteriors).any()
    # the default engine on CPU tensors is the compiled one
    c = forward_backward(em, A, init, lengths, **kw)
    assert torch.equal(c.state_posteriors, a.state_posteriors)
    torch.testing.assert_close(log_partition(em, A, init, lengths, log_final=final, banded=banded),
                               b.log_likelihood, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("banded", [False, True])
def test_forward_backward_compiled_float32(banded):
    em, A, init, final, lengths = problem(6, 40, 6, 11, banded=banded)
    kw = dict(log_final=final, banded=banded, return_transitions=True)
    ref = forward_backward(em, A, init, lengths, engine="tensor", **kw)
    f32 = [x.float() for x in (em, A, init, final)]
    a = forward_backward(f32[0], f32[1], f32[2], lengths, log_final=f32[3], banded=banded,
                         return_transitions=True, engine="compiled")
    t = forward_backward(f32[0], f32[1], f32[2], lengths, log_final=f32[3], banded=banded,
                         return_transitions=True, engine="tensor")
    assert a.log_likelihood.dtype == a.state_posteriors.dtype == a.transition_posteriors.dtype == torch.float32
    # float64 arithmetic inside: as close to the float64 reference as float32 inputs allow
    a64 = type(a)(*(x.double() for x in a))
    assert_fb_close(a64, ref, 1e-5)
    assert_fb_close(type(t)(*(x.double() for x in t)), a64, 1e-4)


def test_float32_long_sequences():
    B = 3
    em, W, init, final, lengths = long_chain(B, 1500, 60, [1500, 1100, 600])
    r64 = forward_backward(em, W, init, lengths, log_final=final, banded=True, engine="tensor")
    r32 = forward_backward(em.float(), W.float(), init.float(), lengths, log_final=final.float(), banded=True)
    torch.testing.assert_close(r32.log_likelihood.double(), r64.log_likelihood, rtol=1e-7, atol=0)
    torch.testing.assert_close(r32.state_posteriors.double(), r64.state_posteriors, rtol=0, atol=1e-5)
    sums = r32.state_posteriors.double().sum(-1)
    for b in range(B):
        L = int(lengths[b])
        torch.testing.assert_close(sums[b, :L], torch.ones(L, dtype=torch.float64), rtol=0, atol=1e-6)


@pytest.mark.parametrize("banded", [False, True])
@pytest.mark.parametrize("shared", [False, True])
def test_gradients_compiled_equal_tensor(banded, shared):
    em, A, init, final, lengths = problem(4, 12, 5, 3, banded=banded, shared=shared)
    w = torch.tensor([1.0, -2.0, 0.5, 3.0], dtype=torch.float64)
    grads = {}
    for engine in ("compiled", "tensor"):
        leaves = [x.clone().requires_grad_(True) for x in (em, A, init, final)]
        ll = log_partition(leaves[0], leaves[1], leaves[2], lengths, log_final=leaves[3], banded=banded, engine=engine)
        ok = torch.isfinite(ll)
        grads[engine] = torch.autograd.grad((torch.where(ok, ll, ll.new_zeros(())) * w).sum(), leaves)
        # forward_backward's log-likelihood carries the same gradient
        fb = forward_backward(*leaves[:3], lengths, log_final=leaves[3], banded=banded, engine=engine)
        again = torch.autograd.grad((torch.where(ok, fb.log_likelihood, ll.new_zeros(())) * w).sum(), leaves)
        for x, y in zip(again, grads[engine]):
            torch.testing.assert_close(x, y)
    for x, y in zip(grads["compiled"], grads["tensor"]):
        assert x.shape == y.shape
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-12)
        assert not torch.isnan(x).any()


def test_gradcheck_compiled():
    em, A, init, final, lengths = problem(3, 6, 4, 5, banded=True, holes=False)
    lengths = torch.tensor([6, 3, 1])
    leaves = [x.clone().requires_grad_(True) for x in (em, A, init, final)]
    assert torch.autograd.gradcheck(
        lambda e, a, i, f: log_partition(e, a, i, lengths, log_final=f, banded=True, engine="compiled"), leaves
    )


def test_gradient_through_the_float32_conversion():
    em, A, init, final, lengths = problem(2, 9, 4, 8, banded=True)
    e32 = em.float().requires_grad_(True)
    A64 = A.clone().requires_grad_(True)  # float64 transitions, converted to the emissions' dtype inside
    ll = log_partition(e32, A64, init.float(), lengths, log_final=final.float(), banded=True)
    ok = torch.isfinite(ll)
    ge, ga = torch.autograd.grad(ll[ok].sum(), (e32, A64))
    assert ge.dtype == torch.float32 and ga.dtype == torch.float64
    ref = forward_backward(em, A, init, lengths, log_final=final, banded=True, return_transitions=True,
                           engine="tensor")
    torch.testing.assert_close(ge.double(), ref.state_posteriors * ok[:, None, None], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ga, ref.transition_posteriors * ok[:, None, None], rtol=1e-5, atol=1e-6)


def test_impossible_paths():
    S, T = 3, 5
    em = torch.zeros(3, T, S, dtype=torch.float64)
    em[0, 2] = NEG  # no state can emit frame 2
    A = torch.log(torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64))
    init = torch.log(torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    final = torch.log(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    lengths = torch.tensor([5, 2, 1])  # 2 and 1 frames cannot reach the last state from the first
    lengths[1] = 3
    leaf = em.clone().requires_grad_(True)
    fb = forward_backward(leaf, A, init, lengths, log_final=final, return_transitions=True)
    ref = forward_backward(em, A, init, lengths, log_final=final, return_transitions=True, engine="tensor")
    assert fb.log_likelihood[0] == NEG and fb.log_likelihood[2] == NEG and torch.isfinite(fb.log_likelihood[1])
    assert_fb_close(fb, ref, 1e-12)
    assert bool((fb.state_posteriors[[0, 2]] == 0).all()) and bool((fb.transition_posteriors[[0, 2]] == 0).all())
    (g,) = torch.autograd.grad(torch.where(torch.isfinite(fb.log_likelihood), fb.log_likelihood, 0.0).sum(), leaf)
    assert not torch.isnan(g).any() and bool((g[[0, 2]] == 0).all())
    # the only path of sequence 1: states 0, 1, 2
    torch.testing.assert_close(fb.state_posteriors[1, :3], torch.eye(3, dtype=torch.float64))
    v = viterbi(em, A, init, lengths, log_final=final)
    assert v.best_log_likelihood[0] == NEG and bool((v.paths[0] == -1).all()) and bool((v.paths[2] == -1).all())
    assert v.paths[1].tolist() == [0, 1, 2, -1, -1]


def test_dense_left_to_right_uses_the_band():
    """A dense (S, S) left-to-right matrix gives the banded results (the kernel finds the band itself)."""
    g = torch.Generator().manual_seed(2)
    B, T, S, K = 5, 50, 8, 3
    em = torch.randn(B, T, S, generator=g, dtype=torch.float64) * 3
    W = torch.log_softmax(torch.randn(S, K, generator=g, dtype=torch.float64), -1)
    W[-1, 1:] = NEG
    W[-2, 2:] = NEG
    init = torch.full((S,), NEG, dtype=torch.float64)
    init[0] = 0.0
    lengths = torch.tensor([50, 40, 30, 20, 9])
    from torchlip.functional import _hmm_kernel

    Ad = band_to_dense(W[None])[0]
    ilo, inn, wf, status = _hmm_kernel.transition_structure(Ad[None].numpy(), False)
    assert status == 0 and wf.shape[-1] == K and inn[0].tolist() == [1, 2] + [3] * (S - 2)
    d = forward_backward(em, Ad, init, lengths, return_transitions=True)
    b = forward_backward(em, W, init, lengths, banded=True, return_transitions=True)
    torch.testing.assert_close(d.log_likelihood, b.log_likelihood, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(d.state_posteriors, b.state_posteriors, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(d.transition_posteriors, band_to_dense(b.transition_posteriors).nan_to_num(neginf=0.0))
    vd, vb = viterbi(em, Ad, init, lengths), viterbi(em, W, init, lengths, banded=True)
    assert torch.equal(vd.paths, vb.paths)


@pytest.mark.parametrize("banded", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("B", [1, 70])
def test_viterbi_compiled_equals_tensor(banded, dtype, B):
    """Many sequences (more than one group of lanes), ragged, per-sequence transitions with -inf entries."""
    em, A, init, final, lengths = problem(B, 30, 6, 21 + B, banded=banded, dtype=dtype)
    a = viterbi(em, A, init, lengths, log_final=final, banded=banded, engine="compiled")
    b = viterbi(em, A, init, lengths, log_final=final, banded=banded, engine="tensor")
    ok = torch.isfinite(b.best_log_likelihood)
    assert torch.equal(ok, torch.isfinite(a.best_log_likelihood))
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(a.best_log_likelihood[ok], b.best_log_likelihood[ok], rtol=tol, atol=tol)
    assert a.best_log_likelihood.dtype == dtype and a.paths.dtype == torch.long
    assert torch.equal(a.paths[ok], b.paths[ok])
    assert bool((a.paths[~ok] == -1).all())


@pytest.mark.slow
def test_viterbi_wide_dense():
    """More than 127 predecessors per state: the one-sequence-at-a-time kernel (int32 backpointers)."""
    g = torch.Generator().manual_seed(9)
    B, T, S = 3, 12, 140
    em = torch.randn(B, T, S, generator=g, dtype=torch.float64)
    A = torch.log_softmax(torch.randn(S, S, generator=g, dtype=torch.float64), -1)
    init = torch.log_softmax(torch.randn(S, generator=g, dtype=torch.float64), -1)
    lengths = torch.tensor([12, 7, 1])
    a = viterbi(em, A, init, lengths)
    b = viterbi(em, A, init, lengths, engine="tensor")
    assert torch.equal(a.paths, b.paths)
    torch.testing.assert_close(a.best_log_likelihood, b.best_log_likelihood, rtol=1e-12, atol=1e-12)
    f = forward_backward(em, A, init, lengths, return_transitions=True)
    r = forward_backward(em, A, init, lengths, return_transitions=True, engine="tensor")
    assert_fb_close(f, r, 1e-10)


@pytest.mark.slow
def test_threads_give_the_same_results(monkeypatch):
    em, A, init, final, lengths = problem(13, 25, 6, 4, banded=True)
    kw = dict(log_final=final, banded=True)
    serial_fb = forward_backward(em, A, init, lengths, return_transitions=True, **kw)
    serial_v = viterbi(em, A, init, lengths, **kw)
    monkeypatch.setattr(HC, "_PARALLEL_WORK", {"forward_backward": 0, "viterbi": 0})
    monkeypatch.setattr(HC, "_VITERBI_LANES", 4)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    assert HC._kernel_threads("forward_backward", 13, 1) == 2
    par_fb = forward_backward(em, A, init, lengths, return_transitions=True, **kw)
    par_v = viterbi(em, A, init, lengths, **kw)
    for x, y in zip(par_fb, serial_fb):
        assert torch.equal(x, y)
    assert torch.equal(par_v.paths, serial_v.paths)
    assert torch.equal(par_v.best_log_likelihood, serial_v.best_log_likelihood)


def test_bad_values_are_reported_padding_is_not_read():
    em, A, init, final, lengths = problem(3, 10, 4, 6, banded=True, holes=False)
    lengths = torch.tensor([10, 4, 7])
    padded = em.clone()
    padded[1, 4:] = float("nan")
    padded[2, 7:] = float("inf")
    A = A.clone()
    A[:, -1, 1:] = float("nan")  # entries leaving the chain are not read either
    a = forward_backward(padded, A, init, lengths, log_final=final, banded=True, return_transitions=True)
    b = forward_backward(em, A, init, lengths, log_final=final, banded=True, return_transitions=True,
                         engine="tensor")
    assert_fb_close(a, b, 1e-10)
    v = viterbi(padded, A, init, lengths, log_final=final, banded=True)
    assert torch.equal(v.paths, viterbi(em, A, init, lengths, log_final=final, banded=True, engine="tensor").paths)
    for value, what in ((float("nan"), "NaN"), (float("inf"), "\\+inf")):
        bad = em.clone()
        bad[1, 3, 2] = value
        with pytest.raises(ValueError, match=f"log_emissions.*{what}"):
            forward_backward(bad, A, init, lengths, log_final=final, banded=True)
        with pytest.raises(ValueError, match=f"log_emissions.*{what}"):
            viterbi(bad, A, init, lengths, log_final=final, banded=True)
        with pytest.raises(ValueError, match=f"log_emissions.*{what}"):
            log_partition(bad, A, init, lengths, log_final=final, banded=True)
    inside = A.clone()
    inside[0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="log_transitions.*NaN"):
        forward_backward(em, inside, init, lengths, log_final=final, banded=True)
    inside[0, 1, 1] = float("inf")
    with pytest.raises(ValueError, match="log_transitions.*\\+inf"):
        viterbi(em, inside, init, lengths, log_final=final, banded=True)
    with pytest.raises(ValueError, match="log_final.*NaN"):
        forward_backward(em, A, init, lengths, log_final=torch.full((4,), float("nan")), banded=True)
    with pytest.raises(ValueError, match="engine"):
        forward_backward(em, A, init, engine="fast")
    with pytest.raises(ValueError, match="engine"):
        log_partition(em, A, init, engine="fast")


def test_threading_layer():
    import numba

    if not os.environ.get("NUMBA_THREADING_LAYER"):
        assert numba.config.THREADING_LAYER == "workqueue"


def test_transition_posteriors_match_hmmlearn():
    hmmc = pytest.importorskip("hmmlearn._hmmc")
    rng = np.random.default_rng(5)
    S, T = 5, 60
    trans = np.triu(rng.dirichlet(np.ones(S), size=S)) * (np.arange(S)[None, :] <= np.arange(S)[:, None] + 2)
    trans /= trans.sum(1, keepdims=True)
    start = rng.dirichlet(np.ones(S))
    frames = rng.normal(size=(T, S)) * 3
    _, fwd = hmmc.forward_log(start, trans, frames)
    bwd = hmmc.backward_log(start, trans, frames)
    xi_ref = np.exp(hmmc.compute_log_xi_sum(fwd, trans, bwd, frames))
    with np.errstate(divide="ignore"):
        logA = torch.from_numpy(np.log(trans))
    fb = forward_backward(torch.from_numpy(frames)[None], logA, torch.from_numpy(np.log(start)),
                          return_transitions=True)
    np.testing.assert_allclose(fb.transition_posteriors[0].numpy(), xi_ref, rtol=1e-9, atol=1e-12)
    band = torch.full((S, 3), NEG, dtype=torch.float64)
    for k in range(3):
        band[: S - k, k] = torch.diagonal(logA, k)
    fbb = forward_backward(torch.from_numpy(frames)[None], band, torch.from_numpy(np.log(start)), banded=True,
                           return_transitions=True)
    np.testing.assert_allclose(band_to_dense(fbb.transition_posteriors)[0].nan_to_num(neginf=0.0).numpy(), xi_ref,
                               rtol=1e-9, atol=1e-12)
    vscore, vpath = hmmc.viterbi(start, trans, frames)
    v = viterbi(torch.from_numpy(frames)[None], band, torch.from_numpy(np.log(start)), banded=True)
    assert math.isclose(float(v.best_log_likelihood[0]), vscore, rel_tol=1e-12)
    np.testing.assert_array_equal(v.paths[0].numpy(), vpath)


def test_memory_bound_falls_back_to_the_tensor_recursion(monkeypatch):
    em, A, init, final, lengths = problem(3, 15, 5, 1, banded=False)
    compiled = forward_backward(em, A, init, lengths, log_final=final, return_transitions=True)
    monkeypatch.setattr(HC, "_KERNEL_MEMORY", 0)
    calls = []
    real = H._prepare
    monkeypatch.setattr(H, "_prepare", lambda *a: calls.append(1) or real(*a))
    fallback = forward_backward(em, A, init, lengths, log_final=final, return_transitions=True)
    assert calls  # the tensor recursion ran
    assert_fb_close(fallback, compiled, 1e-10)
    again = forward_backward(em, A, init, lengths, log_final=final, return_transitions=True, engine="compiled")
    assert torch.equal(again.state_posteriors, compiled.state_posteriors)


def brute_force_viterbi(em, A, init, final, L):
    """``max_q log p(O, q)`` and the first maximising path (in lexicographic order: ties go to the lowest
    predecessor, as the recursions break them) by enumerating every state sequence of one short sequence."""
    import itertools

    S = em.shape[-1]
    best, arg = NEG, None
    for q in itertools.product(range(S), repeat=L):
        s = float(init[q[0]] + em[0, q[0]])
        for t in range(1, L):
            s += float(A[q[t - 1], q[t]] + em[t, q[t]])
        s += float(final[q[-1]])
        if s > best:  # strictly better: the lexicographically first of the tied paths stays
            best, arg = s, q
    return best, arg


def left_to_right_dense(S, skip, g, dtype=torch.float64):
    """A dense ``(S, S)`` left-to-right matrix: self-loop, next and (``skip``) a skip, ``-inf`` elsewhere."""
    A = torch.full((S, S), NEG, dtype=torch.float64)
    for i in range(S):
        for k in range(3 if skip else 2):
            if i + k < S:
                A[i, i + k] = float(torch.rand((), generator=g, dtype=torch.float64)) + 0.1
    A = torch.where(A > NEG, A.log(), A)
    return (A - torch.logsumexp(A, -1, keepdim=True)).to(dtype)


@pytest.mark.parametrize("skip", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.slow
def test_viterbi_dense_with_zeros_matches_tensor_and_brute_force(skip, dtype):
    """Dense transitions that are mostly zero (left-to-right): the compiled kernel visits only the finite
    predecessors (two per state, the branch-free step; three with skips); paths, scores and ties against the
    tensor recursion and against enumeration of every path of short sequences."""
    g = torch.Generator().manual_seed(5 + skip)
    B, T, S = 70, 6, 4  # more than one group of lanes, ragged
    A = left_to_right_dense(S, skip, g, dtype)
    em = (torch.randn(B, T, S, generator=g, dtype=torch.float64) * 2).round().to(dtype)  # rounded: ties happen
    em[3, 2] = NEG  # a frame no state can emit: no path
    init = torch.log_softmax(torch.randn(S, generator=g, dtype=torch.float64), -1).to(dtype)
    final = torch.zeros(S, dtype=dtype)
    final[0] = NEG
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    lengths[0] = lengths[3] = T
    a = viterbi(em, A, init, lengths, log_final=final)
    b = viterbi(em, A, init, lengths, log_final=final, engine="tensor")
    assert torch.equal(a.paths, b.paths)
    ok = torch.isfinite(b.best_log_likelihood)
    assert torch.equal(ok, torch.isfinite(a.best_log_likelihood)) and not bool(ok[3])
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(a.best_log_likelihood[ok], b.best_log_likelihood[ok], rtol=tol, atol=tol)
    e64, A64, i64, f64 = (x.double() for x in (em, A, init, final))
    for s in range(12):
        L = int(lengths[s])
        best, path = brute_force_viterbi(e64[s], A64, i64, f64, L)
        if best == NEG:
            assert a.best_log_likelihood[s] == NEG and bool((a.paths[s] == -1).all())
            continue
        assert abs(float(a.best_log_likelihood[s]) - best) <= tol * max(1.0, abs(best))
        assert a.paths[s, :L].tolist() == list(path) and bool((a.paths[s, L:] == -1).all())


@pytest.mark.parametrize("lanes", [1, 64])
def test_viterbi_kernels_agree_on_wide_and_narrow_states(lanes, monkeypatch):
    """States with one, two and many predecessors (the three branches of the step), in both kernels (one
    sequence at a time; lanes), against the tensor recursion; the structure is remembered between calls."""
    g = torch.Generator().manual_seed(3)
    B, T, S = 9, 40, 7
    A = torch.log_softmax(torch.randn(S, S, generator=g, dtype=torch.float64), -1)
    A[:, 0] = NEG
    A[0, 0] = 0.0  # state 0: one predecessor
    A[2:, 1] = NEG  # state 1: two predecessors (0, 1); the other states: all of them
    em = torch.randn(B, T, S, generator=g, dtype=torch.float64)
    init = torch.log_softmax(torch.randn(S, generator=g, dtype=torch.float64), -1)
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    monkeypatch.setattr(HC, "_VITERBI_LANES", lanes)
    b = viterbi(em, A, init, lengths, engine="tensor")
    for _ in range(2):
        a = viterbi(em, A, init, lengths)
        assert torch.equal(a.paths, b.paths)
        torch.testing.assert_close(a.best_log_likelihood, b.best_log_likelihood, rtol=1e-12, atol=1e-12)
    A2 = A.clone()
    A2[3, 1] = math.log(0.5)  # same shape, other values: not the remembered structure
    torch.testing.assert_close(viterbi(em, A2, init, lengths).best_log_likelihood,
                               viterbi(em, A2, init, lengths, engine="tensor").best_log_likelihood,
                               rtol=1e-12, atol=1e-12)
