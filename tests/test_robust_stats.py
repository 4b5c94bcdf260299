"""The statistics stages on the statistics of real data: degenerate counts, unseen units, empty states, leaves
and components, constant feature columns and long lip-sensor dropouts. Training must finish with finite
parameters; recognition and synthesis must not produce NaN."""

from __future__ import annotations

import math
from collections import Counter

import pytest
import torch

from torchlip.hmm import (GaussianMixturePool, HMMSet, MSDPool, MultiStreamHMM, accumulate, flat_start, herest,
                          split_mixtures, update)
from torchlip.hmm.emissions import MIN_VARIANCE
from torchlip.hmm.stats import zero_stats
from torchlip.hmm.tree import ClusterStats, Question, build_tree, cluster_log_likelihood, split_gains
from torchlip.lm import EOS, BigramLM

D64 = torch.float64
LOG_2PI = math.log(2 * math.pi)


def _sums_to_one(lm: BigramLM, history: str) -> float:
    return sum(10 ** lm.log10_prob(history, v) for v in lm.vocabulary)


# -- 1. the bigram discount ----------------------------------------------------------------------------------


def test_lm_discount_falls_back_when_every_bigram_is_seen_once():
    # bigrams <s> a, a b, b </s>, <s> b, b a, a </s>: n1 = 6, n2 = 0, so n1 / (n1 + 2 n2) = 1 (was an error)
    lm = BigramLM.fit([["a", "b"], ["b", "a"]])
    # every unit seen, unigrams a, b, </s> twice each: P(v) = 1/3; d = 0.5, c(<s>) = 2, N1+(<s> .) = 2:
    # P(a | <s>) = (1 - 0.5) / 2 + alpha P(a), alpha = 0.5 * 2 / 2  ->  1/4 + 1/6;  P(</s> | <s>) = alpha / 3
    assert lm.log10_prob("<s>", "a") == pytest.approx(math.log10(5 / 12), abs=1e-12)
    assert lm.log10_prob("<s>", EOS) == pytest.approx(math.log10(1 / 6), abs=1e-12)
    for h in ("<s>", "a", "b"):
        assert _sums_to_one(lm, h) == pytest.approx(1.0, abs=1e-12)
    # a one-utterance corpus (every count 1) trains too
    tiny = BigramLM.fit([["a"]], vocabulary=["a", "b"])
    assert all(math.isfinite(tiny.log10_prob(h, v)) for h in ("<s>", "a", "b") for v in tiny.vocabulary)


def test_lm_discount_falls_back_without_singletons_and_unseen_units_keep_mass():
    # every count is 2 (n1 = 0): d1 = 0 gave the unseen unit c probability 0 and log10(0) raised
    lm = BigramLM.fit([["a", "b"], ["a", "b"]], vocabulary=["a", "b", "c"])
    # unigrams: N = 6, V = {a, b, c, </s>}, d1 = 0.5, N1+ = 3: P(a) = 1.5 / 6 + 0.5 * 3 / 6 / 4, P(c) = 1/16
    assert lm.unigram["a"] == pytest.approx(math.log10(0.3125), abs=1e-12)
    assert lm.unigram["c"] == pytest.approx(math.log10(0.0625), abs=1e-12)
    # bigram a b (count 2, c(a) = 2, d = 0.5): 1.5 / 2 + 0.25 * P(b); the unseen a c backs off to alpha P(c)
    assert lm.log10_prob("a", "b") == pytest.approx(math.log10(0.75 + 0.25 * 0.3125), abs=1e-12)
    assert lm.log10_prob("a", "c") == pytest.approx(math.log10(0.25 * 0.0625), abs=1e-12)
    for h in ("<s>", "a", "b", "c"):
        assert _sums_to_one(lm, h) == pytest.approx(1.0, abs=1e-12)
    # an estimate inside (0, 1) is used as before: n1 = 2, n2 = 1 -> 2 / 4
    assert BigramLM._discount(Counter({"x": 1, "y": 1, "z": 2})) == 0.5
    assert BigramLM._discount(Counter({"x": 1, "y": 2, "z": 2})) == pytest.approx(0.2)
    # a configured discount outside [0, 1) stays a configuration error
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="discount: must lie in"):
            BigramLM.fit([["a", "b"]], discount=bad)


# -- 2., 4. and 7. on the recipe: unseen units, empty leaves, lip-sensor dropouts -----------------------------


@pytest.fixture(scope="module")
def dropout_system(tmp_path_factory):
    """A tiny phone-inventory system on 3 utterances (most of the 48 units never occur), with the lip stream
    all-NaN for one whole utterance, for the first half of another and for every frame of one unit, and
    clustering that splits off contexts with zero occupancy (min_occupancy 0, threshold below 0)."""
    from torchlip.config import config_from_dict
    from torchlip.system import Trainer

    tmp = tmp_path_factory.mktemp("robust")
    cfg = config_from_dict({
        "corpus": {"root": "demo", "test_glob": ["vtl014?"], "max_utterances": 3},
        "features": {"cache": str(tmp / "cache")},
        "units": {"inventory": "phone"},
        "training": {"init_iterations": 1, "embedded_iterations": 1, "tied_iterations": 1, "mixup_iterations": 1},
        "model": {"max_skip": 0, "mixtures": {"speech": 2, "lf0": 1, "lips": 1},
                  "recognition_mixtures": {"speech": 2, "lf0": 1}},
        "recognition": {"engine": "hmm"},
        "clustering": {"criterion": "threshold", "threshold": -1.0, "min_occupancy": 0.0},
    })

    class DropoutTrainer(Trainer):
        def prepare(self):
            super().prepare()
            nan = float("nan")
            self.items[0].features["lips"][:] = nan  # a whole utterance
            it = self.items[1]
            it.features["lips"][: it.n_frames // 2] = nan  # seconds of it
            counts = {}
            for item in self.items[1:]:
                for (a, b), u in zip(item.spans, item.units):
                    counts[u] = counts.get(u, 0) + (b - a)
            self.dropped = min((u for u in counts if u != "sil"), key=lambda u: (counts[u], u))
            for item in self.items:  # every frame of one unit
                for (a, b), u in zip(item.spans, item.units):
                    if u == self.dropped:
                        item.features["lips"][a:b] = nan
            self.batches = self._batches(self.items, self.unit_ids)

        def _cluster(self):
            super()._cluster()
            self.clustered = {s: (p.means.detach().clone(), p.log_variances.detach().clone())
                              for s, p in self.system.pools.items()}

    trainer = DropoutTrainer(cfg, tmp / "model", progress=False, log=lambda m: None)
    out = trainer.run()
    return trainer, out


def _global_mean(items, stream):
    x = torch.cat([it.features[stream].double() for it in items])
    return x[~torch.isnan(x).all(-1)].mean(0)


@pytest.mark.slow
def test_units_never_seen_keep_the_flat_start_and_synthesis_is_finite(dropout_system):
    from torchlip import LipSynthesizer
    from torchlip.corpus import open_demo_corpus
    from torchlip.system import HMMSystem

    trainer, out = dropout_system
    system = HMMSystem.load(out)
    seen = {u for it in trainer.items for u in it.units}
    unseen = [u for u in system.units if u not in seen]
    assert len(unseen) > 10
    rec = system.recognizer
    hs = rec.hmm_set
    states = torch.cat([torch.nonzero(hs.state_unit == system.unit_index(u))[:, 0] for u in unseen])
    fresh = HMMSet([system.num_states] * len(system.units), max_skip=hs.band_width - 2)
    for name, pool in rec.streams.items():
        for p in pool.state_dict().values():
            if p.is_floating_point():
                assert not torch.isnan(p).any(), name
        # flat start: the global mean (HCompV); split copies mu +- 0.2 sigma average back to it
        w = pool.log_weights.detach()[states].exp()
        mean = (w[..., None] * pool.means.detach()[states]).sum(1).double()
        torch.testing.assert_close(mean, _global_mean(trainer.items, name).expand_as(mean), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(hs.log_transitions.detach()[states], fresh.log_transitions.detach()[states])
    for pool in system.pools.values():
        for p in pool.state_dict().values():
            if p.is_floating_point():
                assert torch.isfinite(p).all()
    # recognition (whose loop includes the unseen units) and synthesis through the trees are finite
    utt = open_demo_corpus()["vtl0145"]
    audio = utt.load_audio()
    res = LipSynthesizer.load(out).synth(audio.waveform, audio.sample_rate)
    assert res.trajectory.shape[0] > 100 and torch.isfinite(res.trajectory).all()
    assert all(s.label in system.units for s in res.units)
    assert all(math.isfinite(system.lm.log10_prob("<s>", u)) for u in unseen)


@pytest.mark.slow
def test_lip_dropouts_are_marginalised_and_empty_leaves_back_off(dropout_system):
    from torchlip.system import HMMSystem

    trainer, out = dropout_system
    system = HMMSystem.load(out)
    rec = system.recognizer
    lips = rec.streams["lips"]
    assert torch.isfinite(lips.log_variances).all() and torch.isfinite(lips.means).all()
    # every utterance, the one without any lip frame included, was aligned (by the other streams) in every step
    for h in trainer.history:
        if "log_likelihood" in h:
            assert h["rejected"] == 0 and math.isfinite(h["log_likelihood"]), h
            assert all(math.isfinite(v) for v in h["streams"].values()), h
    # contexts of the utterance without lip frames and of the unit whose lip frames all dropped out have no lip
    # occupancy; clustering with min_occupancy 0 and a negative threshold splits them off into leaves of their
    # own, which must take the Gaussian of the nearest ancestor with data (the old code gave them the mean 0
    # of first / max(occupancy, 1e-10), i.e. a closed mouth)
    ctxs = [tuple(c) for c in trainer.cd_stats["contexts"]]
    E = system.num_states
    acc = trainer.cd_stats["stats"]["lips"]
    means = trainer.clustered["lips"][0]  # the tied lip Gaussians as clustering made them
    offsets = system.meta["pool_offsets"]["lips"]
    checked = 0
    for p, tree in enumerate(system.trees["lips"]):
        occ = acc["occupancy"][torch.arange(len(ctxs)) * E + p]
        first = acc["first"][torch.arange(len(ctxs)) * E + p]
        paths = [_path(tree, c) for c in ctxs]
        for k, c in enumerate(ctxs):
            leaf_node = paths[k][-1]
            below = [j for j in range(len(ctxs)) if leaf_node in paths[j]]
            if float(occ[below].sum()) >= 1e-3:
                continue
            # the oracle: walk up until the contexts under the node have occupancy
            for node in reversed(paths[k][:-1]):
                below = [j for j in range(len(ctxs)) if node in paths[j]]
                if float(occ[below].sum()) >= 1e-3:
                    break
            expect = first[below].sum(0) / occ[below].sum()
            got = means[offsets[p] + tree.leaf(c), 0].double()
            torch.testing.assert_close(got, expect, rtol=1e-4, atol=1e-4)
            checked += 1
    assert checked > 0  # the case did occur
    for m, lv in trainer.clustered.values():
        assert torch.isfinite(m).all() and torch.isfinite(lv).all()
    for pl in system.pools.values():
        assert torch.isfinite(pl.means).all() and torch.isfinite(pl.log_variances).all()


def _path(tree, context):
    """Node indices from the root to the leaf of ``context`` (independent of :meth:`Tree.leaves`)."""
    i, out = 0, [0]
    while not tree.nodes[i].is_leaf:
        n = tree.nodes[i]
        i = n.yes if tree.questions[n.question].answer(context, tree.positions) else n.no
        out.append(i)
    return out


@pytest.mark.slow
def test_no_unit_segment_long_enough_for_hinit_starts_embedded_training_from_the_flat_start(tmp_path):
    """Every phone lasts 3 frames, fewer than the 5 states: HInit has no segment at all (the old recipe raised
    "init:0: no utterance could be aligned to its units (all 0 rejected)"); embedded training, which may skip
    states, starts from the flat start instead."""
    from torchlip.config import config_from_dict
    from torchlip.corpus import Corpus, Segment, Utterance, UtteranceFeatures
    from torchlip.system import Trainer

    phones = ["sil", "p", "aa", "m", "iy", "s", "uw", "f", "sil"]
    lip_names = ("opening", "protrusion", "d_opening", "d_protrusion", "dd_opening", "dd_protrusion")
    g = torch.Generator().manual_seed(0)
    feats = {}
    for k in range(4):
        seq = torch.arange(len(phones)).repeat_interleave(3)
        T = seq.numel()
        speech = torch.linspace(-2, 2, len(phones))[seq, None] * torch.linspace(1, -1, 39)[None]
        speech = speech + 0.3 * torch.randn(T, 39, generator=g)
        voiced = torch.tensor([p in ("aa", "m", "iy", "uw") for p in phones])[seq]
        lf0 = (math.log(120.0) + 0.05 * torch.randn(T, 3, generator=g)) * voiced[:, None]
        lips = torch.tensor([2.0, 0.0, 14.0, 0.0, 6.0, 4.0, 5.0, 1.0, 2.0])[seq, None]
        lips = lips + 0.3 * torch.randn(T, 6, generator=g)
        labels = [Segment(0.03 * i, 0.03 * (i + 1), p) for i, p in enumerate(phones)]
        quality = {"audio_s": T / 100, "clipped": 0.0, "motion_s": T / 100, "lip_valid": 1.0}
        feats[f"u{k}"] = UtteranceFeatures(f"u{k}", speech, lf0, voiced[:, None].expand(T, 3).clone(), lips,
                                           torch.ones(T, dtype=torch.bool), lip_names, labels, 0.01, quality)
    corpus = Corpus("short", tmp_path, [Utterance(uid, "s", (), lambda: None) for uid in feats])
    cfg = config_from_dict({
        "corpus": {"root": str(tmp_path), "test_glob": [], "min_utterances": 1, "min_duration": 0.0},
        "features": {"cache": str(tmp_path / "cache")},
        "units": {"inventory": "sVis", "phone_set": "arpabet"},
        "model": {"states": 5, "max_skip": 1, "mixtures": {"speech": 1, "lf0": 1, "lips": 1},
                  "recognition_mixtures": {"speech": 1, "lf0": 1}},
        "training": {"init_iterations": 1, "embedded_iterations": 3, "tied_iterations": 1, "mixup_iterations": 1},
        "recognition": {"engine": "hmm"},
        "clustering": {"min_occupancy": 2.0},
    })
    lines = []
    trainer = Trainer(cfg, tmp_path / "model", progress=False, log=lines.append, corpus=corpus,
                      features=lambda u: feats[u.id])
    trainer.run()
    assert any("init:0" in line and "skipped" in line for line in lines)
    steps = [h["step"] for h in trainer.history if "log_likelihood" in h]
    assert steps[0] == "embedded:0" and not any(s.startswith("init:") for s in steps)
    ll = [h["log_likelihood"] for h in trainer.history if h["step"].startswith("embedded:")]
    assert all(math.isfinite(x) for x in ll) and all(b > a for a, b in zip(ll, ll[1:])), ll
    for pool in list(trainer.system.recognizer.streams.values()) + list(trainer.system.pools.values()):
        for p in pool.parameters():
            assert torch.isfinite(p).all()


# -- 3. zero and tiny occupancy in the M-step -----------------------------------------------------------------


def test_m_step_keeps_parameters_of_empty_and_tiny_states():
    hs = HMMSet([2, 2], max_skip=1, dtype=D64)
    gmm = GaussianMixturePool(4, 2, 2, dtype=D64)
    msd = MSDPool(4, 1, 1, dtype=D64)
    model = MultiStreamHMM(hs, {"s": gmm, "f0": msd})
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        gmm.means.copy_(torch.randn(gmm.means.shape, generator=g, dtype=D64))
        gmm.log_variances.copy_(0.1 * torch.randn(gmm.means.shape, generator=g, dtype=D64))
        gmm.log_weights.copy_(torch.log(torch.tensor([[0.3, 0.7]] * 4, dtype=D64)))
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    st = zero_stats(model)
    s = st.streams["s"]
    # state 0: data on both components; state 1: nothing; state 2: 1e-250 (would divide ~0 by ~0);
    # state 3: component 0 has data, component 1 only 1e-4 (below min_occupancy 1e-3)
    s.occupancy[0] = torch.tensor([4.0, 2.0], dtype=D64)
    s.first[0] = torch.tensor([[4.0, 8.0], [-2.0, 2.0]], dtype=D64)
    s.second[0] = torch.tensor([[8.0, 20.0], [4.0, 4.0]], dtype=D64)
    s.occupancy[2] = 1e-250
    s.first[2] = 3e-250
    s.second[2] = 1e-249
    s.occupancy[3] = torch.tensor([5.0, 1e-4], dtype=D64)
    s.first[3] = torch.tensor([[5.0, 5.0], [1e-3, -1e-3]], dtype=D64)
    s.second[3] = torch.tensor([[10.0, 10.0], [1e-2, 1e-2]], dtype=D64)
    f = st.streams["f0"]
    f.space[0] = torch.tensor([3.0, 1.0], dtype=D64)
    f.occupancy[0, 0], f.first[0, 0], f.second[0, 0] = 3.0, 15.0, 78.0
    f.space[1] = torch.tensor([0.0, 6.0], dtype=D64)  # never voiced: the Gaussian keeps its values
    st.transitions[0] = torch.tensor([3.0, 1.0, 0.0], dtype=D64)[: hs.band_width]
    update(model, st)
    lv = gmm.log_variances.detach()
    # state 0, by hand: means first / occ, variances second / occ - mean^2 (floor 0 -> MIN_VARIANCE)
    torch.testing.assert_close(gmm.means.detach()[0], torch.tensor([[1.0, 2.0], [-1.0, 1.0]], dtype=D64))
    torch.testing.assert_close(lv[0].exp(), torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=D64))
    torch.testing.assert_close(gmm.log_weights.detach()[0].exp(), torch.tensor([2 / 3, 1 / 3], dtype=D64))
    for j in (1, 2):  # empty and ~0 / ~0 states: untouched
        for k in ("means", "log_variances", "log_weights"):
            assert torch.equal(getattr(gmm, k).detach()[j], before[f"streams.s.{k}"][j]), (j, k)
    # state 3: component 0 updated, component 1 (1e-4) keeps mean and variance, its weight is floored
    torch.testing.assert_close(gmm.means.detach()[3, 0], torch.tensor([1.0, 1.0], dtype=D64))
    assert torch.equal(gmm.means.detach()[3, 1], before["streams.s.means"][3, 1])
    assert torch.equal(lv[3, 1], before["streams.s.log_variances"][3, 1])
    torch.testing.assert_close(gmm.log_weights.detach()[3].exp(),
                               torch.tensor([5 / 5.0001 + 0, 1e-4 / 5.0001], dtype=D64) /
                               (5 / 5.0001 + 1e-4 / 5.0001))
    # MSD: state 0 voiced Gaussian mean 5, variance 78 / 3 - 25 = 1; state 1 keeps its Gaussian, space weights
    # follow the counts (floored at 1e-5); states 2, 3 (no counts) keep everything
    assert float(msd.means.detach()[0, 0, 0]) == pytest.approx(5.0)
    assert float(msd.log_variances.detach()[0, 0, 0].exp()) == pytest.approx(1.0)
    assert torch.equal(msd.means.detach()[1], before["streams.f0.means"][1])
    w1 = torch.tensor([1e-5, 1.0], dtype=D64)
    torch.testing.assert_close(msd.log_space_weights.detach()[1].exp(), w1 / w1.sum())
    assert torch.equal(msd.log_space_weights.detach()[2:], before["streams.f0.log_space_weights"][2:])
    # transitions: only state 0 had counts
    assert torch.equal(hs.log_transitions.detach()[1:], before["hmm_set.log_transitions"][1:])
    for pool in (gmm, msd):
        for p in pool.parameters():
            assert torch.isfinite(p).all()
    assert torch.isfinite(hs.log_transitions.detach()[hs.transition_mask]).all()


# -- 4. decision-tree leaves without data -----------------------------------------------------------------------


def test_tree_leaves_without_data_back_off_to_their_ancestor():
    # four contexts; two of them (centre "z") have no occupancy at all
    ctxs = [("a", "x", "a"), ("b", "x", "a"), ("a", "z", "a"), ("b", "z", "a")]
    occ = torch.tensor([4.0, 6.0, 0.0, 0.0], dtype=D64)
    first = torch.tensor([[4.0], [18.0], [0.0], [0.0]], dtype=D64)
    second = torch.tensor([[8.0], [60.0], [0.0], [0.0]], dtype=D64)
    stats = ClusterStats(occ, first, second)
    qs = [Question("C-z", "C", {"z"}), Question("L-a", "L", {"a"})]
    # min_occupancy 0 and a negative threshold: the zero-occupancy contexts are split off (gain 0 > -1)
    tree = build_tree(stats, ctxs, qs, criterion="threshold", threshold=-1.0, min_occupancy=0.0, variance_floor=0.1)
    plain = tree.leaf_stats(stats, ctxs)
    empty = plain.occupancy == 0
    assert bool(empty.any())  # the case occurs
    backed = tree.leaf_stats(stats, ctxs, min_occupancy=1e-3)
    # leaves with data are unchanged; each empty leaf takes the pooled statistics of its nearest ancestor with
    # data. The tree asks L-a first (the only split with a gain > 0), then splits the centre "z" off both sides:
    # ("a", "z", "a") backs off to {a-x+a, a-z+a} (occupancy 4, mean 4 / 4), ("b", "z", "a") to
    # {b-x+a, b-z+a} (occupancy 6, mean 18 / 6)
    assert torch.equal(backed.occupancy[~empty], plain.occupancy[~empty])
    assert torch.equal(backed.first[~empty], plain.first[~empty])
    for ctx, g, mean, ex2 in ((("a", "z", "a"), 4.0, 1.0, 2.0), (("b", "z", "a"), 6.0, 3.0, 10.0)):
        leaf = tree.leaf(ctx)
        assert bool(empty[leaf])
        assert float(backed.occupancy[leaf]) == g
        assert float(backed.first[leaf, 0]) / g == pytest.approx(mean)
        assert float(backed.second[leaf, 0]) / g == pytest.approx(ex2)
    # MSD: the occupancy that decides is the total (voiced + unvoiced) one
    space = torch.tensor([[4.0, 1.0], [6.0, 0.0], [0.0, 0.0], [0.0, 0.0]], dtype=D64)
    msd = ClusterStats(occ, first, second, space)
    t2 = build_tree(msd, ctxs, qs, criterion="threshold", threshold=-1.0, min_occupancy=0.0, variance_floor=0.1)
    b2 = t2.leaf_stats(msd, ctxs, min_occupancy=1e-3)
    assert bool((b2.space.sum(-1) > 0).all())
    # MSD: a leaf with frames but none voiced keeps its space counts and takes its ancestor's voiced Gaussian
    occ_v = torch.tensor([4.0, 6.0, 0.0, 0.0], dtype=D64)
    space_v = torch.tensor([[4.0, 1.0], [6.0, 0.0], [0.0, 5.0], [0.0, 7.0]], dtype=D64)  # z: unvoiced only
    unv = ClusterStats(occ_v, first, second, space_v)
    t3 = build_tree(unv, ctxs, [Question("C-z", "C", {"z"})], criterion="threshold", threshold=-1.0,
                    min_occupancy=0.0, variance_floor=0.1)
    z = t3.leaf(("a", "z", "a"))
    raw = t3.leaf_stats(unv, ctxs)
    assert float(raw.occupancy[z]) == 0.0 and float(raw.space[z, 1]) == 12.0  # the case occurs
    b3 = t3.leaf_stats(unv, ctxs, min_occupancy=1e-3)
    assert torch.equal(b3.space[z], raw.space[z])  # its own voiced / unvoiced counts
    assert float(b3.occupancy[z]) == 10.0 and float(b3.first[z, 0]) == 22.0  # the root's voiced statistics
    x = t3.leaf(("a", "x", "a"))
    assert torch.equal(b3.occupancy[x], raw.occupancy[x]) and torch.equal(b3.first[x], raw.first[x])
    with pytest.raises(ValueError, match="min_occupancy"):
        tree.leaf_stats(stats, ctxs, min_occupancy=-1.0)


# -- 5. mixture splitting of a component without occupancy ------------------------------------------------------


def test_mixing_up_replaces_a_dead_component():
    hs = HMMSet([1], dtype=D64)
    pool = GaussianMixturePool(1, 2, 1, dtype=D64)
    model = MultiStreamHMM(hs, {"s": pool})
    x = torch.randn(1, 200, 1, dtype=D64, generator=torch.Generator().manual_seed(0))
    batch = {"features": {"s": x}, "units": torch.zeros(1, 1, dtype=torch.long)}
    flat_start(model, [batch])
    with torch.no_grad():
        pool.means[0, 1] = 50.0  # far from every frame: this component gets no occupancy
    herest(model, [batch], 2)
    w = pool.log_weights.detach().exp()[0]
    assert float(w[1]) < 1e-5  # dead: at the weight floor
    mu, lv = pool.means.detach()[0, 0].clone(), pool.log_variances.detach()[0, 0].clone()
    # HHEd MU 2: the defunct component is deleted and the heaviest split into its slot (the old code kept the
    # dead one: the state already had 2 components)
    split_mixtures(pool, 2)
    sigma = torch.exp(0.5 * lv)
    torch.testing.assert_close(pool.means.detach()[0, 0], mu + 0.2 * sigma)
    torch.testing.assert_close(pool.means.detach()[0, 1], mu - 0.2 * sigma)
    assert torch.equal(pool.log_variances.detach()[0, 1], lv)
    torch.testing.assert_close(pool.log_weights.detach()[0].exp(), torch.tensor([0.5, 0.5], dtype=D64))
    herest(model, [batch], 2)
    assert bool((pool.log_weights.detach().exp() > 0.1).all())  # both components live now
    # splitting further: every new component is live and finite
    split_mixtures(pool, 4)
    assert torch.isfinite(pool.means).all() and torch.isfinite(pool.log_weights).all()
    torch.testing.assert_close(pool.log_weights.detach().exp().sum(), torch.tensor(1.0, dtype=D64))
    # a state that saw no data at all (every weight equal) is split as before
    empty = GaussianMixturePool(1, 1, 1, dtype=D64)
    split_mixtures(empty, 2)
    torch.testing.assert_close(empty.log_weights.detach().exp(), torch.tensor([[0.5, 0.5]], dtype=D64))


# -- 6. a constant feature column ------------------------------------------------------------------------------


def test_constant_column_gets_an_absolute_variance_floor():
    hs = HMMSet([2, 2])
    pool = GaussianMixturePool(4, 1, 2)  # float32, the recipe's dtype; variance floor never set (0)
    model = MultiStreamHMM(hs, {"lips": pool})
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 20, 2, generator=g)
    x[..., 1] = 3.0  # a sensor that never moves
    batch = {"features": {"lips": x}, "units": torch.tensor([[0, 1]] * 3)}
    hist = herest(model, [batch], 3)
    moved = x.clone()
    moved[..., 1] = 5.0  # the sensor moves at test time: a huge but finite penalty
    ll = model({"lips": moved}, batch["units"])
    # the old M-step floored at float32's smallest normal number (1.2e-38): an infinite precision
    assert torch.isfinite(ll).all() and all(math.isfinite(h) and abs(h) < 1e6 for h in hist), (ll, hist)
    assert float(pool.log_variances.detach()[..., 1].min()) >= math.log(MIN_VARIANCE) - 1e-3
    # flat start on a zero global variance: the floor is MIN_VARIANCE, and so is the initial variance
    p2 = GaussianMixturePool(2, 1, 2, dtype=D64)
    p2.flat_start(torch.tensor([0.0, 3.0], dtype=D64), torch.tensor([1.0, 0.0], dtype=D64))
    torch.testing.assert_close(p2.variance_floor, torch.tensor([0.01, MIN_VARIANCE], dtype=D64))
    torch.testing.assert_close(p2.log_variances.detach()[0, 0].exp(), torch.tensor([1.0, MIN_VARIANCE], dtype=D64))
    # tree clustering: the pooled variance of a constant column is 0, so its default 1 % floor is 0 as well
    ctxs = [("a", "a", "a"), ("a", "b", "a"), ("b", "a", "a"), ("b", "b", "a")]
    occ = torch.full((4,), 10.0, dtype=D64)
    first = torch.tensor([[1.0, 3.0], [2.0, 3.0], [5.0, 3.0], [6.0, 3.0]], dtype=D64) * 10
    second = torch.tensor([[1.0, 9.0], [4.0, 9.0], [25.0, 9.0], [36.0, 9.0]], dtype=D64) * 10
    stats = ClusterStats(occ, first, second)
    qs = [Question("L-a", "L", {"a"}), Question("C-a", "C", {"a"})]
    from torchlip.hmm.tree import question_membership

    gains = split_gains(stats, question_membership(qs, ctxs))
    assert torch.isfinite(gains).all()
    # by hand: L(S) = -1/2 G (2 (1 + log 2 pi) + log var_0 + log MIN_VARIANCE), var_0 from the first column
    def L(idx):
        G = 10.0 * len(idx)
        m = sum([1.0, 2.0, 5.0, 6.0][i] for i in idx) / len(idx)
        v = sum([1.0, 4.0, 25.0, 36.0][i] for i in idx) / len(idx) - m * m
        floor = 0.01 * 4.25  # 1 % of the pooled variance of column 0: E[x^2] 16.5 - 3.5^2
        return -0.5 * G * (2 * (1 + LOG_2PI) + math.log(max(v, floor)) + math.log(MIN_VARIANCE))
    expect = L([0, 1]) + L([2, 3]) - L([0, 1, 2, 3])
    assert float(gains[0]) == pytest.approx(expect, rel=1e-9)
    tree = build_tree(stats, ctxs, qs, criterion="threshold", threshold=0.0)
    assert tree.num_leaves >= 2
    ll = cluster_log_likelihood(occ, first, second)  # variance_floor 0
    assert torch.isfinite(ll).all()


# -- 7. lip-sensor dropouts at the library level -----------------------------------------------------------------


def test_a_state_whose_lip_frames_are_all_missing_keeps_finite_parameters():
    hs = HMMSet([2, 2], max_skip=1, dtype=D64)
    model = MultiStreamHMM(hs, {"speech": GaussianMixturePool(4, 1, 2, dtype=D64),
                                "lips": GaussianMixturePool(4, 1, 3, dtype=D64)})
    g = torch.Generator().manual_seed(3)
    B, T = 3, 40
    speech = torch.randn(B, T, 2, generator=g, dtype=D64) + torch.linspace(-2, 2, T, dtype=D64)[None, :, None]
    lips = torch.randn(B, T, 3, generator=g, dtype=D64)
    lips[:, T // 4:] = float("nan")  # the second unit never has a lip frame
    lips[0] = float("nan")  # nor does any frame of the first utterance
    batch = {"features": {"speech": speech, "lips": lips}, "units": torch.tensor([[0, 1]] * B)}
    flat_start(model, [batch])
    lip_pool = model.streams["lips"]
    empty_seen = 0
    for _ in range(3):
        st = accumulate(model, batch["features"], batch["units"])  # the E-step herest is about to run
        before = lip_pool.means.detach().clone()
        hist = herest(model, [batch], 1)
        assert math.isfinite(hist[0])
        occ = st.streams["lips"].occupancy[:, 0]
        # the lip frames that exist are counted, the missing ones not
        assert float(occ.sum()) == pytest.approx(float((~torch.isnan(lips).all(-1)).sum()), rel=1e-9)
        # states that saw no lip frame in this E-step keep their lip Gaussians, the others move
        empty = occ < 1e-3
        empty_seen += int(empty.sum())
        assert torch.equal(lip_pool.means.detach()[empty], before[empty])
        assert not torch.equal(lip_pool.means.detach()[~empty], before[~empty])
        for pool in model.streams.values():
            for p in pool.parameters():
                assert torch.isfinite(p).all()
    assert empty_seen > 0  # the case occurred
