"""Time-aligned labels: HTK ``.lab`` (read and written), seconds-based ``.lab`` (MOCHA, XRMB), Praat TextGrid.

HTK label files hold ``start end label`` per line with times in units of 100 ns (``10_000_000`` per
second); MOCHA-TIMIT and XRMB use the same three columns in seconds. :func:`read_lab` tells them apart
(``units="auto"``: all times integers and the last end time above 1000 means HTK units), or takes
``units="htk"`` / ``units="seconds"``. TextGrids are read and written with the ``textgrid`` package
(optional dependency, imported on use).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import List, NamedTuple, Optional, Sequence

import torch
from torchlip.io import atomic_path, atomic_write_text

__all__ = [
    "LabelError",
    "Segment",
    "read_lab",
    "write_htk_lab",
    "read_textgrid",
    "write_textgrid",
    "frame_labels",
    "segments_from_frames",
    "merge_segments",
    "phone_units",
    "unit_frames",
    "HTK_UNITS_PER_SECOND",
]

HTK_UNITS_PER_SECOND = 10_000_000


class LabelError(ValueError):
    """A label file that cannot be parsed (names the file and line)."""


class Segment(NamedTuple):
    start: float  # seconds
    end: float  # seconds
    label: str


def read_lab(path, units: str = "auto") -> list[Segment]:
    """Read ``start end label`` lines (HTK 100 ns units or seconds); blank lines and ``#`` comments skipped.

    Lines with only ``end label`` (some aligners omit the start) continue from the previous end.
    """
    path = Path(path)
    if units not in ("auto", "htk", "seconds"):
        raise ValueError(f"units: expected 'auto', 'htk' or 'seconds', got {units!r}")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise LabelError(f"{path}: cannot read label file ({e})") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#") or s == ".":
            continue
        parts = s.split()
        try:
            if len(parts) >= 3:
                a, b, lab = parts[0], parts[1], parts[2]
                rows.append((a, b, lab))
            elif len(parts) == 2:
                rows.append((None, parts[0], parts[1]))
            else:
                raise ValueError
            float(rows[-1][1])
            if rows[-1][0] is not None:
                float(rows[-1][0])
        except ValueError:
            raise LabelError(f"{path}:{n}: expected 'start end label', got {line!r}") from None
    if not rows:
        return []
    if units == "auto":
        nums = [r[1] for r in rows] + [r[0] for r in rows if r[0] is not None]
        ints = all(x.lstrip("-").isdigit() for x in nums)
        units = "htk" if ints and float(rows[-1][1]) > 1000 else "seconds"
    scale = 1.0 / HTK_UNITS_PER_SECOND if units == "htk" else 1.0
    out, prev = [], 0.0
    for a, b, lab in rows:
        start = float(a) * scale if a is not None else prev
        end = float(b) * scale
        if end < start:
            raise LabelError(f"{path}: segment {lab!r} ends before it starts ({start} > {end})")
        out.append(Segment(start, end, lab))
        prev = end
    return out


def write_htk_lab(path, segments: Sequence[Segment]) -> None:
    """Write HTK ``.lab`` (times rounded to 100 ns) atomically."""
    lines = []
    for s in segments:
        a = int(round(s.start * HTK_UNITS_PER_SECOND))
        b = int(round(s.end * HTK_UNITS_PER_SECOND))
        if any(c.isspace() for c in s.label) or not s.label:
            raise LabelError(f"{path}: label {s.label!r} is empty or contains white space")
        lines.append(f"{a} {b} {s.label}\n")
    atomic_write_text(Path(path), "".join(lines))


def _textgrid():
    try:
        import textgrid
    except ImportError:
        raise ImportError("reading/writing TextGrids needs the 'textgrid' package: pip install textgrid") from None
    return textgrid


def read_textgrid(path, tier: Optional[str] = None) -> list[Segment]:
    """Intervals of one interval tier (by name; default: a tier named phones/phone/segments, else the first).

    Empty intervals are returned with label ``""``; callers usually map them to silence.
    """
    tg_mod = _textgrid()
    path = Path(path)
    try:
        tg = tg_mod.TextGrid.fromFile(str(path))
    except Exception as e:
        raise LabelError(f"{path}: unreadable TextGrid ({e})") from None
    tiers = [t for t in tg.tiers if isinstance(t, tg_mod.IntervalTier)]
    if not tiers:
        raise LabelError(f"{path}: no interval tier")
    if tier is not None:
        found = [t for t in tiers if t.name == tier]
        if not found:
            raise LabelError(f"{path}: no interval tier named {tier!r} (have {[t.name for t in tiers]})")
        t = found[0]
    else:
        pref = [t for t in tiers if t.name.lower() in ("phones", "phone", "segments", "phonemes")]
        t = pref[0] if pref else tiers[0]
    return [Segment(float(i.minTime), float(i.maxTime), (i.mark or "").strip()) for i in t.intervals]


def write_textgrid(path, segments: Sequence[Segment], tier: str = "phones") -> None:
    """Write one interval tier atomically."""
    tg_mod = _textgrid()
    path = Path(path)
    if not segments:
        raise LabelError(f"{path}: no segments to write")
    tg = tg_mod.TextGrid(minTime=segments[0].start, maxTime=segments[-1].end)
    it = tg_mod.IntervalTier(name=tier, minTime=segments[0].start, maxTime=segments[-1].end)
    for s in segments:
        it.add(s.start, s.end, s.label)
    tg.append(it)
    with atomic_path(path) as tmp:
        tg.write(str(tmp))


def frame_labels(segments: Sequence[Segment], n_frames: int, frame_shift: float = 0.01, fill: str = "sil") -> list[str]:
    """Label of the segment covering each frame time ``t * frame_shift`` (``fill`` where none does)."""
    out = [fill] * n_frames
    for s in segments:
        a = max(0, int(math.ceil(s.start / frame_shift - 1e-9)))
        b = min(n_frames, int(math.ceil(s.end / frame_shift - 1e-9)))
        for t in range(a, b):
            out[t] = s.label
    return out


def segments_from_frames(labels: Sequence, frame_shift: float = 0.01) -> list[Segment]:
    """Run-length segments ``[t0 * shift, t1 * shift)`` from a per-frame label sequence (str or int)."""
    if isinstance(labels, torch.Tensor):
        labels = labels.tolist()
    out = []
    start = 0
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[start]:
            out.append(Segment(start * frame_shift, t * frame_shift, str(labels[start])))
            start = t
    return out


def merge_segments(segments: Sequence[Segment]) -> list[Segment]:
    """Consecutive segments with one label joined into one (start of the first, end of the last); times as
    ``float``, labels as ``str``."""
    out: list[Segment] = []
    for s in segments:
        label = str(s.label)
        if out and out[-1].label == label:
            out[-1] = Segment(out[-1].start, float(s.end), label)
        else:
            out.append(Segment(float(s.start), float(s.end), label))
    return out


def unit_frames(segments: Sequence[Segment], n_frames: int, frame_shift: float) -> list[tuple]:
    """Frame spans ``[a, b)`` of consecutive segments on the feature grid (frame t at ``t * shift``).

    Boundaries are rounded to the nearest frame; the first span starts at 0 and the last ends at ``n_frames``.
    """
    spans = []
    for i, s in enumerate(segments):
        a = 0 if i == 0 else int(round(s.start / frame_shift))
        b = n_frames if i == len(segments) - 1 else int(round(s.end / frame_shift))
        spans.append((min(a, n_frames), min(max(b, a), n_frames)))
    return spans


def phone_units(segments: Sequence[Segment], inventory: str, phone_set: str, silence: str = "sil",
                source: str = "") -> List[Segment]:
    """Phone segments → merged unit segments of ``inventory``: a phone of ``phone_set`` becomes its unit, a silence
    phone ``silence`` (``""``: the inventory's own mapping); neighbours of one unit merge (:func:`merge_segments`).
    The rule of the HMM recipe's training labels and of ``evaluate.py``'s reference units; an unknown phone
    raises, naming ``source``."""
    from torchlip.units.phones import UnknownPhoneError, get_phone_set
    from torchlip.units.visemes import get_inventory

    inv = get_inventory(inventory, phone_set)
    ps = get_phone_set(phone_set)
    out = []
    for s in segments:
        try:
            p = ps.lookup(s.label)
        except UnknownPhoneError as e:
            raise ValueError(f"{source}: label {s.label!r} at {s.start:.3f} s is not a phone of {ps.name} ({e})") from None
        u = silence if (silence and p.is_silence) else inv.unit(p)
        out.append(Segment(s.start, s.end, u))
    return merge_segments(out)
