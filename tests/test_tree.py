"""Decision-tree state clustering: gains against dense recomputation from frames, recovery of a planted
partition, stopping rules, lookup of unseen contexts, serialisation, question generation."""

import json
import math

import numpy as np
import pytest
import torch

from torchlip.hmm.tree import (
    ClusterStats,
    Node,
    Question,
    Tree,
    articulatory_questions,
    build_tree,
    cluster_log_likelihood,
    question_membership,
    split_gains,
)
from torchlip.units.phones import get_phone_set

PHONES = get_phone_set("arpabet").names()  # 39 phones + "sil"
BILABIAL = {"P", "B", "M"}
VOWELS = set(get_phone_set("arpabet").names("vowel"))


@pytest.fixture(scope="module")
def questions():
    return articulatory_questions("phone", "arpabet")


def random_contexts(rng, n, left=None):
    """``n`` distinct triphone contexts; ``left`` (optional) a list of units to draw half the left units from."""
    out, seen = [], set()
    while len(out) < n:
        l = rng.choice(left) if left is not None and rng.random() < 0.5 else rng.choice(PHONES)
        c = (str(l), str(rng.choice(PHONES)), str(rng.choice(PHONES)))
        if c not in seen:
            seen.add(c)
            out.append(c)
    return out


def frames_for(rng, contexts, dim, mean_of, frames=(20, 60), scale=1.0):
    xs, st = [], []
    for i, c in enumerate(contexts):
        t = int(rng.integers(*frames))
        xs.append(mean_of(c) + scale * rng.standard_normal((t, dim)))
        st.append(np.full(t, i))
    return np.concatenate(xs), np.concatenate(st)


def stats_of(x, states, n, weights=None, voiced=None):
    """Statistics by plain numpy sums (independent of ClusterStats.from_frames)."""
    w = np.ones(len(x)) if weights is None else weights
    space = None
    if voiced is not None:
        space = np.zeros((n, 2))
        np.add.at(space[:, 0], states, w * voiced)
        np.add.at(space[:, 1], states, w * ~voiced)
        w = w * voiced
    occ = np.zeros(n)
    first = np.zeros((n, x.shape[1]))
    second = np.zeros((n, x.shape[1]))
    np.add.at(occ, states, w)
    np.add.at(first, states, w[:, None] * x)
    np.add.at(second, states, w[:, None] * x * x)
    t = lambda a: None if a is None else torch.from_numpy(a)
    return ClusterStats(t(occ), t(first), t(second), t(space))


def dense_ll(x, floor, weights=None):
    """Closed-form cluster log-likelihood from the frames themselves (weighted ML Gaussian, floored)."""
    w = np.ones(len(x)) if weights is None else weights
    g = w.sum()
    mu = (w[:, None] * x).sum(0) / g
    var = np.maximum((w[:, None] * (x - mu) ** 2).sum(0) / g, floor)
    return -0.5 * g * (x.shape[1] * (1 + math.log(2 * math.pi)) + np.log(var).sum())


def answers(questions, contexts):
    return np.array([[q.answer(c) for c in contexts] for q in questions])  # (Q, N), by Question.answer


def walk(tree, context):
    """Leaf of ``context`` by following the nodes with Question.answer."""
    i = 0
    while not tree.nodes[i].is_leaf:
        n = tree.nodes[i]
        i = n.yes if tree.questions[n.question].answer(context, tree.positions) else n.no
    return tree.nodes[i].leaf


def node_states(tree, contexts):
    """``node -> indices of the training contexts reaching it``."""
    out = {0: np.arange(len(contexts))}
    for i, n in enumerate(tree.nodes):
        if n.is_leaf:
            continue
        idx = out[i]
        a = np.array([tree.questions[n.question].answer(contexts[j], tree.positions) for j in idx], dtype=bool)
        out[n.yes], out[n.no] = idx[a], idx[~a]
    return out


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    contexts = random_contexts(rng, 120, left=sorted(BILABIAL))
    shift = {p: rng.standard_normal(3) for p in PHONES}
    x, st = frames_for(rng, contexts, 3, lambda c: shift[c[0]] + 0.5 * shift[c[1]])
    return contexts, x, st


# ------------------------------------------------------------------------------------------------- gains


@pytest.mark.slow
def test_gains_equal_brute_force_over_every_question(data, questions):
    contexts, x, st = data
    stats = stats_of(x, st, len(contexts))
    floor = np.full(3, 0.05)
    a = answers(questions, contexts)
    member = question_membership(questions, contexts)
    assert np.array_equal(member.numpy(), a)

    for subset in (np.arange(len(contexts)), np.flatnonzero(a[questions.index(
            next(q for q in questions if q.name == "C-Kind_Vowel"))])):
        in_node = np.isin(st, subset)
        parent = dense_ll(x[in_node], floor)
        brute = np.full(len(questions), -np.inf)
        for qi in range(len(questions)):
            yes_states = subset[a[qi, subset]]
            no_states = subset[~a[qi, subset]]
            if len(yes_states) == 0 or len(no_states) == 0:
                continue
            brute[qi] = (dense_ll(x[np.isin(st, yes_states)], floor) + dense_ll(x[np.isin(st, no_states)], floor)
                         - parent)
        got = split_gains(stats, member, torch.from_numpy(subset), variance_floor=torch.from_numpy(floor)).numpy()
        assert np.array_equal(np.isinf(got), np.isinf(brute))
        fin = np.isfinite(brute)
        assert fin.sum() > 50
        np.testing.assert_allclose(got[fin], brute[fin], rtol=1e-9, atol=1e-7)

    tree = build_tree(stats, contexts, questions, criterion="threshold", threshold=0.0, variance_floor=0.05)
    root = tree.nodes[0]
    brute_root = split_gains(stats, member, variance_floor=0.05).numpy()
    assert math.isclose(root.gain, brute_root.max(), rel_tol=1e-12)
    assert root.question == int(np.argmax(brute_root))


def test_gain_equals_log_likelihood_of_fitted_gaussians_on_frames(data, questions):
    """Sum over frames of gamma * log N(x; fitted mean, variance) for yes, no and parent."""
    contexts, x, st = data
    rng = np.random.default_rng(1)
    w = rng.uniform(0.1, 1.0, len(x))
    stats = stats_of(x, st, len(contexts), weights=w)

    def fitted(mask):
        ww, xx = w[mask], x[mask]
        mu = (ww[:, None] * xx).sum(0) / ww.sum()
        var = (ww[:, None] * (xx - mu) ** 2).sum(0) / ww.sum()
        logpdf = -0.5 * (np.log(2 * math.pi * var) + (xx - mu) ** 2 / var).sum(1)
        return (ww * logpdf).sum()

    q = next(q for q in questions if q.name == "L-Place_Bilabial")
    yes = np.array([q.answer(contexts[s]) for s in st])
    expected = fitted(yes) + fitted(~yes) - fitted(np.ones(len(x), dtype=bool))
    got = split_gains(stats, question_membership([q], contexts), variance_floor=0.0)
    assert expected > 10
    np.testing.assert_allclose(got.numpy(), [expected], rtol=1e-10)
    # The pooled likelihood itself.
    np.testing.assert_allclose(
        cluster_log_likelihood(stats.occupancy.sum(), stats.first.sum(0), stats.second.sum(0)).item(),
        fitted(np.ones(len(x), dtype=bool)), rtol=1e-12)


def test_variance_floor_enters_the_likelihood():
    occ = torch.tensor([4.0], dtype=torch.float64)
    first = torch.tensor([[4.0, 8.0]], dtype=torch.float64)  # mean (1, 2)
    second = torch.tensor([[4.0 * 1.01, 4.0 * 5.0]], dtype=torch.float64)  # variances (0.01, 1)
    ll = cluster_log_likelihood(occ, first, second, variance_floor=torch.tensor([0.5, 0.5], dtype=torch.float64))
    expected = -0.5 * 4 * (2 * (1 + math.log(2 * math.pi)) + math.log(0.5) + math.log(1.0))
    assert math.isclose(ll.item(), expected, rel_tol=1e-12)


def test_msd_space_weights_add_their_term(data, questions):
    contexts, x, st = data
    rng = np.random.default_rng(2)
    p_voiced = {c: rng.uniform(0.1, 0.9) for c in contexts}
    voiced = np.array([rng.random() < p_voiced[contexts[s]] for s in st])
    msd = stats_of(x, st, len(contexts), voiced=voiced)
    plain = ClusterStats(msd.occupancy, msd.first, msd.second)
    member = question_membership(questions, contexts)
    g_msd = split_gains(msd, member, variance_floor=0.0).numpy()
    g_plain = split_gains(plain, member, variance_floor=0.0).numpy()

    def space_ll(s):
        return sum(v * math.log(v / s.sum()) for v in s if v > 0)

    a = member.numpy()
    sp = msd.space.numpy()
    checked = 0
    for qi in range(len(questions)):
        if not np.isfinite(g_plain[qi]):
            continue
        term = space_ll(sp[a[qi]].sum(0)) + space_ll(sp[~a[qi]].sum(0)) - space_ll(sp.sum(0))
        assert math.isclose(g_msd[qi], g_plain[qi] + term, rel_tol=1e-9, abs_tol=1e-7)
        checked += 1
    assert checked > 50

    # Dense MSD log-likelihood from the frames: voiced frames log(w_v N(x)), unvoiced frames log w_u.
    def dense_msd(mask):
        v = voiced[mask]
        xx = x[mask][v]
        mu, var = xx.mean(0), xx.var(0)
        wv = v.mean()
        ll = (-0.5 * (np.log(2 * math.pi * var) + (xx - mu) ** 2 / var).sum(1)).sum() + len(xx) * math.log(wv)
        return ll + (~v).sum() * math.log(1 - wv)

    q = questions.index(next(q for q in questions if q.name == "C-Kind_Vowel"))
    yes = a[q][st]
    expected = dense_msd(yes) + dense_msd(~yes) - dense_msd(np.ones(len(x), dtype=bool))
    assert math.isclose(g_msd[q], expected, rel_tol=1e-10)


def test_msd_mdl_counts_one_more_parameter():
    """Two states: split when dL > f * (2 D + 1) / 2 * log(G), not at the 2 D rule."""
    occ = torch.tensor([30.0, 20.0], dtype=torch.float64)
    mu = torch.tensor([[0.0], [3.0]], dtype=torch.float64)
    stats = ClusterStats(occ, occ[:, None] * mu, occ[:, None] * (mu ** 2 + 1),
                         torch.tensor([[30.0, 10.0], [20.0, 40.0]], dtype=torch.float64))
    contexts = [("sil", "a", "sil"), ("sil", "b", "sil")]
    qs = [Question("C-a", "C", frozenset({"a"}))]
    g = split_gains(stats, question_membership(qs, contexts), variance_floor=0.01).item()
    scale = 0.5 * 3 * math.log(100.0)  # k = 2 D + 1 = 3, G_root = all frames = 100
    assert build_tree(stats, contexts, qs, mdl_factor=0.999 * g / scale, variance_floor=0.01).num_leaves == 2
    f = 1.001 * g / scale  # would split with k = 2 D = 2
    assert f * 0.5 * 2 * math.log(100.0) < g
    assert build_tree(stats, contexts, qs, mdl_factor=f, variance_floor=0.01).num_leaves == 1


# ------------------------------------------------------------------------------------------------- trees


def check_greedy(tree, stats, contexts, stop, min_occupancy=0.0, floor=0.05):
    """Every internal node splits by its best question with gain > stop; every leaf's best gain <= stop."""
    member = question_membership(tree.questions, contexts)
    reach = node_states(tree, contexts)
    for i, n in enumerate(tree.nodes):
        g = split_gains(stats, member, torch.from_numpy(reach[i]), variance_floor=floor,
                        min_occupancy=min_occupancy) if len(reach[i]) else torch.tensor([-math.inf])
        if n.is_leaf:
            assert g.max().item() <= stop
        else:
            assert n.gain > stop
            assert math.isclose(n.gain, g.max().item(), rel_tol=1e-9)
            assert math.isclose(g[n.question].item(), g.max().item(), rel_tol=1e-12)
        assert math.isclose(n.occupancy, stats.occupancy[reach[i]].sum().item(), rel_tol=1e-12)


@pytest.mark.slow
def test_recovers_planted_partition_and_stops(questions):
    rng = np.random.default_rng(3)
    contexts = random_contexts(rng, 400, left=sorted(BILABIAL))
    mean = lambda c: np.array([4.0 * (c[0] in BILABIAL), 4.0 * (c[1] in VOWELS), 0.0])
    x, st = frames_for(rng, contexts, 3, mean)
    stats = stats_of(x, st, len(contexts))
    tree = build_tree(stats, contexts, questions, variance_floor=0.05)
    assert tree.num_leaves == 4
    ids = tree.leaves(contexts).numpy()
    cell = np.array([2 * (c[0] in BILABIAL) + (c[1] in VOWELS) for c in contexts])
    found = {frozenset(np.flatnonzero(ids == l)) for l in range(tree.num_leaves)}
    truth = {frozenset(np.flatnonzero(cell == k)) for k in range(4)}
    assert found == truth
    check_greedy(tree, stats, contexts, stop=0.5 * 6 * math.log(stats.occupancy.sum().item()))


@pytest.mark.slow
def test_pure_noise_is_not_split(questions):
    rng = np.random.default_rng(4)
    contexts = random_contexts(rng, 300)
    x, st = frames_for(rng, contexts, 3, lambda c: np.zeros(3), frames=(80, 120))
    stats = stats_of(x, st, len(contexts))
    tree = build_tree(stats, contexts, questions, variance_floor=0.05)
    assert tree.num_leaves == 1 and tree.num_nodes == 1
    # Likelihood alone would split: the MDL rule is what stops it.
    assert split_gains(stats, question_membership(questions, contexts), variance_floor=0.05).max() > 0
    assert build_tree(stats, contexts, questions, criterion="threshold", threshold=0.0,
                      variance_floor=0.05).num_leaves > 10


@pytest.mark.slow
def test_threshold_criterion_and_min_occupancy(data, questions):
    contexts, x, st = data
    stats = stats_of(x, st, len(contexts))
    free = build_tree(stats, contexts, questions, criterion="threshold", threshold=5.0, variance_floor=0.05)
    check_greedy(free, stats, contexts, stop=5.0)
    occ = free.leaf_stats(stats, contexts).occupancy
    assert occ.min() < 150  # the constraint below binds
    tied = build_tree(stats, contexts, questions, criterion="threshold", threshold=5.0, min_occupancy=150.0,
                      variance_floor=0.05)
    check_greedy(tied, stats, contexts, stop=5.0, min_occupancy=150.0)
    assert tied.leaf_stats(stats, contexts).occupancy.min() >= 150
    assert 1 < tied.num_leaves < free.num_leaves
    # A larger threshold gives a smaller tree.
    assert build_tree(stats, contexts, questions, criterion="threshold", threshold=50.0,
                      variance_floor=0.05).num_leaves < free.num_leaves


@pytest.mark.slow
def test_leaf_stats_pool_the_states(data, questions):
    contexts, x, st = data
    stats = stats_of(x, st, len(contexts))
    tree = build_tree(stats, contexts, questions, criterion="threshold", threshold=20.0, variance_floor=0.05)
    pooled = tree.leaf_stats(stats, contexts)
    ids = tree.leaves(contexts).numpy()
    assert pooled.occupancy.shape == (tree.num_leaves,)
    for l in range(tree.num_leaves):
        frames = x[np.isin(st, np.flatnonzero(ids == l))]
        np.testing.assert_allclose(pooled.first[l].numpy() / pooled.occupancy[l].item(), frames.mean(0), rtol=1e-10)
        assert pooled.occupancy[l].item() == len(frames)


@pytest.mark.slow
def test_deterministic_and_leaf_lookup(data, questions):
    contexts, x, st = data
    stats = stats_of(x, st, len(contexts))
    a = build_tree(stats, contexts, questions, criterion="threshold", threshold=10.0, variance_floor=0.05)
    b = build_tree(stats, contexts, questions, criterion="threshold", threshold=10.0, variance_floor=0.05)
    assert a.to_dict() == b.to_dict()
    assert a.num_leaves > 3
    assert a.leaves(contexts).tolist() == [walk(a, c) for c in contexts]
    assert a.leaves(contexts).dtype == torch.long


@pytest.mark.slow
def test_unseen_and_unknown_contexts(data, questions):
    contexts, x, st = data
    stats = stats_of(x, st, len(contexts))
    tree = build_tree(stats, contexts, questions, criterion="threshold", threshold=10.0, variance_floor=0.05)
    seen = set(contexts)
    unseen = [c for c in [("ZH", "OY", "NG"), ("sil", "UH", "sil"), ("NG", "NG", "NG"), ("W", "ZH", "OY")]
              if c not in seen]
    assert unseen
    assert [tree.leaf(c) for c in unseen] == [walk(tree, c) for c in unseen]
    # Unknown unit names answer "no" everywhere: the all-"no" path from the root.
    odd = ("xyz", "not-a-unit", "")
    assert not any(q.answer(odd) for q in questions)
    i = 0
    while not tree.nodes[i].is_leaf:
        i = tree.nodes[i].no
    assert tree.leaf(odd) == tree.nodes[i].leaf
    assert 0 <= tree.leaf(odd) < tree.num_leaves


@pytest.mark.slow
def test_dict_round_trip(data, questions):
    contexts, x, st = data
    stats = stats_of(x, st, len(contexts))
    tree = build_tree(stats, contexts, questions, criterion="threshold", threshold=10.0, variance_floor=0.05)
    text = json.dumps(tree.to_dict())
    back = Tree.from_dict(json.loads(text))
    probe = contexts + [("ZH", "OY", "NG"), ("q", "r", "s")]
    assert torch.equal(back.leaves(probe), tree.leaves(probe))
    assert back.to_dict() == tree.to_dict()
    assert back.describe() == tree.describe()
    dump = tree.describe()
    used = tree.questions[tree.nodes[0].question].name
    assert f'QS "{used}"' in dump and f'"leaf_{tree.num_leaves - 1}"' in dump
    assert dump.count("no:") == tree.num_nodes - tree.num_leaves


def test_msd_tree_and_zero_voiced_states():
    """MSD stats with fully unvoiced states still build, and space weights alone can drive a split."""
    occ = torch.tensor([0.0, 0.0, 50.0, 50.0], dtype=torch.float64)
    first = torch.zeros(4, 1, dtype=torch.float64)
    first[2:] = 50.0
    second = first.clone() * 1.0 + occ[:, None] * 0.5
    space = torch.tensor([[0.0, 80.0], [0.0, 70.0], [50.0, 0.0], [50.0, 1.0]], dtype=torch.float64)
    stats = ClusterStats(occ, first, second, space)
    contexts = [("sil", u, "sil") for u in "abcd"]
    qs = [Question("C-ab", "C", frozenset("ab")), Question("C-a", "C", frozenset("a"))]
    tree = build_tree(stats, contexts, qs, variance_floor=0.01)
    assert tree.num_leaves == 2
    assert tree.questions[tree.nodes[0].question].name == "C-ab"
    assert tree.leaves(contexts).tolist() in ([0, 0, 1, 1], [1, 1, 0, 0])


# ------------------------------------------------------------------------------------------------- questions


def check_question_list(qs, units, positions=("L", "C", "R")):
    keys = [(q.position, q.units) for q in qs]
    assert len(set(keys)) == len(keys)
    assert len({q.name for q in qs}) == len(qs)
    universe = frozenset(units)
    for q in qs:
        assert q.units and q.units != universe and q.units <= universe
        assert q.name.startswith(q.position + "-")
    for p in positions:
        for u in units:
            assert (p, frozenset({u})) in keys


def test_articulatory_questions_evis_sampa():
    qs = articulatory_questions("eVis", "sampa-de")
    units = {u for q in qs for u in q.units}
    from torchlip.units.visemes import get_inventory

    evis = get_inventory("eVis")
    members = {evis.rule(p) for p in get_phone_set("sampa-de") if not p.is_silence}
    assert units == members | {"sil"}
    assert "C_dental" not in units  # German has no dental fricatives: the class has no member
    check_question_list(qs, units)
    assert qs == articulatory_questions("eVis", "sampa-de")
    by = {q.name: q.units for q in qs}
    assert by["C-sil"] == {"sil"}
    assert by["L-Place_Bilabial"] == {"C_bilabial"}
    # C_labiodental = f v pf: some member voiced, not all.
    assert "C_labiodental" in by["C-Voiced"] and "C_labiodental" not in by["C-All_Voiced"]
    assert {"D_aI", "D_aU", "V_open", "V_round", "V_mid", "V_spread"} <= by["R-Kind_Vowel"]
    assert "C_bilabial" not in by["R-Kind_Vowel"] and "sil" not in by["R-Kind_Consonant"]
    # Without a silence unit, silence phones stay in their viseme class (C_bilabial for eVis).
    qs0 = articulatory_questions("eVis", "sampa-de", silence="")
    by0 = {q.name: q.units for q in qs0}
    assert by0["C-Silence"] == {"C_bilabial"}
    assert "sil" not in {u for q in qs0 for u in q.units}
    check_question_list(qs0, members)


def test_articulatory_questions_phone_arpabet():
    qs = articulatory_questions("phone", "arpabet", positions=("LL", "L", "C", "R", "RR"))
    check_question_list(qs, PHONES, positions=("LL", "L", "C", "R", "RR"))
    by = {q.name: q.units for q in qs}
    assert by["LL-Place_Bilabial"] == BILABIAL
    assert by["C-Kind_Vowel"] == VOWELS
    assert by["R-Rounded"] == {"AO", "OW", "OY", "UH", "UW", "R", "SH", "ZH", "CH", "JH", "W"}
    assert not any(n.startswith("C-All_") for n in by)  # one phone per unit: "all" equals "some"
    assert [q.name for q in qs] == [q.name for q in articulatory_questions("phone", "arpabet",
                                                                           positions=("LL", "L", "C", "R", "RR"))]


def test_questions_for_given_units_and_groups():
    qs = articulatory_questions(None, units=["u1", "u2", "u3", "sil"], groups={"Closed": ["u1", "sil"]})
    assert [q.name for q in qs if q.position == "C"] == ["C-sil", "C-u1", "C-u2", "C-u3", "C-Closed"]
    check_question_list(qs, ["u1", "u2", "u3", "sil"])
    mixed = articulatory_questions("eVis", "sampa-de", units=["C_bilabial", "V_open", "k1", "sil"])
    by = {q.name: q.units for q in mixed if q.position == "L"}
    assert by["L-Kind_Vowel"] == {"V_open"} and by["L-k1"] == {"k1"}
    assert all("k1" not in s or len(s) == 1 for s in by.values())


# ------------------------------------------------------------------------------------------------- errors


def test_bad_input_errors(data, questions):
    contexts, x, st = data
    stats = stats_of(x, st, len(contexts))
    z = torch.zeros
    with pytest.raises(ValueError, match="second"):
        ClusterStats(z(3, dtype=torch.float64), z(3, 2, dtype=torch.float64), z(3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="first"):
        ClusterStats(z(4, dtype=torch.float64), z(3, 2, dtype=torch.float64), z(3, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="space"):
        ClusterStats(z(3, dtype=torch.float64), z(3, 2, dtype=torch.float64), z(3, 2, dtype=torch.float64),
                     z(3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="occupancy"):
        ClusterStats(-torch.ones(3, dtype=torch.float64), z(3, 2, dtype=torch.float64), z(3, 2, dtype=torch.float64))
    empty = ClusterStats(z(0, dtype=torch.float64), z(0, 2, dtype=torch.float64), z(0, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="stats"):
        build_tree(empty, [], questions)
    zero = ClusterStats(z(2, dtype=torch.float64), z(2, 2, dtype=torch.float64), z(2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="stats"):
        build_tree(zero, contexts[:2], questions)
    with pytest.raises(ValueError, match="criterion"):
        build_tree(stats, contexts, questions, criterion="bic")
    with pytest.raises(ValueError, match="contexts"):
        build_tree(stats, contexts[:-1], questions)
    with pytest.raises(ValueError, match="contexts"):
        build_tree(stats, [c[:2] for c in contexts], questions)
    with pytest.raises(ValueError, match="min_occupancy"):
        build_tree(stats, contexts, questions, min_occupancy=-1.0)
    with pytest.raises(ValueError, match="variance_floor"):
        build_tree(stats, contexts, questions, variance_floor=torch.ones(2))
    with pytest.raises(ValueError, match="questions"):
        build_tree(stats, contexts, [Question("X-a", "X", frozenset({"a"}))])
    with pytest.raises(ValueError, match="units"):
        Question("C-a", "C", "a")
    with pytest.raises(ValueError, match="membership"):
        split_gains(stats, torch.zeros(3, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="unknown inventory"):
        articulatory_questions("noVis", "arpabet")
    with pytest.raises(ValueError, match="groups"):
        articulatory_questions(None, units=["a", "b"], groups={"G": ["a", "zz"]})
    with pytest.raises(ValueError, match="nodes"):
        Tree([], [Node(leaf=1)])
    with pytest.raises(ValueError, match="nodes"):
        Tree(questions[:1], [Node(question=0, yes=1, no=1), Node(leaf=0)])
    with pytest.raises(ValueError, match="d"):
        Tree.from_dict({"positions": ["L", "C", "R"], "questions": [], "nodes": [{"yes": 1}]})
