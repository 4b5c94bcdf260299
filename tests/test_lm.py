"""Back-off bigram: proper distributions, the back-off form, ARPA round trips, bad files."""

import math

import pytest

from torchlip.lm import BOS, EOS, BigramLM

TRAIN = [list("abcab"), list("aab"), list("cba"), list("bbbc"), list("a")]


def test_every_history_is_a_distribution_over_the_vocabulary():
    lm = BigramLM.fit(TRAIN, vocabulary=list("abcd"))
    assert lm.vocabulary == sorted(list("abcd") + [EOS])
    for u in [BOS, "a", "b", "c", "d"]:
        total = sum(10 ** lm.log10_prob(u, v) for v in lm.vocabulary)
        assert total == pytest.approx(1.0, abs=1e-12), u
    assert 10 ** lm.log10_prob("a", "d") > 0  # an inventory unit never seen in training


def test_seen_bigrams_are_discounted_counts_plus_backoff_mass():
    lm = BigramLM.fit(TRAIN, discount=0.5)
    pairs = [(u, v) for s in TRAIN for u, v in zip([BOS] + s, s + [EOS])]
    c_a = sum(1 for u, _ in pairs if u == "a")
    c_ab = sum(1 for p in pairs if p == ("a", "b"))
    n_follow = len({v for u, v in pairs if u == "a"})
    p_b = 10 ** lm.unigram["b"]
    expected = (c_ab - 0.5) / c_a + 0.5 * n_follow / c_a * p_b
    assert 10 ** lm.log10_prob("a", "b") == pytest.approx(expected, rel=1e-12)
    # an unseen pair backs off: P(v | u) = bow(u) P(v)
    assert ("c", "c") not in lm.bigram
    assert lm.log10_prob("c", "c") == pytest.approx(lm.backoff["c"] + lm.unigram["c"], abs=1e-12)


def test_arpa_round_trip(tmp_path):
    lm = BigramLM.fit(TRAIN, vocabulary=list("abcd"))
    path = tmp_path / "units.arpa"
    lm.to_arpa(path)
    text = path.read_text()
    assert text.startswith("\n\\data\\\nngram 1=6\n") and text.rstrip().endswith("\\end\\")
    back = BigramLM.from_arpa(path)
    for u in [BOS, "a", "b", "c", "d"]:
        for v in back.vocabulary:
            assert back.log10_prob(u, v) == pytest.approx(lm.log10_prob(u, v), abs=2e-6)
    assert back.score(list("abc")) == pytest.approx(lm.score(list("abc")), abs=1e-4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["units.arpa"]  # no temporary left behind


def test_scores_are_natural_logs_of_the_chain():
    lm = BigramLM.fit(TRAIN)
    seq = list("ab")
    expected = sum(lm.log10_prob(u, v) for u, v in [(BOS, "a"), ("a", "b"), ("b", EOS)]) * math.log(10)
    assert lm.score(seq) == pytest.approx(expected)


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="no training"):
        BigramLM.fit([])
    with pytest.raises(ValueError, match="reserved"):
        BigramLM.fit([["a", EOS]])
    with pytest.raises(ValueError, match="not in the vocabulary"):
        BigramLM.fit([["a", "z"]], vocabulary=["a"])
    lm = BigramLM.fit(TRAIN)
    with pytest.raises(ValueError, match="'z'"):
        lm.log10_prob("a", "z")
    bad = tmp_path / "bad.arpa"
    bad.write_text("\\data\\\nngram 1=2\n\n\\1-grams:\n-0.3\ta\n")
    with pytest.raises(ValueError, match="bad.arpa.*end"):
        BigramLM.from_arpa(bad)
    bad.write_text("\\data\\\nngram 1=3\n\n\\1-grams:\n-0.3\ta\n-0.3\t</s>\n\\end\\\n")
    with pytest.raises(ValueError, match="declares"):
        BigramLM.from_arpa(bad)
    bad.write_text("\\data\\\nngram 1=1\n\n\\1-grams:\nabc\ta\n\\end\\\n")
    with pytest.raises(ValueError, match=r"bad.arpa:5"):
        BigramLM.from_arpa(bad)
    with pytest.raises(ValueError, match="cannot read"):
        BigramLM.from_arpa(tmp_path / "missing.arpa")
