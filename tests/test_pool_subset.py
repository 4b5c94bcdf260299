"""Scoring each sequence on the pool entries of its own composite states (``pool(states[b])``) equals scoring the
whole pool: emissions, log-likelihoods, gradients, alignments, posteriors and HERest statistics, for
Gaussian-mixture and MSD streams and a stream with missing (all-NaN) frames; pool entries no composite state uses
get exactly zero statistics."""

import pytest
import torch

from torchlip.functional import forward_backward
from torchlip.hmm import GaussianMixturePool, HMMSet, MSDPool, MultiStreamHMM, accumulate, accumulate_alignment
from torchlip.hmm.multistream import StateScores
from torchlip.hmm.stats import _collect, _composite_with_leaves

D64 = torch.float64
NUM_UNITS, E, POOL = 8, 3, 14


def tied_model(seed=0):
    """8 units x 3 states tied at random onto pools of 14 entries (speech M=2, lf0 MSD M=2, lips M=1)."""
    g = torch.Generator().manual_seed(seed)
    hs = HMMSet([E] * NUM_UNITS, max_skip=1, dtype=D64)
    pools = {"speech": GaussianMixturePool(POOL, 2, 3, dtype=D64), "lf0": MSDPool(POOL, 2, 1, dtype=D64),
             "lips": GaussianMixturePool(POOL, 1, 2, dtype=D64)}
    with torch.no_grad():
        for p in pools.values():
            p.means.copy_(torch.randn(p.means.shape, generator=g, dtype=D64))
            p.log_variances.copy_(0.3 * torch.randn(p.means.shape, generator=g, dtype=D64))
            p.log_weights.copy_(torch.randn(p.log_weights.shape, generator=g, dtype=D64))
        pools["lf0"].log_space_weights.copy_(torch.randn(POOL, 2, generator=g, dtype=D64))
        hs.log_transitions.add_(0.1 * torch.randn(hs.log_transitions.shape, generator=g, dtype=D64))
    tying = {s: torch.randint(0, POOL, (hs.num_states,), generator=g) for s in pools}
    return MultiStreamHMM(hs, pools, state_to_pool=tying, stream_weights={"lips": 0.7})


def batch(seed=1, B=3, T=25):
    """Units 0..3 only (half the unit set), so several pool entries go unused; lips frames 5..9 missing."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.tensor([T, T - 4, T - 9])[:B]
    voiced = torch.rand(B, T, generator=g) < 0.6
    lf0 = torch.where(voiced[..., None], torch.randn(B, T, 1, generator=g, dtype=D64), torch.tensor(float("nan"), dtype=D64))
    lips = torch.randn(B, T, 2, generator=g, dtype=D64)
    lips[:, 5:10] = float("nan")
    feats = {"speech": torch.randn(B, T, 3, generator=g, dtype=D64), "lf0": lf0, "lips": lips}
    units = torch.tensor([[0, 2, 1], [3, 1, 0], [2, 3, 0]])[:B]
    return feats, units, lengths, torch.tensor([3, 3, 2])[:B]


def full_accumulate(model, feats, units, lengths, unit_lengths):
    """The E-step with every pool entry scored (the reference)."""
    feats, lengths = model.check_features(feats, lengths)
    comp, graph = _composite_with_leaves(model, units, unit_lengths)
    pool_ll = model.pool_log_likelihoods(feats, return_components=True)
    em = model.state_log_emissions(pool_ll, comp.states)
    fb = forward_backward(em, comp.log_transitions, comp.log_initial, lengths, log_final=comp.log_final,
                          banded=True, return_transitions=True)
    ok = torch.isfinite(fb.log_likelihood)
    stats = _collect(model, feats, comp, graph, lengths, fb.state_posteriors, fb.transition_posteriors,
                     fb.log_likelihood, ok, pool_ll)
    return stats, fb, comp, pool_ll, feats


def oracle_stats(model, name, feats, comp, gamma, pool_ll):
    """``L_jm(t) = sum_{i: pool(i) = j} gamma_i(t) p(m | o_t, j)`` by explicit sums over composite states."""
    ll, c = pool_ll[name]
    x = feats[name]
    observed = ~torch.isnan(x).all(-1)
    x0 = torch.where(observed[..., None], x, torch.zeros((), dtype=D64))
    resp = torch.exp(c - ll[..., None]).nan_to_num(0.0)  # (B, T, P, M)
    P, M, D = model.streams[name].means.shape
    occ, first, second = torch.zeros(P, M, dtype=D64), torch.zeros(P, M, D, dtype=D64), torch.zeros(P, M, D, dtype=D64)
    space = torch.zeros(P, 2, dtype=D64)
    pool_of = model.state_to_pool(name)[comp.states]  # (B, S)
    B, T, S = gamma.shape
    for b in range(B):
        for i in range(int(comp.num_states[b])):
            j = int(pool_of[b, i])
            L = gamma[b, :, i, None] * resp[b, :, j]  # (T, M)
            space[j, 0] += (gamma[b, :, i] * observed[b]).sum()
            space[j, 1] += (gamma[b, :, i] * ~observed[b]).sum()
            L = L * observed[b, :, None]
            occ[j] += L.sum(0)
            first[j] += L.t() @ x0[b]
            second[j] += L.t() @ (x0[b] * x0[b])
    return occ, first, second, space


@pytest.mark.parametrize("stream", ["speech", "lf0", "lips"])
def test_per_sequence_scores_equal_the_full_pool_gathered(stream):
    model = tied_model()
    feats, units, lengths, ul = batch()
    feats, lengths = model.check_features(feats, lengths)
    comp = model.composite(units, ul)
    ids = model.state_to_pool(stream)[comp.states]  # (B, S), repeats and padding included
    assert len(torch.unique(ids)) < POOL  # the test needs unused entries
    pool = model.streams[stream]
    ll, c = pool(feats[stream], return_components=True)
    ll_s, c_s = pool(feats[stream], return_components=True, states=ids)
    B, T, S = *ll.shape[:2], ids.shape[1]
    M = c.shape[-1]
    assert ll_s.shape == (B, T, S) and c_s.shape == (B, T, S, M)
    expect = ll.gather(-1, ids[:, None, :].expand(B, T, S))
    expect_c = c.gather(-2, ids[:, None, :, None].expand(B, T, S, M))
    torch.testing.assert_close(ll_s, expect, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(c_s, expect_c, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(pool(feats[stream], states=ids), expect, rtol=1e-12, atol=1e-12)


def test_float32_per_sequence_scores_agree_with_the_pool_kernel():
    """Same centring and constants as the full kernel: only the products' blocking differs."""
    g = torch.Generator().manual_seed(5)
    pool = GaussianMixturePool(60, 2, 39)
    with torch.no_grad():
        pool.means.copy_(3 * torch.randn(pool.means.shape, generator=g) + 10)
        pool.log_variances.copy_(0.5 * torch.randn(pool.means.shape, generator=g))
    x = pool.means.detach()[torch.randint(0, 60, (4, 50), generator=g), 0] + torch.randn(4, 50, 39, generator=g)
    ids = torch.randint(0, 60, (4, 17), generator=g)
    full = pool(x).detach().gather(-1, ids[:, None, :].expand(4, 50, 17))
    got = pool(x, states=ids).detach()
    err = ((got - full).abs() / full.abs().clamp(min=1)).max()
    assert err < 1e-5, err


@pytest.mark.slow
def test_emissions_log_likelihood_and_alignment_equal_full_scoring():
    model = tied_model()
    feats, units, lengths, ul = batch()
    f, L = model.check_features(feats, lengths)
    comp = model.composite(units, ul)
    sub = model.pool_log_likelihoods(f, states=comp.states)
    assert comp.states.shape[1] < POOL  # so every stream is scored per composite state
    assert all(isinstance(v, StateScores) and v.components is None for v in sub.values())
    full = model.pool_log_likelihoods(f)
    em_sub = model.state_log_emissions(sub, comp.states)
    em_full = model.state_log_emissions(full, comp.states)
    torch.testing.assert_close(em_sub, em_full, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="states"):
        model.state_log_emissions(sub)
    # log p(O) and its gradient (the differentiable path) through the gathered parameters
    ref = forward_backward(em_full, comp.log_transitions, comp.log_initial, L, log_final=comp.log_final, banded=True)
    lp = model(feats, units, lengths, ul)
    torch.testing.assert_close(lp.detach(), ref.log_likelihood, rtol=1e-12, atol=1e-10)
    lp.sum().backward()
    grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
    model.zero_grad()
    em = model.state_log_emissions(model.pool_log_likelihoods(f), comp.states)
    from torchlip.functional import log_partition

    log_partition(em, comp.log_transitions, comp.log_initial, L, log_final=comp.log_final, banded=True).sum().backward()
    for k, p in model.named_parameters():
        if k in grads:
            torch.testing.assert_close(grads[k], p.grad, rtol=1e-10, atol=1e-12, msg=k)
    # forced alignment: the same path
    v = model.align(feats, units, lengths, ul)
    from torchlip.functional import viterbi

    vr = viterbi(em_full, comp.log_transitions, comp.log_initial, L, log_final=comp.log_final, banded=True)
    torch.testing.assert_close(v.best_log_likelihood, vr.best_log_likelihood, rtol=1e-12, atol=1e-10)
    ids = torch.where(vr.paths >= 0, comp.states.gather(1, vr.paths.clamp(min=0)), vr.paths)
    assert torch.equal(v.paths, ids)


def test_statistics_per_composite_state_equal_full_scoring_and_an_oracle():
    model = tied_model()
    feats, units, lengths, ul = batch()
    got = accumulate(model, feats, units, lengths, ul)
    ref, fb, comp, pool_ll, f = full_accumulate(model, feats, units, lengths, ul)
    for a, b in zip(got.tensors(), ref.tensors()):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)
    gamma = fb.state_posteriors
    for n in model.stream_names:
        occ, first, second, space = oracle_stats(model, n, f, comp, gamma, pool_ll)
        st = got.streams[n]
        torch.testing.assert_close(st.occupancy, occ, rtol=1e-10, atol=1e-10, msg=n)
        torch.testing.assert_close(st.first, first, rtol=1e-10, atol=1e-10, msg=n)
        torch.testing.assert_close(st.second, second, rtol=1e-10, atol=1e-10, msg=n)
        if st.space is not None:
            torch.testing.assert_close(st.space, space, rtol=1e-10, atol=1e-10, msg=n)
        # entries no composite state uses: exactly zero
        unused = torch.ones(POOL, dtype=torch.bool)
        unused[model.state_to_pool(n)[comp.states]] = False
        assert unused.any()
        for t in st.tensors():
            assert torch.count_nonzero(t[unused]) == 0
    # missing lip frames add nothing: lip occupancy = observed frames
    inside = torch.arange(f["lips"].shape[1])[None, :] < lengths[:, None]
    observed = int((inside & ~torch.isnan(f["lips"]).all(-1)).sum())
    assert float(got.streams["lips"].occupancy.sum()) == pytest.approx(observed, rel=1e-12)
    # component posteriors (full-pool shape, zero on unused entries) match the statistics
    _, post = model.component_posteriors(feats, units, lengths, ul)
    B, T, S = gamma.shape
    for n in model.stream_names:
        ll, c = pool_ll[n]
        idx = model.state_to_pool(n)[comp.states]
        gp = gamma.new_zeros(B, T, POOL).scatter_add_(2, idx[:, None, :].expand(B, T, S), gamma)
        expect = gp[..., None] * torch.exp(c - ll[..., None]).nan_to_num(0.0)
        assert post[n].shape == expect.shape
        torch.testing.assert_close(post[n], expect, rtol=1e-11, atol=1e-12, msg=n)


@pytest.mark.slow
def test_alignment_statistics_equal_full_scoring():
    model = tied_model()
    feats, units, lengths, ul = batch()
    v = model.align(feats, units, lengths, ul)
    comp = model.composite(units, ul)
    # composite positions of the Viterbi path
    from torchlip.functional import viterbi

    f, L = model.check_features(feats, lengths)
    em = model.state_log_emissions(model.pool_log_likelihoods(f), comp.states)
    paths = viterbi(em, comp.log_transitions, comp.log_initial, L, log_final=comp.log_final, banded=True).paths
    got = accumulate_alignment(model, feats, units, paths, lengths, ul)
    assert float(got.log_likelihood) == pytest.approx(float(v.best_log_likelihood.sum()), rel=1e-12)
    # reference: the hard-alignment posteriors through the full-pool statistics
    gamma = torch.zeros(*paths.shape, comp.states.shape[1], dtype=D64)
    inside = paths >= 0
    gamma.scatter_(2, paths.clamp(min=0)[..., None], inside[..., None].to(D64))
    pool_ll = model.pool_log_likelihoods(f, return_components=True)
    for n in model.stream_names:
        occ, first, second, space = oracle_stats(model, n, f, comp, gamma, pool_ll)
        st = got.streams[n]
        torch.testing.assert_close(st.occupancy, occ, rtol=1e-10, atol=1e-10, msg=n)
        torch.testing.assert_close(st.first, first, rtol=1e-10, atol=1e-10, msg=n)
        torch.testing.assert_close(st.second, second, rtol=1e-10, atol=1e-10, msg=n)


def test_a_switched_off_stream_is_not_scored_and_every_entry_used_is_the_full_pool():
    model = tied_model()
    feats, units, lengths, ul = batch()
    model.set_stream_weights(lips=0.0)
    del feats["lips"]
    got = accumulate(model, feats, units, lengths, ul)
    assert torch.count_nonzero(got.streams["lips"].occupancy) == 0
    ref = full_accumulate(model, feats, units, lengths, ul)[0]
    for a, b in zip(got.tensors(), ref.tensors()):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)


def test_a_pool_no_larger_than_the_composite_hmms_is_scored_whole():
    """S >= S_pool (e.g. context-independent models): the full pool, and the dense statistics, as before."""
    model = tied_model()
    feats, units, lengths, ul = batch()
    units = torch.tensor([[0, 2, 1, 3, 4], [3, 1, 0, 5, 6], [2, 3, 0, 7, 1]])  # S = 15 > 14 pool entries
    ul = torch.tensor([5, 5, 4])
    f, L = model.check_features(feats, lengths)
    comp = model.composite(units, ul)
    scores = model.pool_log_likelihoods(f, return_components=True, states=comp.states)
    assert not any(isinstance(v, StateScores) for v in scores.values())
    assert all(v[0].shape[-1] == POOL for v in scores.values())
    got = accumulate(model, feats, units, lengths, ul)
    fb = model.forward_backward(feats, units, lengths, ul)
    full = model.pool_log_likelihoods(f, return_components=True)
    for n in model.stream_names:
        occ, first, second, space = oracle_stats(model, n, f, comp, fb.state_posteriors, full)
        torch.testing.assert_close(got.streams[n].occupancy, occ, rtol=1e-10, atol=1e-10, msg=n)
        torch.testing.assert_close(got.streams[n].first, first, rtol=1e-10, atol=1e-10, msg=n)


def test_pool_states_argument_is_validated():
    pool = GaussianMixturePool(4, 1, 2, dtype=D64)
    x = torch.zeros(2, 3, 2, dtype=D64)
    with pytest.raises(ValueError, match="states"):
        pool(x, states=torch.tensor([[0, 4], [1, 2]]))
    with pytest.raises(ValueError, match="states"):
        pool(x, states=torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="states"):
        pool(x, states=torch.tensor([[0.0], [1.0]]))
    with pytest.raises(ValueError, match="states"):
        pool(x, states=torch.tensor([[0, 1]]))  # batch 1 for observations of batch 2
    assert pool(x, states=torch.tensor([[0, 1, 1], [3, 2, 0]])).shape == (2, 3, 3)
