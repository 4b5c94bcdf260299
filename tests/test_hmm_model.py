"""Composite sentence HMMs, multi-stream emissions, MSD and statistics against explicit references."""

import itertools
import math

import pytest
import torch

from torchlip.functional.hmm import forward_backward, msd_log_likelihood, diag_gmm_log_likelihood
from torchlip.hmm import GaussianMixturePool, HMMSet, MSDPool, MultiStreamHMM, accumulate

NEG = float("-inf")
D64 = torch.float64


def random_set(num_states, max_skip=1, entry_width=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    hs = HMMSet(num_states, max_skip=max_skip, entry_width=entry_width, dtype=D64)
    with torch.no_grad():
        p = torch.rand(hs.log_transitions.shape, generator=g, dtype=D64) + 0.1
        p = torch.where(hs.transition_mask, p, torch.zeros((), dtype=D64))
        e = torch.where(hs.entry_mask, torch.rand(hs.num_states, generator=g, dtype=D64) + 0.1, torch.zeros((), dtype=D64))
        e = e / torch.zeros(hs.num_units, dtype=D64).index_add_(0, hs.state_unit, e)[hs.state_unit]
        hs.set_transitions(p / p.sum(-1, keepdim=True), e)
    return hs


def random_pool(S, M, D, seed, cls=GaussianMixturePool):
    g = torch.Generator().manual_seed(seed)
    pool = cls(S, M, D, dtype=D64)
    with torch.no_grad():
        pool.means.copy_(torch.randn(S, M, D, generator=g, dtype=D64))
        pool.log_variances.copy_(torch.randn(S, M, D, generator=g, dtype=D64) * 0.3)
        pool.log_weights.copy_(torch.log_softmax(torch.randn(S, M, generator=g, dtype=D64), -1))
        if cls is MSDPool:
            pool.log_space_weights.copy_(torch.log_softmax(torch.randn(S, 2, generator=g, dtype=D64), -1))
    return pool


def htk_matrix(hs, u):
    """The (E+2, E+2) HTK transition matrix of unit u, built element by element."""
    E = int(hs.unit_num_states[u])
    off = int(hs.unit_offset[u])
    A = torch.zeros(E + 2, E + 2, dtype=D64)
    P = hs.log_transitions.detach().exp()
    for i in range(E):
        A[0, i + 1] = hs.log_entry.detach()[off + i].exp()
        for k in range(P.shape[1]):
            if i + k <= E:
                A[i + 1, i + k + 1] = P[off + i, k]
    return A


def reference_composite(hs, units):
    """Dense composite by chaining HTK matrices: (states, log A, log initial, log final)."""
    mats = [htk_matrix(hs, u) for u in units]
    sizes = [m.shape[0] - 2 for m in mats]
    S = sum(sizes)
    A = torch.zeros(S, S, dtype=D64)
    init = torch.zeros(S, dtype=D64)
    final = torch.zeros(S, dtype=D64)
    starts = [sum(sizes[:i]) for i in range(len(sizes))]
    for n, (m, s0, E) in enumerate(zip(mats, starts, sizes)):
        A[s0 : s0 + E, s0 : s0 + E] = m[1:-1, 1:-1]
        if n == 0:
            init[s0 : s0 + E] = m[0, 1:-1]
        if n + 1 < len(mats):
            nxt = mats[n + 1]
            s1, E1 = starts[n + 1], sizes[n + 1]
            A[s0 : s0 + E, s1 : s1 + E1] += m[1:-1, -1:] * nxt[0:1, 1:-1]
        else:
            final[s0 : s0 + E] = m[1:-1, -1]
    states = torch.cat([torch.arange(int(hs.unit_offset[u]), int(hs.unit_offset[u]) + int(hs.unit_num_states[u])) for u in units])
    return states, A.log(), init.log(), final.log()


@pytest.mark.parametrize("max_skip,entry_width", [(0, 1), (1, 1), (1, 2)])
def test_composite_equals_chained_htk_matrices(max_skip, entry_width):
    hs = random_set([3, 2, 4, 1], max_skip=max_skip, entry_width=entry_width, seed=max_skip + entry_width)
    seqs = [[0, 1, 2], [2, 2], [3, 0, 3, 1, 1], [1]]
    L = max(map(len, seqs))
    units = torch.tensor([s + [0] * (L - len(s)) for s in seqs])
    comp = hs.composite(units, torch.tensor([len(s) for s in seqs]))
    T = 14
    g = torch.Generator().manual_seed(5)
    em_pool = torch.randn(len(seqs), T, hs.num_states, generator=g, dtype=D64)
    em = em_pool.gather(2, comp.states[:, None, :].expand(-1, T, -1))
    lengths = torch.tensor([14, 11, 13, 6])
    fb = forward_backward(em, comp.log_transitions, comp.log_initial, lengths, log_final=comp.log_final, banded=True)
    for b, s in enumerate(seqs):
        states, A, init, final = reference_composite(hs, s)
        n = len(states)
        assert torch.equal(comp.states[b, :n], states) and int(comp.num_states[b]) == n
        ref = forward_backward(em_pool[b : b + 1, :, states], A, init, lengths[b : b + 1], log_final=final)
        torch.testing.assert_close(fb.log_likelihood[b], ref.log_likelihood[0])
        torch.testing.assert_close(fb.state_posteriors[b, :, :n], ref.state_posteriors[0])
        assert torch.all(fb.state_posteriors[b, :, n:] == 0)


def test_composite_brute_force_tiny():
    hs = random_set([2, 2], max_skip=1, seed=3)
    comp = hs.composite(torch.tensor([[0, 1]]))
    T = 5
    g = torch.Generator().manual_seed(1)
    em = torch.randn(1, T, 4, generator=g, dtype=D64)
    fb = forward_backward(em, comp.log_transitions, comp.log_initial, log_final=comp.log_final, banded=True)
    _, A, init, final = reference_composite(hs, [0, 1])
    scores = []
    for q in itertools.product(range(4), repeat=T):
        s = init[q[0]] + final[q[-1]] + sum(em[0, t, q[t]] for t in range(T)) + sum(A[q[t], q[t + 1]] for t in range(T - 1))
        scores.append(s)
    torch.testing.assert_close(fb.log_likelihood[0], torch.logsumexp(torch.stack(scores), 0))


def test_tied_parameters_receive_gradients_and_statistics():
    hs = random_set([2, 3], max_skip=0, seed=2)
    pool = random_pool(hs.num_states, 2, 3, 0)
    model = MultiStreamHMM(hs, {"speech": pool})
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 12, 3, generator=g, dtype=D64)
    units = torch.tensor([[0, 1, 0], [1, 1, 0]])
    ll = model({"speech": x}, units, unit_lengths=torch.tensor([3, 2]))
    ll.sum().backward()
    assert hs.log_transitions.grad is not None and torch.isfinite(hs.log_transitions.grad[hs.transition_mask]).all()
    assert pool.means.grad.abs().sum() > 0
    # statistics: transition counts equal the gradient of log p(O) w.r.t. the shared log transitions
    stats = accumulate(model, {"speech": x}, units, unit_lengths=torch.tensor([3, 2]))
    torch.testing.assert_close(
        stats.transitions[hs.transition_mask], hs.log_transitions.grad[hs.transition_mask], rtol=1e-8, atol=1e-8
    )
    torch.testing.assert_close(stats.entry[hs.entry_mask], hs.log_entry.grad[hs.entry_mask], rtol=1e-8, atol=1e-8)
    # occupancies sum to the number of frames; state occupancy equals the gradient w.r.t. log weights + ...
    torch.testing.assert_close(stats.streams["speech"].occupancy.sum(), torch.tensor(24.0, dtype=D64))
    torch.testing.assert_close(stats.log_likelihood, ll.detach().sum())
    # every state's outgoing counts (exit included) equal its occupancy
    occ = stats.streams["speech"].occupancy.sum(-1)
    torch.testing.assert_close(stats.transitions.sum(-1), occ)


def test_first_and_second_moments_match_explicit_sums():
    hs = random_set([2, 2], max_skip=1, seed=4)
    pool = random_pool(hs.num_states, 3, 2, 1)
    model = MultiStreamHMM(hs, {"speech": pool})
    x = torch.randn(3, 9, 2, generator=torch.Generator().manual_seed(2), dtype=D64)
    units = torch.tensor([[0, 1], [1, 0], [0, 0]])
    lengths = torch.tensor([9, 7, 5])
    stats = accumulate(model, {"speech": x}, units, lengths)
    fb = model.forward_backward({"speech": x}, units, lengths)
    comp = hs.composite(units)
    _, c = pool(x, return_components=True)  # (B, T, S, M)
    occ = torch.zeros(4, 3, dtype=D64)
    first = torch.zeros(4, 3, 2, dtype=D64)
    second = torch.zeros(4, 3, 2, dtype=D64)
    for b in range(3):
        for t in range(int(lengths[b])):
            for j in range(comp.states.shape[1]):
                s = int(comp.states[b, j])
                r = torch.softmax(c[b, t, s].detach(), -1) * fb.state_posteriors[b, t, j]
                occ[s] += r
                first[s] += r[:, None] * x[b, t]
                second[s] += r[:, None] * x[b, t] ** 2
    st = stats.streams["speech"]
    torch.testing.assert_close(st.occupancy, occ)
    torch.testing.assert_close(st.first, first)
    torch.testing.assert_close(st.second, second)


def test_stream_weight_zero_equals_stream_removed():
    hs = random_set([3, 2], seed=1)
    speech, lips = random_pool(5, 2, 4, 1), random_pool(5, 1, 2, 2)
    g = torch.Generator().manual_seed(3)
    feats = {"speech": torch.randn(2, 10, 4, generator=g, dtype=D64), "lips": torch.randn(2, 10, 2, generator=g, dtype=D64)}
    units = torch.tensor([[0, 1], [1, 0]])
    both = MultiStreamHMM(hs, {"speech": speech, "lips": lips}, stream_weights={"lips": 0.0})
    only = MultiStreamHMM(hs, {"speech": speech})
    ref = only({"speech": feats["speech"]}, units)
    torch.testing.assert_close(both({"speech": feats["speech"]}, units), ref)  # lips absent
    torch.testing.assert_close(both(feats, units), ref)
    # stream weights scale the stream's log-likelihood
    both.set_stream_weights(lips=0.5, speech=2.0)
    em = both.state_log_emissions(both.pool_log_likelihoods(feats))
    torch.testing.assert_close(em, 2.0 * speech(feats["speech"]) + 0.5 * lips(feats["lips"]))
    s = accumulate(both, feats, units)
    assert s.streams["lips"].occupancy.sum() > 0
    both.set_stream_weights(lips=0.0)
    s = accumulate(both, {"speech": feats["speech"]}, units)
    assert torch.all(s.streams["lips"].occupancy == 0)


def test_tied_pool_states():
    hs = random_set([2, 2], seed=6)
    pool = random_pool(3, 1, 2, 3)
    tie = torch.tensor([0, 1, 1, 2])
    model = MultiStreamHMM(hs, {"speech": pool}, state_to_pool={"speech": tie})
    x = torch.randn(1, 6, 2, dtype=D64)
    em = model.state_log_emissions(model.pool_log_likelihoods({"speech": x}))
    torch.testing.assert_close(em, pool(x)[..., tie])


def test_msd_all_voiced_equals_gaussian():
    S, M = 4, 2
    msd = random_pool(S, M, 1, 4, cls=MSDPool)
    with torch.no_grad():
        msd.log_space_weights.copy_(torch.log(torch.tensor([[1.0, 0.0]] * S, dtype=D64)))
    gmm = GaussianMixturePool(S, M, 1, dtype=D64)
    gmm.load_state_dict({k: v for k, v in msd.state_dict().items() if k != "log_space_weights"})
    x = torch.randn(2, 8, 1, dtype=D64)
    torch.testing.assert_close(msd(x), gmm(x))
    hs = random_set([2, 2], seed=7)
    m1, m2 = MultiStreamHMM(hs, {"f0": msd}), MultiStreamHMM(hs, {"f0": gmm})
    units = torch.tensor([[0, 1], [1, 1]])
    s1, s2 = accumulate(m1, {"f0": x}, units), accumulate(m2, {"f0": x}, units)
    for a, b in zip(s1.streams["f0"].tensors()[:3], s2.streams["f0"].tensors()):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(s1.streams["f0"].space[:, 0], s1.streams["f0"].occupancy.sum(-1))
    assert torch.all(s1.streams["f0"].space[:, 1] == 0)


def test_msd_unvoiced_frames():
    S, M = 3, 2
    msd = random_pool(S, M, 1, 5, cls=MSDPool)
    x = torch.randn(1, 6, 1, dtype=D64)
    voiced = torch.tensor([[True, False, True, True, False, False]])
    xn = torch.where(voiced[..., None], x, torch.full_like(x, float("nan")))
    out = msd(xn)
    torch.testing.assert_close(out, msd(x, voiced))
    lw = torch.log_softmax(msd.log_space_weights.detach(), -1)
    gmm = diag_gmm_log_likelihood(x, msd.means, msd.log_variances, msd.log_weights)
    ref = torch.where(voiced[..., None], gmm + lw[:, 0], lw[:, 1].expand_as(gmm))
    torch.testing.assert_close(out, ref)
    assert torch.isfinite(out).all()
    with pytest.raises(ValueError, match="voiced"):
        msd(torch.full((1, 2, 1), float("inf"), dtype=D64))


def test_gmm_log_likelihood_direct():
    pool = random_pool(3, 2, 4, 9)
    x = torch.randn(2, 5, 4, dtype=D64) * 3 + 10.0
    ref = torch.zeros(2, 5, 3, dtype=D64)
    w = torch.log_softmax(pool.log_weights.detach(), -1)
    for s in range(3):
        comps = []
        for m in range(2):
            var = pool.log_variances[s, m].detach().exp()
            lp = -0.5 * (math.log(2 * math.pi) * 4 + var.log().sum() + ((x - pool.means[s, m].detach()) ** 2 / var).sum(-1))
            comps.append(lp + w[s, m])
        ref[..., s] = torch.logsumexp(torch.stack(comps, -1), -1)
    torch.testing.assert_close(pool(x), ref, rtol=1e-10, atol=1e-9)
    # an unused component (weight 0, e.g. after resize_mixtures) changes nothing
    bigger = random_pool(3, 2, 4, 9)
    bigger.resize_mixtures(3)
    assert torch.isneginf(bigger.log_weights[:, 2]).all()
    ll, comps = bigger(x, return_components=True)
    torch.testing.assert_close(ll, ref, rtol=1e-10, atol=1e-9)
    assert torch.isneginf(comps[..., 2]).all() and not torch.isnan(comps).any()
    # float32 with far-from-origin data stays accurate (centring)
    p32 = random_pool(3, 2, 4, 9).float()
    torch.testing.assert_close(p32(x.float()).double(), ref, rtol=1e-4, atol=1e-3)


def test_bad_features():
    hs = random_set([2, 2], seed=1)
    model = MultiStreamHMM(hs, {"speech": random_pool(4, 1, 3, 1), "f0": random_pool(4, 1, 1, 2, cls=MSDPool)})
    units = torch.tensor([[0, 1]])
    good = {"speech": torch.zeros(1, 6, 3, dtype=D64), "f0": torch.full((1, 6, 1), float("nan"), dtype=D64)}
    model(good, units)  # all-unvoiced F0 is fine
    with pytest.raises(ValueError, match=r"features\['speech'\].*NaN"):
        bad = dict(good, speech=good["speech"].clone())
        bad["speech"][0, 2, 1] = float("nan")
        model(bad, units)
    with pytest.raises(ValueError, match=r"features\['speech'\].*dimension 3"):
        model(dict(good, speech=torch.zeros(1, 6, 4, dtype=D64)), units)
    with pytest.raises(ValueError, match="missing stream 'f0'"):
        model({"speech": good["speech"]}, units)
    with pytest.raises(ValueError, match="unknown streams"):
        model(dict(good, video=good["f0"]), units)
    with pytest.raises(ValueError, match="empty batch"):
        model({k: v[:0] for k, v in good.items()}, units[:0])
    with pytest.raises(ValueError, match="zero-length"):
        model({k: v[:, :0] for k, v in good.items()}, units)
    with pytest.raises(ValueError, match="lengths"):
        model(good, units, lengths=torch.tensor([0]))
    with pytest.raises(ValueError, match="units"):
        model(good, torch.tensor([[0, 5]]))
    with pytest.raises(ValueError, match="partially NaN"):
        m2 = MultiStreamHMM(hs, {"f0": random_pool(4, 1, 2, 2, cls=MSDPool)})
        x = torch.zeros(1, 6, 2, dtype=D64)
        x[0, 0, 0] = float("nan")
        m2({"f0": x}, units)
    # padding frames may hold anything
    pad = {k: v.clone() for k, v in good.items()}
    pad["speech"][0, 4:] = float("nan")
    torch.testing.assert_close(model(pad, units, lengths=torch.tensor([4])), model({k: v[:, :4] for k, v in good.items()}, units))
    # a sentence too short for its units has probability zero, not NaN
    ll = model({k: v[:, :1] for k, v in good.items()}, units)
    assert ll[0] == NEG
    s = accumulate(model, {k: v[:, :1] for k, v in good.items()}, units)
    assert int(s.num_rejected) == 1 and all(torch.isfinite(t).all() for t in s.tensors())


def test_save_load_round_trip(tmp_path):
    hs = random_set([3, 2], max_skip=1, entry_width=2, seed=8)
    speech = random_pool(4, 3, 2, 1)
    f0 = random_pool(5, 2, 1, 2, cls=MSDPool)
    model = MultiStreamHMM(hs, {"speech": speech, "f0": f0}, stream_weights={"f0": 0.5},
                           state_to_pool={"speech": torch.tensor([0, 1, 2, 3, 3]), "f0": torch.arange(5)})
    path = tmp_path / "model.safetensors"
    model.save(path)
    back = MultiStreamHMM.load(path)
    x = {"speech": torch.randn(2, 9, 2, dtype=D64), "f0": torch.randn(2, 9, 1, dtype=D64)}
    x["f0"][0, 3:5] = float("nan")
    units = torch.tensor([[0, 1], [1, 0]])
    torch.testing.assert_close(back(x, units), model(x, units), rtol=0, atol=0)
    assert back.stream_weight("f0") == 0.5 and back.streams["f0"].kind == "msd"
    with pytest.raises(ValueError, match="configuration"):
        from safetensors.torch import save_file

        save_file({"a": torch.zeros(1)}, str(tmp_path / "other.safetensors"))
        MultiStreamHMM.load(tmp_path / "other.safetensors")


def test_component_posteriors_sum_to_one_and_match_statistics():
    hs = random_set([2, 3], seed=9)
    model = MultiStreamHMM(hs, {"speech": random_pool(5, 3, 2, 1), "f0": random_pool(5, 2, 1, 2, cls=MSDPool)})
    x = {"speech": torch.randn(2, 11, 2, dtype=D64), "f0": torch.randn(2, 11, 1, dtype=D64)}
    x["f0"][:, 4:6] = float("nan")
    units = torch.tensor([[0, 1], [1, 0]])
    lengths = torch.tensor([11, 8])
    fb, post = model.component_posteriors(x, units, lengths)
    inside = torch.arange(11)[None, :] < lengths[:, None]
    torch.testing.assert_close(post["speech"].sum((-1, -2)), inside.to(D64))
    voiced = inside & ~torch.isnan(x["f0"][..., 0])
    torch.testing.assert_close(post["f0"].sum((-1, -2)), voiced.to(D64))
    st = accumulate(model, x, units, lengths)
    torch.testing.assert_close(st.streams["speech"].occupancy, post["speech"].sum((0, 1)))
    torch.testing.assert_close(st.streams["f0"].occupancy, post["f0"].sum((0, 1)))


def test_align_is_the_best_path():
    hs = random_set([2, 2], max_skip=1, seed=10)
    model = MultiStreamHMM(hs, {"speech": random_pool(4, 2, 2, 3)})
    x = torch.randn(1, 5, 2, dtype=D64)
    units = torch.tensor([[1, 0]])
    best, ids = model.align({"speech": x}, units)
    states, A, init, final = reference_composite(hs, [1, 0])
    em = model.streams["speech"](x).detach()[0][:, states]  # (T, 4)
    scores = {}
    for q in itertools.product(range(4), repeat=5):
        s = init[q[0]] + final[q[-1]] + sum(em[t, q[t]] for t in range(5)) + sum(A[q[t], q[t + 1]] for t in range(4))
        scores[q] = s
    q_best = max(scores, key=lambda q: float(scores[q]))
    torch.testing.assert_close(best[0].detach(), scores[q_best].detach())
    assert ids[0].tolist() == [int(states[j]) for j in q_best]
    assert float(best[0]) <= float(model({"speech": x}, units).detach()[0])


def test_htk_transition_matrices_round_trip():
    hs = random_set([3, 1, 4], max_skip=1, entry_width=2, seed=11)
    mats = [htk_matrix(hs, u) for u in range(3)]
    for u in range(3):
        torch.testing.assert_close(hs.to_htk(u), mats[u])
    back = HMMSet.from_htk(mats, dtype=D64)
    assert back.band_width == hs.band_width and back.entry_width == hs.entry_width
    for u in range(3):
        torch.testing.assert_close(back.to_htk(u), mats[u])
    units = torch.tensor([[0, 2, 1]])
    torch.testing.assert_close(back.composite(units).log_transitions, hs.composite(units).log_transitions)
    # a standard 5-state HTK prototype (3 emitting states, no skips)
    proto = torch.tensor([
        [0, 1, 0, 0, 0],
        [0, 0.6, 0.4, 0, 0],
        [0, 0, 0.6, 0.4, 0],
        [0, 0, 0, 0.7, 0.3],
        [0, 0, 0, 0, 0],
    ], dtype=D64)
    p = HMMSet.from_htk([proto], dtype=D64)
    assert p.band_width == 2 and p.entry_width == 1
    torch.testing.assert_close(p.to_htk(0), proto)
    bad = proto.clone()
    bad[2, 1] = 0.1
    with pytest.raises(ValueError, match="left-to-right"):
        HMMSet.from_htk([bad])
    tee = proto.clone()
    tee[0, 1], tee[0, 4] = 0.5, 0.5
    with pytest.raises(ValueError, match="tee"):
        HMMSet.from_htk([tee])
