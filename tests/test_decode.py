"""Unit-loop Viterbi decoding with a bigram: brute-force oracles, forced-alignment rescoring, properties."""

import itertools
import math

import pytest
import torch

from torchlip.functional.decode import Decoded, unit_loop_viterbi
from torchlip.lm import bigram_matrix
from torchlip.functional.hmm import viterbi
from torchlip.hmm.topology import HMMSet
from torchlip.lm import BigramLM

NEG = float("-inf")


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def random_set(gen, num_states, max_skip=1, entry_width=1):
    """An HMMSet with random transition and entry probabilities on its topology."""
    hs = HMMSet(num_states, max_skip=max_skip, entry_width=entry_width, dtype=torch.float64)
    P = torch.rand(hs.log_transitions.shape, generator=gen, dtype=torch.float64) + 0.05
    P = P * hs.transition_mask
    P = P / P.sum(-1, keepdim=True)
    e = (torch.rand(hs.num_states, generator=gen, dtype=torch.float64) + 0.05) * hs.entry_mask
    e = e / torch.zeros(hs.num_units, dtype=torch.float64).index_add_(0, hs.state_unit, e)[hs.state_unit]
    hs.set_transitions(P, e)
    return hs


def random_bigram(gen, U, forbid=0.0):
    """Normalised natural-log bigram ``(U + 1, U + 1)``, some transitions forbidden (``-inf``)."""
    x = torch.randn(U + 1, U + 1, generator=gen, dtype=torch.float64)
    x[U, U] = NEG
    drop = torch.rand(U + 1, U + 1, generator=gen) < forbid
    drop[:, U] = False  # every unit may end the sentence
    drop[U, 0] = False  # the sentence may start with unit 0
    x = torch.where(drop, torch.full_like(x, NEG), x)
    return torch.log_softmax(x, -1)


def decode(hs, em, lb, lengths=None, **kw):
    return unit_loop_viterbi(
        em, hs.log_transitions.detach(), hs.log_entry.detach(), hs.unit_offset, hs.unit_num_states, lb, lengths,
        entry_width=hs.entry_width, **kw,
    )


def lm_terms(units, lb, lm_scale, insertion_penalty):
    """``sum_i [s log P(u_i | u_{i-1}) + p] + s log P(</s> | u_n)`` with ``u_0 = <s>`` (``lb``: nested lists or a tensor)."""
    U = len(lb) - 1
    seq = [U] + list(units) + [U]
    total = 0.0
    for a, b in zip(seq[:-1], seq[1:]):
        lp = float(lb[a][b])
        total += NEG if lp == NEG else lm_scale * lp
    return total + insertion_penalty * len(units)


class Loop:
    """The unit loop's parameters as Python lists (for fast scoring of many hypotheses)."""

    def __init__(self, hs):
        self.A = hs.log_transitions.detach().tolist()
        self.entry = hs.log_entry.detach().tolist()
        self.E = hs.unit_num_states.tolist()
        self.off = hs.unit_offset.tolist()
        self.K = hs.band_width
        self.ew = hs.entry_width


def hypothesis_score(hs, em, lb, units, starts, path, lm_scale=1.0, insertion_penalty=0.0):
    """The score of one hypothesis by the formula: acoustics + entry/within/exit transitions + LM terms.

    ``hs``: an HMMSet or a :class:`Loop`; ``em (L, N)`` (tensor or nested lists); ``units``/``starts`` the
    segmentation; ``path`` global state ids per frame. Raises ``AssertionError`` when the hypothesis is not
    a path of the unit loop.
    """
    net = hs if isinstance(hs, Loop) else Loop(hs)
    em = em.tolist() if isinstance(em, torch.Tensor) else em
    lb = lb.tolist() if isinstance(lb, torch.Tensor) else lb
    A, entry, E, off, K, ew = net.A, net.entry, net.E, net.off, net.K, net.ew
    L = len(em)
    assert len(path) == L and len(units) == len(starts) >= 1 and starts[0] == 0
    ends = list(starts[1:]) + [L]
    total = sum(em[t][path[t]] for t in range(L))
    for u, s, e in zip(units, starts, ends):
        assert s < e
        pos = [path[t] - off[u] for t in range(s, e)]
        assert all(0 <= p < E[u] for p in pos)
        assert pos[0] < ew
        total += entry[path[s]]
        for a, b in zip(pos[:-1], pos[1:]):
            assert 0 <= b - a < K and b < E[u]
            total += A[off[u] + a][b - a]
        assert E[u] - pos[-1] < K
        total += A[off[u] + pos[-1]][E[u] - pos[-1]]
    return total + lm_terms(units, lb, lm_scale, insertion_penalty)


def all_hypotheses(hs, L):
    """Every (units, starts, path) of the unit loop over ``L`` frames, by explicit enumeration."""
    E, off, K, ew = hs.unit_num_states.tolist(), hs.unit_offset.tolist(), hs.band_width, hs.entry_width
    U = len(E)
    out = []
    units, starts, path = [], [], []

    def rec(t, u, p):
        # state (u, p) at frame t is on the path
        can_exit = E[u] - p < K
        if t == L - 1:
            if can_exit:
                out.append((list(units), list(starts), list(path)))
            return
        for k in range(K):
            if p + k < E[u]:
                path.append(off[u] + p + k)
                rec(t + 1, u, p + k)
                path.pop()
        if can_exit:
            for v in range(U):
                for j in range(min(ew, E[v])):
                    units.append(v), starts.append(t + 1), path.append(off[v] + j)
                    rec(t + 1, v, j)
                    units.pop(), starts.pop(), path.pop()

    for v in range(U):
        for j in range(min(ew, E[v])):
            units.append(v), starts.append(0), path.append(off[v] + j)
            rec(0, v, j)
            units.pop(), starts.pop(), path.pop()
    return out


def check_consistent(d: Decoded, b, L, T):
    units, starts, ends = d.units[b], d.starts[b], d.ends[b]
    assert len(units) == len(starts) == len(ends)
    assert (d.state_paths[b, L:] == -1).all()
    if len(units):
        assert starts[0] == 0 and ends[-1] == L
        assert all(e == s for e, s in zip(ends[:-1], starts[1:]))
        assert all(s < e for s, e in zip(starts, ends))
    assert d.state_paths.shape[1] == T


# ----------------------------------------------------------------------------------------------
# brute force
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("entry_width", [1, 2])
@pytest.mark.parametrize("lm_scale,insertion_penalty", [(1.0, 0.0), (2.5, -1.5), (0.5, 3.0), (0.0, -0.7)])
@pytest.mark.slow
def test_matches_brute_force(entry_width, lm_scale, insertion_penalty):
    gen = torch.Generator().manual_seed(entry_width * 1000 + int(lm_scale * 10) + int(insertion_penalty * 7))
    T = 7 if entry_width == 1 else 6  # entry_width 2 has many more hypotheses
    checked_finite = 0
    for trial in range(4):
        num_states = torch.randint(1, 4, (3,), generator=gen).tolist()
        hs = random_set(gen, num_states, max_skip=1, entry_width=entry_width)
        net = Loop(hs)
        lb = random_bigram(gen, 3, forbid=0.25)
        lengths = torch.randint(1, T + 1, (3,), generator=gen)
        lengths[0] = T
        em = 2.0 * torch.randn(3, T, hs.num_states, generator=gen, dtype=torch.float64)
        em[torch.rand(em.shape, generator=gen) < 0.1] = NEG
        d = decode(hs, em, lb, lengths, lm_scale=lm_scale, insertion_penalty=insertion_penalty)
        hyps_of = {}
        for b in range(3):
            L = int(lengths[b])
            hyps = hyps_of.setdefault(L, all_hypotheses(hs, L))
            rows, lbl = em[b, :L].tolist(), lb.tolist()
            scores = [hypothesis_score(net, rows, lbl, u, s, p, lm_scale, insertion_penalty) for u, s, p in hyps]
            best = max(scores) if scores else NEG
            check_consistent(d, b, L, T)
            got = float(d.scores[b])
            if best == NEG:
                assert got == NEG and d.units[b] == [] and (d.state_paths[b] == -1).all()
                continue
            checked_finite += 1
            assert got == pytest.approx(best, abs=1e-9)
            path = d.state_paths[b, :L].tolist()
            mine = hypothesis_score(net, rows, lbl, d.units[b], d.starts[b], path, lm_scale, insertion_penalty)
            assert mine == pytest.approx(got, abs=1e-9)
            assert (d.units[b], d.starts[b], path) in hyps
    assert checked_finite >= 6


def test_brute_force_single_state_units_repeat():
    """One-state units: a repeated unit and a self-loop give the same state path; the segments tell them apart."""
    gen = torch.Generator().manual_seed(5)
    hs = random_set(gen, [1, 1], max_skip=0)
    for seed in range(10):
        g = torch.Generator().manual_seed(seed)
        lb = random_bigram(g, 2)
        em = torch.randn(1, 5, 2, generator=g, dtype=torch.float64)
        for ip in (-4.0, 0.0, 4.0):
            d = decode(hs, em, lb, insertion_penalty=ip)
            hyps = all_hypotheses(hs, 5)
            best = max(hypothesis_score(hs, em[0], lb, u, s, p, 1.0, ip) for u, s, p in hyps)
            assert float(d.scores[0]) == pytest.approx(best, abs=1e-9)
            mine = hypothesis_score(hs, em[0], lb, d.units[0], d.starts[0], d.state_paths[0].tolist(), 1.0, ip)
            assert mine == pytest.approx(best, abs=1e-9)


def test_no_path():
    hs = random_set(torch.Generator().manual_seed(0), [3, 2], max_skip=0)
    lb = random_bigram(torch.Generator().manual_seed(1), 2)
    em = torch.zeros(2, 2, hs.num_states, dtype=torch.float64)
    d = decode(hs, em, lb, torch.tensor([1, 2]))
    assert float(d.scores[0]) == NEG and d.units[0] == [] and d.starts[0] == [] and d.ends[0] == []
    assert (d.state_paths[0] == -1).all()
    assert d.units[1] == [1] and d.state_paths[1].tolist() == [3, 4]
    # the only unit that fits may not end the sentence
    lb2 = lb.clone()
    lb2[1, 2] = NEG
    d2 = decode(hs, em, lb2)
    assert float(d2.scores[0]) == NEG and d2.units[0] == [] and (d2.state_paths == -1).all()


# ----------------------------------------------------------------------------------------------
# forced alignment of the decoded sequence
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("entry_width", [1, 2])
def test_rescoring_with_forced_alignment(entry_width):
    gen = torch.Generator().manual_seed(10 + entry_width)
    for trial in range(4):
        hs = random_set(gen, torch.randint(2, 5, (6,), generator=gen).tolist(), max_skip=1, entry_width=entry_width)
        lb = random_bigram(gen, 6, forbid=0.2)
        T = 120
        em = 1.5 * torch.randn(1, T, hs.num_states, generator=gen, dtype=torch.float64)
        lm_scale, ip = 1.7, -2.0
        d = decode(hs, em, lb, lm_scale=lm_scale, insertion_penalty=ip)
        units = d.units[0]
        assert len(units) >= 2
        comp = hs.composite(torch.tensor([units]))
        em_c = em[:, :, comp.states[0]]
        vit = viterbi(em_c, comp.log_transitions, comp.log_initial, log_final=comp.log_final, banded=True)
        acoustic = float(d.scores[0]) - lm_terms(units, lb, lm_scale, ip)
        assert float(vit.best_log_likelihood[0]) == pytest.approx(acoustic, abs=1e-8)
        assert torch.equal(comp.states[0][vit.paths[0]], d.state_paths[0])
        # the decoder's own hypothesis scores what it reports
        mine = hypothesis_score(hs, em[0], lb, units, d.starts[0], d.state_paths[0].tolist(), lm_scale, ip)
        assert mine == pytest.approx(float(d.scores[0]), abs=1e-8)


def test_bigram_matrix_from_language_model():
    names = ["a", "b", "c", "d"]
    train = [["a", "b", "c"], ["b", "b", "a"], ["c", "a"], ["a", "c", "d", "b"], ["d"]]
    lm = BigramLM.fit(train)
    M = bigram_matrix(lm, names)
    assert M.shape == (5, 5) and M.dtype == torch.float64
    for i, h in enumerate(names + ["<s>"]):
        for j, v in enumerate(names + ["</s>"]):
            if i == 4 and j == 4:
                assert M[i, j] == NEG
            else:
                assert float(M[i, j]) == pytest.approx(lm.log_prob(h, v), abs=1e-12)
    # each history's distribution over the vocabulary sums to one
    assert torch.allclose(torch.logsumexp(M[:4], -1), torch.zeros(4, dtype=torch.float64), atol=1e-9)
    start = torch.cat([M[4, :4], torch.tensor([lm.log_prob("<s>", "</s>")], dtype=torch.float64)])
    assert float(torch.logsumexp(start, -1)) == pytest.approx(0.0, abs=1e-9)  # the empty sentence is dropped
    # decoding with it: score = forced alignment + lm_scale * lm.score + penalties
    gen = torch.Generator().manual_seed(3)
    hs = random_set(gen, [3, 3, 2, 4], max_skip=1)
    em = torch.randn(1, 60, hs.num_states, generator=gen, dtype=torch.float64)
    d = decode(hs, em, M, lm_scale=3.0, insertion_penalty=-1.0)
    units = d.units[0]
    comp = hs.composite(torch.tensor([units]))
    vit = viterbi(em[:, :, comp.states[0]], comp.log_transitions, comp.log_initial, log_final=comp.log_final,
                  banded=True)
    expect = float(vit.best_log_likelihood[0]) + 3.0 * lm.score([names[u] for u in units]) - len(units)
    assert float(d.scores[0]) == pytest.approx(expect, abs=1e-8)
    with pytest.raises(ValueError, match="unit_names"):
        bigram_matrix(lm, ["a", "zz"])
    with pytest.raises(ValueError, match="unit_names"):
        bigram_matrix(lm, ["a", "</s>"])
    with pytest.raises(ValueError, match="unit_names"):
        bigram_matrix(lm, ["a", "a"])
    with pytest.raises(ValueError, match="lm"):
        bigram_matrix({"a": 0.0}, ["a"])


# ----------------------------------------------------------------------------------------------
# properties
# ----------------------------------------------------------------------------------------------


def separated_data(gen, U=8, E=5, n_units=12, dim=12, noise=0.3):
    """Gaussian emissions with well-separated state means along a random true hypothesis."""
    hs = HMMSet([E] * U, max_skip=0, dtype=torch.float64)
    means = 4.0 * torch.randn(hs.num_states, dim, generator=gen, dtype=torch.float64)
    units = torch.randint(0, U, (n_units,), generator=gen).tolist()
    path, starts = [], []
    for u in units:
        starts.append(len(path))
        for p in range(E):
            path += [u * E + p] * int(torch.randint(1, 5, (1,), generator=gen))
    obs = means[path] + noise * torch.randn(len(path), dim, generator=gen, dtype=torch.float64)
    em = -0.5 * ((obs[:, None, :] - means[None, :, :]) ** 2).sum(-1)
    return hs, em[None], units, starts, path


def test_recovers_true_sequence():
    for seed in range(3):
        gen = torch.Generator().manual_seed(seed)
        hs, em, units, starts, path = separated_data(gen)
        lb = torch.log(torch.full((9, 9), 1.0 / 9, dtype=torch.float64))
        d = decode(hs, em, lb)
        assert d.units[0] == units
        assert d.starts[0] == starts
        assert d.state_paths[0].tolist() == path


def test_insertion_penalty_never_adds_units():
    """A stronger penalty (more negative ``insertion_penalty``) never yields more units."""
    for seed in range(3):
        gen = torch.Generator().manual_seed(7 + seed)
        hs, em, _, _, _ = separated_data(gen, noise=3.0)
        em = 0.01 * em  # acoustics weak enough for the penalty to matter
        lb = random_bigram(gen, 8)
        penalties = [40.0, 10.0, 3.0, 1.0, 0.0, -1.0, -3.0, -10.0, -40.0]
        counts = [len(decode(hs, em, lb, insertion_penalty=p).units[0]) for p in penalties]
        assert counts == sorted(counts, reverse=True)
        assert counts[0] > 12 > counts[-1]


@pytest.mark.slow
def test_ragged_batch_equals_one_by_one():
    gen = torch.Generator().manual_seed(11)
    hs = random_set(gen, [2, 3, 4, 3, 5, 2], max_skip=1, entry_width=2)
    lb = random_bigram(gen, 6, forbid=0.2)
    T = 3000  # long enough for the threaded kernel
    lengths = torch.tensor([3000, 17, 2500, 1])
    em = torch.randn(4, T, hs.num_states, generator=gen, dtype=torch.float64)
    em[1, 17:] = float("nan")  # padding is never read
    d = decode(hs, em, lb, lengths, lm_scale=1.3, insertion_penalty=-0.5)
    for b in range(4):
        L = int(lengths[b])
        one = decode(hs, em[b : b + 1, :L], lb, lm_scale=1.3, insertion_penalty=-0.5)
        assert float(one.scores[0]) == float(d.scores[b])
        assert one.units[0] == d.units[b] and one.starts[0] == d.starts[b] and one.ends[0] == d.ends[b]
        assert torch.equal(one.state_paths[0], d.state_paths[b, :L])
        check_consistent(d, b, L, T)


def test_float32_equals_float64():
    gen = torch.Generator().manual_seed(12)
    hs = random_set(gen, [3, 3, 4, 2], max_skip=1)
    lb = random_bigram(gen, 4)
    em32 = torch.randn(2, 200, hs.num_states, generator=gen).float()
    d32 = decode(hs, em32, lb.float(), torch.tensor([200, 150]))
    d64 = decode(hs, em32.double(), lb, torch.tensor([200, 150]))
    assert d32.scores.dtype == torch.float64
    assert torch.equal(d32.state_paths, d64.state_paths) and d32.units == d64.units
    assert torch.allclose(d32.scores, d64.scores, rtol=0, atol=1e-4)


def test_beam():
    gen = torch.Generator().manual_seed(13)
    hs, em, units, _, _ = separated_data(gen, noise=1.0)
    lb = random_bigram(gen, 8)
    exact = decode(hs, em, lb)
    wide = decode(hs, em, lb, beam=1e6)
    assert torch.equal(wide.scores, exact.scores) and wide.units == exact.units
    narrow = decode(hs, em, lb, beam=5.0)
    assert float(narrow.scores[0]) <= float(exact.scores[0])
    if math.isfinite(float(narrow.scores[0])):
        mine = hypothesis_score(hs, em[0], lb, narrow.units[0], narrow.starts[0], narrow.state_paths[0].tolist())
        assert mine == pytest.approx(float(narrow.scores[0]), abs=1e-8)


# ----------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------


def _good():
    hs = random_set(torch.Generator().manual_seed(0), [2, 3], max_skip=1)
    return dict(
        log_emissions=torch.zeros(2, 6, 5, dtype=torch.float64),
        log_transitions=hs.log_transitions.detach(),
        log_entry=hs.log_entry.detach(),
        unit_offset=hs.unit_offset,
        unit_num_states=hs.unit_num_states,
        log_bigram=torch.zeros(3, 3, dtype=torch.float64),
    )


@pytest.mark.parametrize(
    "name,value",
    [
        ("log_emissions", torch.zeros(2, 6, 4)),
        ("log_emissions", torch.zeros(6, 5)),
        ("log_emissions", torch.zeros(2, 6, 5, dtype=torch.long)),
        ("log_emissions", torch.full((2, 6, 5), float("nan"))),
        ("log_emissions", torch.full((2, 6, 5), float("inf"))),
        ("log_transitions", torch.zeros(5, 3, dtype=torch.long)),
        ("log_transitions", torch.zeros(4, 3)),
        ("log_transitions", torch.full((5, 3), float("nan"))),
        ("log_entry", torch.zeros(4)),
        ("unit_offset", torch.tensor([0, 3])),
        ("unit_offset", torch.tensor([0.0, 2.0])),
        ("unit_num_states", torch.tensor([2, 2])),
        ("unit_num_states", torch.tensor([0, 5])),
        ("log_bigram", torch.zeros(2, 2)),
        ("log_bigram", torch.full((3, 3), float("nan"))),
        ("lengths", torch.tensor([6, 0])),
        ("lengths", torch.tensor([6, 7])),
        ("lengths", torch.tensor([6.0, 2.0])),
        ("lm_scale", -1.0),
        ("lm_scale", float("inf")),
        ("insertion_penalty", float("nan")),
        ("entry_width", 0),
        ("beam", 0.0),
        ("beam", -3.0),
    ],
)
def test_bad_input_names_the_argument(name, value):
    kw = _good()
    kw[name] = value
    with pytest.raises(ValueError, match=name):
        unit_loop_viterbi(**kw)


def test_good_input_decodes():
    d = unit_loop_viterbi(**_good())
    assert torch.isfinite(d.scores).all() and (d.state_paths >= 0).all()
