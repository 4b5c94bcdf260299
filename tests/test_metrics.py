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
