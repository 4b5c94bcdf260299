"""Evaluation metrics: lip-closure events and scores, trajectory errors, unit recognition accuracy.

Every metric is a pure function with its definition in the docstring, so a score in a report can be
recomputed by hand.

Lip closures (the seed's §6)
----------------------------
The seed scores a synthesised mouth-opening trajectory by its closures: an original closing earns a point
when a synthesised closing lies within ±2 frames. Lip sensors sit on the vermilion border, so a closed
mouth is not a zero distance; the detector therefore works relative to the *reference* trajectory:

* ``low = P5(ref)``, ``high = P95(ref)`` (percentiles of the original opening), ``range = high - low``;
* a frame is *closed* when the opening falls to ``low + close_fraction * range`` or below, and the mouth
  counts as open again only once it rises above ``low + open_fraction * range`` (hysteresis, so noise
  around one threshold does not make a burst of events);
* a closing event is the first frame of a closed run lasting at least ``min_frames`` frames.

The same thresholds (from the reference) are applied to the reference and to the synthesised trajectory.
Events are matched one-to-one within ``±tolerance`` frames (:func:`match_events`); then

* ``recall = matched / reference events`` — the seed's score (×100),
* ``precision = matched / synthesised events``, ``F1 = 2 P R / (P + R)``,

because the seed's score alone rewards a trajectory that closes all the time.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import torch

__all__ = [
    "ClosureThresholds",
    "closure_thresholds",
    "closure_events",
    "match_events",
    "ClosureScore",
    "closure_score",
    "rmse",
    "correlation",
    "dynamic_range_ratio",
    "RecognitionScore",
    "recognition_accuracy",
]


@dataclass(frozen=True)
class ClosureThresholds:
    close: float  # closed at or below this opening
    open: float  # open again above this opening


def closure_thresholds(reference: torch.Tensor, close_fraction: float = 0.15, open_fraction: float = 0.3,
                       ) -> ClosureThresholds:
    """Thresholds from a reference opening trajectory ``(T,)`` (see the module docstring)."""
    ref = torch.as_tensor(reference, dtype=torch.float64).flatten()
    ref = ref[torch.isfinite(ref)]
    if ref.numel() < 2:
        raise ValueError("reference: needs at least two finite frames to derive closure thresholds")
    if not 0 < close_fraction < open_fraction < 1:
        raise ValueError(f"need 0 < close_fraction < open_fraction < 1, got {close_fraction}, {open_fraction}")
    low, high = torch.quantile(ref, torch.tensor([0.05, 0.95], dtype=torch.float64)).tolist()
    span = high - low
    if not span > 0:
        raise ValueError("reference: the opening trajectory is constant; closures are undefined")
    return ClosureThresholds(low + close_fraction * span, low + open_fraction * span)


def closure_events(opening: torch.Tensor, thresholds: ClosureThresholds, min_frames: int = 2) -> torch.Tensor:
    """Frame indices of closing events in an opening trajectory ``(T,)``: onsets of closed runs (with
    hysteresis) of at least ``min_frames`` frames. Returns a sorted ``(E,)`` int64 tensor."""
    x = torch.as_tensor(opening, dtype=torch.float64).flatten()
    if not bool(torch.isfinite(x).all()):
        raise ValueError("opening: contains NaN or Inf")
    if min_frames < 1:
        raise ValueError(f"min_frames: must be >= 1, got {min_frames}")
    events = []
    closed = False
    start = 0
    values = x.tolist()
    for t, v in enumerate(values + [float("inf")]):  # a sentinel closes a final run
        if not closed and v <= thresholds.close:
            closed, start = True, t
        elif closed and v > thresholds.open:
            closed = False
            if t - start >= min_frames:
                events.append(start)
    return torch.tensor(events, dtype=torch.int64)


def match_events(reference: torch.Tensor, synthesised: torch.Tensor, tolerance: int) -> int:
    """Size of a maximum one-to-one matching between event times with ``|r - s| <= tolerance``.

    For points on a line with a symmetric window, scanning both sorted lists and matching each reference
    event to the earliest unmatched synthesised event within reach is optimal (an exchange argument: any
    matching can be rearranged into the greedy one without losing pairs).
    """
    r = sorted(int(v) for v in torch.as_tensor(reference).flatten().tolist())
    s = sorted(int(v) for v in torch.as_tensor(synthesised).flatten().tolist())
    if tolerance < 0:
        raise ValueError(f"tolerance: must be >= 0, got {tolerance}")
    i = j = matched = 0
    while i < len(r) and j < len(s):
        if s[j] < r[i] - tolerance:
            j += 1
        elif s[j] > r[i] + tolerance:
            i += 1
        else:
            matched += 1
            i += 1
            j += 1
    return matched


@dataclass(frozen=True)
class ClosureScore:
    reference_events: int
    synthesised_events: int
    matched: int
    tolerance: int

    @property
    def recall(self) -> float:
        """The seed's lip-closure score as a fraction (NaN when the reference has no closures)."""
        return self.matched / self.reference_events if self.reference_events else float("nan")

    @property
    def precision(self) -> float:
        return self.matched / self.synthesised_events if self.synthesised_events else float("nan")

    @property
    def f1(self) -> float:
        n = self.reference_events + self.synthesised_events
        return 2.0 * self.matched / n if n else float("nan")

    @property
    def score(self) -> float:
        """``100 x recall``, as the seed reports it."""
        return 100.0 * self.recall

    def as_dict(self) -> dict:
        d = asdict(self)
        d.update(score=self.score, recall=self.recall, precision=self.precision, f1=self.f1)
        return d


def closure_score(reference: torch.Tensor, synthesised: torch.Tensor, tolerance: int = 2, min_frames: int = 2,
                  close_fraction: float = 0.15, open_fraction: float = 0.3) -> ClosureScore:
    """Closure events of both opening trajectories ``(T,)`` with the reference's thresholds, matched within
    ``±tolerance`` frames. The trajectories must share the frame rate (their lengths may differ)."""
    th = closure_thresholds(reference, close_fraction, open_fraction)
    ev_r = closure_events(reference, th, min_frames)
    ev_s = closure_events(synthesised, th, min_frames)
    return ClosureScore(int(ev_r.numel()), int(ev_s.numel()), match_events(ev_r, ev_s, tolerance), tolerance)


def _pair(reference, synthesised):
    r = torch.as_tensor(reference, dtype=torch.float64)
    s = torch.as_tensor(synthesised, dtype=torch.float64)
    if r.shape != s.shape:
        raise ValueError(f"reference {tuple(r.shape)} and synthesised {tuple(s.shape)} differ in shape")
    if r.shape[0] < 2:
        raise ValueError("need at least two frames")
    if not (bool(torch.isfinite(r).all()) and bool(torch.isfinite(s).all())):
        raise ValueError("trajectories contain NaN or Inf")
    return r, s


def rmse(reference: torch.Tensor, synthesised: torch.Tensor) -> torch.Tensor:
    """Root-mean-square error per feature: ``(T, F), (T, F) -> (F,)`` (or scalars for ``(T,)``)."""
    r, s = _pair(reference, synthesised)
    return (r - s).pow(2).mean(0).sqrt()


def correlation(reference: torch.Tensor, synthesised: torch.Tensor) -> torch.Tensor:
    """Pearson correlation over time per feature: ``(T, F), (T, F) -> (F,)``; NaN for a constant series."""
    r, s = _pair(reference, synthesised)
    rc, sc = r - r.mean(0), s - s.mean(0)
    den = (rc.pow(2).sum(0) * sc.pow(2).sum(0)).sqrt()
    return torch.where(den > 0, (rc * sc).sum(0) / den.clamp_min(1e-300), torch.nan)


def dynamic_range_ratio(reference: torch.Tensor, synthesised: torch.Tensor) -> torch.Tensor:
    """``std(synthesised) / std(reference)`` per feature (the seed's Fig. 5 effect: below 1 = flattened)."""
    r, s = _pair(reference, synthesised)
    sr = r.std(0)
    return torch.where(sr > 0, s.std(0) / sr.clamp_min(1e-300), torch.nan)


@dataclass(frozen=True)
class RecognitionScore:
    """HResults-style counts: hits, deletions, substitutions, insertions over ``N`` reference units."""

    hits: int
    deletions: int
    substitutions: int
    insertions: int

    @property
    def n(self) -> int:
        return self.hits + self.deletions + self.substitutions

    @property
    def correct(self) -> float:
        """``%Corr = 100 H / N``."""
        return 100.0 * self.hits / self.n if self.n else float("nan")

    @property
    def accuracy(self) -> float:
        """``%Acc = 100 (H - I) / N``."""
        return 100.0 * (self.hits - self.insertions) / self.n if self.n else float("nan")

    def __add__(self, other: "RecognitionScore") -> "RecognitionScore":
        return RecognitionScore(self.hits + other.hits, self.deletions + other.deletions,
                                self.substitutions + other.substitutions, self.insertions + other.insertions)


def recognition_accuracy(reference: Sequence[str], recognised: Sequence[str], substitution_penalty: int = 10,
                         deletion_penalty: int = 7, insertion_penalty: int = 7) -> RecognitionScore:
    """Align two label sequences by minimum-cost dynamic programming with HResults' default penalties
    (substitution 10, deletion 7, insertion 7; a hit costs 0) and count the outcomes.

    Among equal-cost alignments the one with the most hits is taken (then the fewest insertions), so the
    counts do not depend on the order in which ties are explored.
    """
    ref, rec = list(reference), list(recognised)
    n, m = len(ref), len(rec)
    INF = float("inf")
    # cost[i][j] = (cost, -hits, insertions, deletions, substitutions) of aligning ref[:i] with rec[:j]
    best = [[(INF, 0, 0, 0, 0)] * (m + 1) for _ in range(n + 1)]
    best[0][0] = (0, 0, 0, 0, 0)
    for i in range(n + 1):
        for j in range(m + 1):
            c = best[i][j]
            if c[0] == INF:
                continue
            if i < n and j < m:
                hit = ref[i] == rec[j]
                cand = (c[0] + (0 if hit else substitution_penalty), c[1] - hit, c[2], c[3], c[4] + (not hit))
                if cand < best[i + 1][j + 1]:
                    best[i + 1][j + 1] = cand
            if i < n:
                cand = (c[0] + deletion_penalty, c[1], c[2], c[3] + 1, c[4])
                if cand < best[i + 1][j]:
                    best[i + 1][j] = cand
            if j < m:
                cand = (c[0] + insertion_penalty, c[1], c[2] + 1, c[3], c[4])
                if cand < best[i][j + 1]:
                    best[i][j + 1] = cand
    _, neg_hits, ins, dels, subs = best[n][m]
    return RecognitionScore(-neg_hits, dels, subs, ins)
