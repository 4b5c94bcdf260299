"""Evaluation metrics: lip-closure events and scores, trajectory errors, unit recognition accuracy,
binomial confidence intervals.

Every metric is a pure function with its definition in the docstring, so a score in a report can be
recomputed by hand.

Lip closures (the seed's §6)
----------------------------
The seed scores a synthesised mouth-opening trajectory by its closures: an original closing earns a point
when a synthesised closing lies within ±2 frames. Lip sensors sit on the vermilion border, so a closed
mouth is not a zero distance (EMA: several mm; VocalTractLab: the lip distance of its closed lips); the
one detector used for both trajectories therefore takes its thresholds from the *reference* (original)
opening ``r`` alone (:func:`closure_thresholds`), over its valid frames:

* ``low = P5(r)``, ``high = P95(r)`` (linearly interpolated percentiles), ``span = high - low > 0``;
* ``close = low + 0.15 * span``, ``open = low + 0.30 * span``.

Both are affine in ``r``, so the events do not change when the reference and the synthesis are rescaled
or shifted together (mm vs cm, a sensor glued higher on the lip).

:func:`closure_events` runs a two-state machine over an opening trajectory ``x``:

* the state starts *closed* if ``x[0] <= close`` (a mouth that is closed at the first frame has not
  closed: no event), else *open*;
* *open* → *closed* at the first frame ``t`` with ``x[t] <= close``; that run starts at ``t``;
* *closed* → *open* at the first frame with ``x[t] > open`` (hysteresis: chatter between the two
  thresholds is one closure);
* a closing event is the start frame of a closed run entered from *open* that lasts at least
  ``min_frames`` (default 2) frames; a run still closed at the last frame counts to the end.

:func:`closure_score` detects the events of the reference and of the synthesis with the reference's
thresholds, drops events that start on frames where the reference is invalid (sensor dropout), and
matches them one-to-one within ``±tolerance`` frames (:func:`match_events`: a maximum matching, so a
synthesised closing serves at most one original closing). With ``M`` matched pairs, ``R`` original and
``S`` synthesised closings:

* ``score = 100 * M / R`` — the seed's lip-closure score; ``recall = M / R``,
* ``precision = M / S``, ``F1 = 2 M / (R + S)`` (= ``2 P R / (P + R)``),

because the seed's score alone rewards a trajectory that closes all the time. Over a test set the counts
are pooled (``M``, ``R``, ``S`` summed over utterances, then the ratios; ``ClosureScore`` objects add).
:func:`closure_scores` gives the scores at several tolerances (the reports use ±0…±8 frames).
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
    "matched_pairs",
    "ClosureScore",
    "closure_score",
    "closure_scores",
    "TOLERANCES",
    "rmse",
    "correlation",
    "dynamic_range_ratio",
    "RecognitionScore",
    "recognition_accuracy",
    "wilson_interval",
]

TOLERANCES = (1, 2, 4, 8)  # the tolerances (frames) a report always lists


@dataclass(frozen=True)
class ClosureThresholds:
    close: float  # closed at or below this opening
    open: float  # open again above this opening


def closure_thresholds(reference: torch.Tensor, close_fraction: float = 0.15, open_fraction: float = 0.3,
                       valid: torch.Tensor | None = None) -> ClosureThresholds:
    """Thresholds from a reference opening trajectory ``(T,)``: with ``low = P5``, ``high = P95`` of its
    finite (and, if ``valid (T,)`` is given, valid) frames, ``close = low + close_fraction (high - low)`` and
    ``open = low + open_fraction (high - low)``. Raises ``ValueError`` for a constant reference."""
    ref = torch.as_tensor(reference, dtype=torch.float64).flatten()
    keep = torch.isfinite(ref)
    if valid is not None:
        valid = torch.as_tensor(valid, dtype=torch.bool).flatten()
        if valid.shape != ref.shape:
            raise ValueError(f"valid: shape {tuple(valid.shape)} does not match the reference {tuple(ref.shape)}")
        keep = keep & valid
    ref = ref[keep]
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
    """Frame indices of closing events in an opening trajectory ``(T,)``: start frames of closed runs that
    are entered from the open state (with hysteresis, see the module docstring) and last at least
    ``min_frames`` frames. Returns a sorted ``(E,)`` int64 tensor."""
    x = torch.as_tensor(opening, dtype=torch.float64).flatten()
    if not bool(torch.isfinite(x).all()):
        raise ValueError("opening: contains NaN or Inf")
    if min_frames < 1:
        raise ValueError(f"min_frames: must be >= 1, got {min_frames}")
    events = []
    values = x.tolist()
    if not values:
        return torch.zeros(0, dtype=torch.int64)
    closed = values[0] <= thresholds.close
    counts = False  # whether the current closed run was entered from the open state
    start = 0
    for t, v in enumerate(values + [float("inf")]):  # a sentinel ends a final run
        if not closed and v <= thresholds.close:
            closed, counts, start = True, True, t
        elif closed and v > thresholds.open:
            closed = False
            if counts and t - start >= min_frames:
                events.append(start)
    return torch.tensor(events, dtype=torch.int64)


def matched_pairs(reference: torch.Tensor, synthesised: torch.Tensor, tolerance: int) -> list:
    """A maximum one-to-one matching between event times with ``|r - s| <= tolerance``, as a list of
    ``(reference time, synthesised time)`` pairs.

    For points on a line with a symmetric window, scanning both sorted lists and matching each reference
    event to the earliest unmatched synthesised event within reach is optimal (an exchange argument: any
    matching can be rearranged into the greedy one without losing pairs).
    """
    r = sorted(int(v) for v in torch.as_tensor(reference).flatten().tolist())
    s = sorted(int(v) for v in torch.as_tensor(synthesised).flatten().tolist())
    if tolerance < 0:
        raise ValueError(f"tolerance: must be >= 0, got {tolerance}")
    i = j = 0
    pairs = []
    while i < len(r) and j < len(s):
        if s[j] < r[i] - tolerance:
            j += 1
        elif s[j] > r[i] + tolerance:
            i += 1
        else:
            pairs.append((r[i], s[j]))
            i += 1
            j += 1
    return pairs


def match_events(reference: torch.Tensor, synthesised: torch.Tensor, tolerance: int) -> int:
    """Size of a maximum one-to-one matching between event times with ``|r - s| <= tolerance``
    (:func:`matched_pairs`)."""
    return len(matched_pairs(reference, synthesised, tolerance))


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

    def __add__(self, other: "ClosureScore") -> "ClosureScore":
        """Pooled counts of two scores at the same tolerance."""
        if not isinstance(other, ClosureScore):
            return NotImplemented
        if other.tolerance != self.tolerance:
            raise ValueError(f"cannot pool closure scores at tolerances {self.tolerance} and {other.tolerance}")
        return ClosureScore(self.reference_events + other.reference_events,
                            self.synthesised_events + other.synthesised_events,
                            self.matched + other.matched, self.tolerance)

    def as_dict(self) -> dict:
        d = asdict(self)
        d.update(score=self.score, recall=self.recall, precision=self.precision, f1=self.f1)
        return d


def _closure_event_pair(reference, synthesised, min_frames, close_fraction, open_fraction, valid, thresholds=None):
    ref = torch.as_tensor(reference, dtype=torch.float64).flatten()
    th = closure_thresholds(ref, close_fraction, open_fraction, valid) if thresholds is None else thresholds
    ev_r = closure_events(ref, th, min_frames)
    ev_s = closure_events(synthesised, th, min_frames)
    if valid is not None:
        ok = torch.as_tensor(valid, dtype=torch.bool).flatten()
        ev_r = ev_r[ok[ev_r]]
        inside = ev_s < ok.numel()
        ev_s = ev_s[inside]
        ev_s = ev_s[ok[ev_s]]
    return th, ev_r, ev_s


def closure_score(reference: torch.Tensor, synthesised: torch.Tensor, tolerance: int = 2, min_frames: int = 2,
                  close_fraction: float = 0.15, open_fraction: float = 0.3, valid: torch.Tensor | None = None,
                  thresholds: ClosureThresholds | None = None) -> ClosureScore:
    """Closure events of both opening trajectories ``(T,)`` with the reference's thresholds, matched one-to-one
    within ``±tolerance`` frames (see the module docstring). The trajectories must share the frame rate.
    ``valid (T,)`` marks the reference's valid frames: thresholds use only those, and events starting on an
    invalid frame (or past the reference's end) are dropped from both sides. ``thresholds``: use these instead
    of this reference's own (e.g. :func:`closure_thresholds` of all of a speaker's reference frames)."""
    return closure_scores(reference, synthesised, (tolerance,), min_frames, close_fraction, open_fraction,
                          valid, thresholds)[int(tolerance)]


def closure_scores(reference: torch.Tensor, synthesised: torch.Tensor, tolerances=TOLERANCES, min_frames: int = 2,
                   close_fraction: float = 0.15, open_fraction: float = 0.3, valid: torch.Tensor | None = None,
                   thresholds: ClosureThresholds | None = None) -> dict:
    """:func:`closure_score` at each of ``tolerances`` (events detected once): ``{tolerance: ClosureScore}``."""
    _, ev_r, ev_s = _closure_event_pair(reference, synthesised, min_frames, close_fraction, open_fraction, valid,
                                        thresholds)
    out = {}
    for tol in tolerances:
        if int(tol) != tol:
            raise ValueError(f"tolerance: must be a whole number of frames, got {tol}")
        tol = int(tol)
        out[tol] = ClosureScore(int(ev_r.numel()), int(ev_s.numel()), match_events(ev_r, ev_s, tol), tol)
    return out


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


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple:
    """Wilson score interval ``(low, high)`` (fractions) for a binomial proportion ``p = k / n``:

    ``centre = (p + z²/2n) / (1 + z²/n)``, ``half = z / (1 + z²/n) * sqrt(p (1 - p) / n + z² / 4n²)``,

    with ``z`` the standard normal quantile at ``1 - (1 - confidence) / 2`` (1.959964 for 95 %).
    The interval is ``[centre - half, centre + half]``; ``low = 0`` at ``k = 0`` and ``high = 1`` at ``k = n``.
    ``(nan, nan)`` when ``n = 0``.
    """
    from statistics import NormalDist

    k, n = int(successes), int(trials)
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= successes <= trials, got {successes}, {trials}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: must be in (0, 1), got {confidence}")
    if n == 0:
        return float("nan"), float("nan")
    z = NormalDist().inv_cdf(1 - (1 - confidence) / 2)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z / den * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5
    # the bounds are exactly 0 at k = 0 and 1 at k = n (centre and half-width are equal there)
    return (0.0 if k == 0 else max(0.0, centre - half)), (1.0 if k == n else min(1.0, centre + half))
