"""Recognised phones → the model's units, and units → frame spans on the model's feature grid.

A recogniser's phones (e.g. pocketsphinx's ARPAbet) reach a model trained on another phone set (the built-in
corpus: German SAMPA, eVis units) in two steps: :func:`torchlip.units.crossmap.map_phone` to the model's
phone set (lips first), then the model's unit inventory (:func:`torchlip.units.get_inventory`), silence to
the model's silence unit — the same rule that made the training labels (:func:`torchlip.corpus.labels.phone_units`).
Consecutive equal units merge, as they do in training. Models with data-driven motion units have no phone
map: they can only use their own recogniser.
"""

from __future__ import annotations

from typing import List, Sequence

from torchlip.corpus.labels import Segment, merge_segments, unit_frames
from torchlip.recognition.base import RecognizerError

__all__ = ["phones_to_units", "unit_spans"]


def phones_to_units(segments: Sequence[Segment], phone_set: str, *, model_phone_set: str, inventory: str,
                    silence: str, units: Sequence[str]) -> List[Segment]:
    """Timed phones of ``phone_set`` → timed units of a model (inventory ``inventory`` over ``model_phone_set``,
    unit names ``units``, silence unit ``silence``); gaps between phones become silence, equal neighbours merge."""
    from torchlip.units import UnknownPhoneError, get_inventory, get_phone_set
    from torchlip.units.crossmap import map_phone

    if inventory == "motion":
        raise RecognizerError("this model's units are data-driven motion units, which no phone maps to; "
                              "use its own recogniser (engine 'hmm')")
    inv = get_inventory(inventory, model_phone_set)
    target = get_phone_set(model_phone_set)
    known = set(units)
    out: List[Segment] = []
    t = 0.0
    for s in sorted(segments, key=lambda s: s.start):
        try:
            p = target.lookup(map_phone(s.label, phone_set, model_phone_set))
        except UnknownPhoneError as e:
            raise RecognizerError(f"recognised label {s.label!r} at {s.start:.2f} s: {e}") from None
        u = silence if (silence and p.is_silence) else inv.unit(p)
        if u not in known:
            raise RecognizerError(f"phone {s.label!r} maps to unit {u!r}, which the model does not have ({list(units)})")
        if s.start > t + 1e-9 and silence:
            out.append(Segment(t, s.start, silence))
        out.append(Segment(max(s.start, t), max(s.end, t), u))
        t = max(t, s.end)
    return merge_segments([s for s in out if s.end > s.start])


def unit_spans(segments: Sequence[Segment], n_frames: int, frame_rate: float, index) -> List[tuple]:
    """``[(unit id, start frame, end frame), ...]`` covering ``0..n_frames`` exactly: boundaries rounded to the
    nearest frame, units that round to no frame dropped, equal neighbours merged; ``index(name) -> id``."""
    if not segments:
        return []
    spans = unit_frames(list(segments), n_frames, 1.0 / frame_rate)
    out: List[list] = []
    for seg, (a, b) in zip(segments, spans):
        if b <= a:
            continue
        u = index(seg.label)
        if out and out[-1][0] == u:
            out[-1][2] = b
        elif out and out[-1][2] != a:  # a dropped unit left a hole: the previous unit covers it
            out[-1][2] = a
            out.append([u, a, b])
        else:
            out.append([u, a, b])
    if out:
        out[0][1], out[-1][2] = 0, n_frames
    return [tuple(x) for x in out]
