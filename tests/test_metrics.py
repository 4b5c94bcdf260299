"""Metrics: closure detection on hand-made trajectories, matching and alignment against brute force."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchlip.metrics import (
    ClosureThresholds,
    closure_events,
    closure_score,
    closure_thresholds,
    correlation,
    dynamic_range_ratio,
    match_events,
    recognition_accuracy,
    rmse,
)


def mouth(closures, T=200, closed=6.0, open_=18.0, width=6, seed=0, noise=0.2):
    """Opening in mm (EMA-like: 'closed' is ~6 mm, not 0) with closures starting at the given frames."""
    g = torch.Generator().manual_seed(seed)
    x = torch.full((T,), open_, dtype=torch.float64)
    for c in closures:
        x[c : c + width] = closed
    x = torch.tensor(np.convolve(x.numpy(), np.ones(3) / 3, mode="same"))  # soften the edges
    x[:2] = open_
    x[-2:] = open_
    return x + noise * torch.randn(T, generator=g, dtype=torch.float64)


def test_events_are_onsets_of_closed_runs_relative_to_the_reference():
    x = mouth([20, 70, 140])
    th = closure_thresholds(x)
    assert 6.0 < th.close < th.open < 18.0  # relative to the data, not zero distance
    ev = closure_events(x, th).tolist()
    assert len(ev) == 3 and all(abs(e - c) <= 1 for e, c in zip(ev, [20, 70, 140]))


def test_hysteresis_and_minimum_duration():
    th = ClosureThresholds(close=1.0, open=2.0)
    # Chatter around the close threshold while staying below "open": one event.
    x = torch.tensor([5, 5, 0.9, 1.1, 0.9, 1.5, 0.8, 5, 5], dtype=torch.float64)
    assert closure_events(x, th).tolist() == [2]
    # A one-frame dip is not a closure with min_frames=2, but is with min_frames=1.
    y = torch.tensor([5, 5, 0.5, 5, 5, 0.5, 0.5, 5], dtype=torch.float64)
    assert closure_events(y, th, min_frames=2).tolist() == [5]
    assert closure_events(y, th, min_frames=1).tolist() == [2, 5]
    # A closure still running at the end of the utterance counts.
    z = torch.tensor([5, 5, 0.5, 0.5, 0.5], dtype=torch.float64)
    assert closure_events(z, th).tolist() == [2]


def test_closure_score_tolerance_and_one_to_one():
    ref = mouth([30, 90, 150])
    same = closure_score(ref, ref)
    assert (same.recall, same.precision, same.f1, same.score) == (1.0, 1.0, 1.0, 100.0)
    shifted = mouth([32, 92, 152], seed=1)
    assert closure_score(ref, shifted, tolerance=2).recall == 1.0
    assert closure_score(ref, shifted, tolerance=1).recall == 0.0
    # Closing all the time: recall stays high, precision exposes it.
    busy = mouth(list(range(10, 190, 12)), width=4, seed=2)
    s = closure_score(ref, busy, tolerance=8)
    assert s.recall == 1.0 and s.precision < 0.3 and s.f1 < 0.5
    # One synthesised closure cannot serve two reference closures.
    assert match_events(torch.tensor([10, 13]), torch.tensor([11]), tolerance=3) == 1
    # A flat synthesised trajectory has no closures.
    flat = closure_score(ref, torch.full((200,), 15.0, dtype=torch.float64))
    assert flat.matched == 0 and flat.synthesised_events == 0 and math.isnan(flat.precision)


def test_bad_inputs():
    with pytest.raises(ValueError, match="constant"):
        closure_thresholds(torch.ones(10))
    with pytest.raises(ValueError, match="NaN"):
        closure_events(torch.tensor([1.0, float("nan")]), ClosureThresholds(0.5, 1.0))
    with pytest.raises(ValueError, match="shape"):
        rmse(torch.zeros(5, 2), torch.zeros(4, 2))


def max_matching_brute_force(r, s, tol):
    """Maximum bipartite matching by augmenting paths (Kuhn), an independent algorithm."""
    adj = [[j for j, b in enumerate(s) if abs(a - b) <= tol] for a in r]
    match_of = [-1] * len(s)

    def augment(i, seen):
        for j in adj[i]:
            if j not in seen:
                seen.add(j)
                if match_of[j] < 0 or augment(match_of[j], seen):
                    match_of[j] = i
                    return True
        return False

    return sum(augment(i, set()) for i in range(len(r)))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(0, 60), max_size=12), st.lists(st.integers(0, 60), max_size=12), st.integers(0, 8))
@pytest.mark.slow
def test_greedy_matching_is_maximum(r, s, tol):
    assert match_events(torch.tensor(r, dtype=torch.int64), torch.tensor(s, dtype=torch.int64), tol) == \
        max_matching_brute_force(r, s, tol)


def test_trajectory_errors_match_numpy():
    g = np.random.default_rng(0)
    r = g.normal(size=(100, 2))
    s = 0.5 * r + 0.1 * g.normal(size=(100, 2))
    np.testing.assert_allclose(rmse(torch.tensor(r), torch.tensor(s)).numpy(), np.sqrt(((r - s) ** 2).mean(0)))
    np.testing.assert_allclose(correlation(torch.tensor(r), torch.tensor(s)).numpy(),
                               [np.corrcoef(r[:, i], s[:, i])[0, 1] for i in range(2)])
    np.testing.assert_allclose(dynamic_range_ratio(torch.tensor(r), torch.tensor(s)).numpy(),
                               s.std(0, ddof=1) / r.std(0, ddof=1))


def brute_force_alignment(ref, rec, ps=10, pd=7, pi=7):
    """Enumerate every alignment: best (cost, -hits, ins) with its counts."""
    best = None

    def walk(i, j, cost, h, d, s, ins):
        nonlocal best
        if i == len(ref) and j == len(rec):
            key = (cost, -h, ins)
            if best is None or key < best[0]:
                best = (key, (h, d, s, ins))
            return
        if i < len(ref) and j < len(rec):
            hit = ref[i] == rec[j]
            walk(i + 1, j + 1, cost + (0 if hit else ps), h + hit, d, s + (not hit), ins)
        if i < len(ref):
            walk(i + 1, j, cost + pd, h, d + 1, s, ins)
        if j < len(rec):
            walk(i, j + 1, cost + pi, h, d, s, ins + 1)

    walk(0, 0, 0, 0, 0, 0, 0)
    return best


def test_recognition_accuracy_known_example():
    s = recognition_accuracy("a b c".split(), "a x c d".split())
    assert (s.hits, s.substitutions, s.deletions, s.insertions) == (2, 1, 0, 1)
    assert s.correct == pytest.approx(200 / 3) and s.accuracy == pytest.approx(100 / 3)
    total = s + recognition_accuracy(["a"], [])
    assert (total.n, total.deletions) == (4, 1)


@pytest.mark.parametrize("seed", range(40))
def test_recognition_alignment_is_minimum_cost(seed):
    g = np.random.default_rng(seed)
    ref = list(g.choice(list("abc"), size=g.integers(0, 6)))
    rec = list(g.choice(list("abcd"), size=g.integers(0, 6)))
    s = recognition_accuracy(ref, rec)
    (cost, neg_h, ins), (h, d, sub, i) = brute_force_alignment(ref, rec)
    assert 10 * s.substitutions + 7 * (s.deletions + s.insertions) == cost
    assert (s.hits, s.insertions) == (h, i)
    assert s.hits + s.deletions + s.substitutions == len(ref)
    assert s.hits + s.substitutions + s.insertions == len(rec)


# --- the detector and the score, exactly -------------------------------------------------------------------

from torchlip.metrics import TOLERANCES, ClosureScore, closure_scores, wilson_interval


def square(closures, T=120, closed=5.0, open_=15.0, width=6):
    """Noise-free opening: open, closed for ``width`` frames from each start in ``closures``."""
    x = torch.full((T,), open_, dtype=torch.float64)
    for c in closures:
        x[c : c + width] = closed
    return x


def test_thresholds_are_the_documented_percentiles():
    g = torch.Generator().manual_seed(3)
    x = 4.0 + 10.0 * torch.rand(500, generator=g, dtype=torch.float64)
    th = closure_thresholds(x)
    low, high = np.percentile(x.numpy(), [5, 95])  # numpy's default is the same linear interpolation
    assert th.close == pytest.approx(low + 0.15 * (high - low), rel=1e-12)
    assert th.open == pytest.approx(low + 0.30 * (high - low), rel=1e-12)
    # only valid frames count: a dropout at 0 mm would otherwise drag 'low' down
    y = x.clone()
    y[:100] = 0.0
    valid = torch.ones(500, dtype=torch.bool)
    valid[:100] = False
    th_v = closure_thresholds(y, valid=valid)
    low, high = np.percentile(x[100:].numpy(), [5, 95])
    assert th_v.close == pytest.approx(low + 0.15 * (high - low), rel=1e-12)
    with pytest.raises(ValueError, match="valid"):
        closure_thresholds(y, valid=valid[:10])


def test_exact_counts_at_each_tolerance():
    # original closings at 10, 40, 70, 100; synthesised ones shifted by +1, -2, +4, +9 frames
    ref = square([10, 40, 70, 100])
    syn = square([11, 38, 74, 109], T=120)
    assert closure_events(ref, closure_thresholds(ref)).tolist() == [10, 40, 70, 100]
    scores = closure_scores(ref, syn, tolerances=(0, 1, 2, 4, 8, 9))
    assert {t: s.matched for t, s in scores.items()} == {0: 0, 1: 1, 2: 2, 4: 3, 8: 3, 9: 4}
    for t, s in scores.items():
        assert (s.reference_events, s.synthesised_events, s.tolerance) == (4, 4, t)
    assert scores[2].score == 50.0 and scores[2].precision == 0.5 and scores[2].f1 == 0.5
    assert closure_score(ref, syn, tolerance=4).score == 75.0
    assert TOLERANCES == (1, 2, 4, 8) and set(closure_scores(ref, syn)) == {1, 2, 4, 8}
    # extra synthesised closings lower precision and F1, never the score
    busy = square([11, 25, 38, 55, 74, 90, 109])
    s = closure_score(ref, busy, tolerance=2)
    assert (s.matched, s.synthesised_events, s.score) == (2, 7, 50.0)
    assert s.precision == pytest.approx(2 / 7) and s.f1 == pytest.approx(2 * 2 / (4 + 7))


def test_one_to_one_matching_of_closings():
    # two original closings 3 frames apart and a single synthesised one between them: one point, not two
    ref = square([20, 27], width=2, T=60)
    syn = square([23], width=2, T=60)
    th = closure_thresholds(ref)
    assert closure_events(ref, th).tolist() == [20, 27]
    s = closure_score(ref, syn, tolerance=4)
    assert (s.reference_events, s.synthesised_events, s.matched) == (2, 1, 1)
    assert s.score == 50.0 and s.precision == 1.0
    # and a synthesised closing that could serve either original goes where it leaves the other one matchable
    assert match_events(torch.tensor([10, 14]), torch.tensor([12, 17]), tolerance=3) == 2


def test_thresholds_come_from_the_reference_only():
    ref = square([20, 60])
    # the same shape 6 mm higher never reaches the reference's closed level: no synthesised closings,
    # although a detector with the synthesis's own thresholds would find both
    lifted = ref + 6.0
    s = closure_score(ref, lifted)
    assert (s.reference_events, s.synthesised_events, s.matched) == (2, 0, 0)
    assert closure_events(lifted, closure_thresholds(lifted)).tolist() == [20, 60]
    # changing the synthesis does not change the reference's events or thresholds
    a = closure_score(ref, square([21, 61]))
    b = closure_score(ref, square([21, 61], closed=-50.0, open_=500.0))
    assert a.reference_events == b.reference_events == 2 and a.matched == b.matched == 2


@pytest.mark.parametrize("seed", range(5))
def test_millimetres_and_centimetres_give_the_same_score(seed):
    ref = mouth([25, 80, 130], seed=seed)
    syn = mouth([27, 83, 160], seed=seed + 10, closed=7.0)
    mm = closure_scores(ref, syn, tolerances=(0, 1, 2, 4, 8))
    cm = closure_scores(ref / 10.0, syn / 10.0, tolerances=(0, 1, 2, 4, 8))
    shifted = closure_scores(ref - 4.0, syn - 4.0, tolerances=(0, 1, 2, 4, 8))  # another sensor offset
    assert mm == cm == shifted
    assert mm[2].reference_events == 3


def test_starting_closed_is_not_a_closing_and_invalid_frames_drop_events():
    ref = square([0, 50], T=100, width=8)  # closed from the first frame, then one closing at 50
    assert closure_events(ref, closure_thresholds(ref)).tolist() == [50]
    valid = torch.ones(100, dtype=torch.bool)
    valid[45:60] = False
    s = closure_score(ref, square([52], T=100), valid=valid)
    assert (s.reference_events, s.synthesised_events, s.matched) == (0, 0, 0) and math.isnan(s.score)
    # a synthesised closing after the reference ends is not counted either
    s = closure_score(ref, square([50, 110], T=120), valid=torch.ones(100, dtype=torch.bool))
    assert (s.reference_events, s.synthesised_events, s.matched) == (1, 1, 1)


def test_pooled_scores_sum_the_counts():
    a = ClosureScore(4, 2, 2, 2)
    b = ClosureScore(1, 3, 1, 2)
    p = a + b
    assert (p.reference_events, p.synthesised_events, p.matched) == (5, 5, 3)
    assert p.score == 60.0  # 100 * 3 / 5, not the mean of 50 and 100
    assert sum([a, b], ClosureScore(0, 0, 0, 2)) == p
    with pytest.raises(ValueError, match="tolerances"):
        a + ClosureScore(1, 1, 1, 4)


def test_wilson_interval_against_hand_computed_values():
    # k = 8, n = 10, z = 1.959964, z^2 = 3.841459: centre = (0.8 + 0.192073) / 1.384146 = 0.716741,
    # half = 1.959964 / 1.384146 * sqrt(0.016 + 0.0096036) = 1.416009 * 0.160011 = 0.226578
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.490163, abs=2e-6) and hi == pytest.approx(0.943319, abs=2e-6)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.277533, abs=2e-6)
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.277533, abs=2e-6)
    lo, hi = wilson_interval(50, 100)
    assert (lo, hi) == pytest.approx((0.403832, 0.596168), abs=1e-6)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
