"""Rhubarb Lip Sync formats: timed lip units → mouth cues A–F (+ G, H, X), written as Rhubarb 1.14 does.

Shapes (Rhubarb's): A closed (M, B, P); B slightly open, clenched teeth (most consonants, "EE"); C open
("EH", "AE"); D wide open ("AA"); E slightly rounded ("AO", "ER"); F puckered ("UW", "OW", "W"); extended
G (F, V), H (long L), X (idle / rest). With a reduced ``extended_shapes`` set, G → A, H → C, X → A
(Rhubarb's basic-shape fallback).

Output semantics (matching Rhubarb 1.14's exporters, checked byte for byte against its real output):

* times in seconds with two decimals (Rhubarb's timeline is in centiseconds); the duration is the audio
  duration rounded *down* to 0.01 s; cues are contiguous from 0 to the duration;
* ``tsv``: ``start<TAB>shape`` per cue, then a last line ``duration<TAB>X`` (A without extended X);
* ``json``: ``{"metadata": {"soundFile", "duration"}, "mouthCues": [{"start", "end", "value"}, ...]}``;
* ``xml``: ``<rhubarbResult><metadata>…</metadata><mouthCues><mouthCue start= end=>S</mouthCue>…``;
* ``dat`` (Moho switch): ``MohoSwitch1`` then ``frame shape`` lines with ``frame = 1 + floor(fps·start)``
  (fps 24 by default), a cue on the previous cue's frame dropped, and a last closed-mouth line at the
  duration's frame; ``preston_blair`` renames shapes to Preston Blair's phoneme names.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

from torchlip.animation.io import atomic_write_text

__all__ = [
    "SHAPES",
    "PHONE_TO_SHAPE",
    "Cue",
    "read_units",
    "units_to_cues",
    "format_rhubarb",
    "write_rhubarb",
    "read_rhubarb",
    "RHUBARB_FORMATS",
]

SHAPES = "ABCDEFGHX"
BASIC_SHAPE = {"A": "A", "B": "B", "C": "C", "D": "D", "E": "E", "F": "F", "G": "A", "H": "C", "X": "A"}
PRESTON_BLAIR = {"A": "MBP", "B": "etc", "C": "E", "D": "AI", "E": "O", "F": "U", "G": "FV", "H": "L", "X": "rest"}
RHUBARB_FORMATS = {"rhubarb-tsv": "tsv", "rhubarb-json": "json", "rhubarb-xml": "xml", "moho-dat": "dat"}

_SILENCE = ("sil", "sp", "pau", "sil0", "#", "<s>", "</s>", "breath", "h#", "x", "silence", "")
# ARPAbet (stress digits stripped) and a few common names → Rhubarb shapes.
PHONE_TO_SHAPE = {
    **{p: "A" for p in ("m", "b", "p", "em")},
    **{p: "B" for p in ("k", "g", "s", "z", "t", "d", "n", "ng", "sh", "zh", "ch", "jh", "th", "dh", "y", "hh", "iy", "ih", "r", "dx", "nx", "en")},
    **{p: "C" for p in ("eh", "ae", "ah", "ey", "ax", "ix")},
    **{p: "D" for p in ("aa", "ay", "aw")},
    **{p: "E" for p in ("ao", "er", "oy", "axr")},
    **{p: "F" for p in ("uw", "uh", "ow", "w", "ux")},
    **{p: "G" for p in ("f", "v")},
    **{p: "H" for p in ("l", "el")},
    **{p: "X" for p in _SILENCE},
    # torchlip's generated-example shapes (torchlip.demo) and plain names
    "closed": "A", "half": "B", "open": "D", "round": "F", "rest": "X",
}


@dataclass(frozen=True)
class Cue:
    """A mouth cue from ``start`` to ``end`` centiseconds."""

    start: int
    end: int
    shape: str


def _cs(seconds: float) -> int:
    return int(round(seconds * 100))


def _fmt(cs: int) -> str:
    return f"{cs // 100}.{cs % 100:02d}"


def read_units(path: str | os.PathLike) -> tuple[list[tuple[float, float, str]], float | None]:
    """Timed units from a label file: ``[(start_s, end_s, label)]`` and a duration if the file has one.

    Accepted: Rhubarb JSON/XML/TSV output (cues as units); ``start end label`` lines (``.lab``, ``.txt``,
    ``.tsv``, ``.csv``; whitespace, tab or comma separated; ``#`` comments) in seconds, or in HTK's 100 ns
    units when every time is an integer (HTK ``.lab``/``.rec``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: units file not found")
    text = path.read_text(encoding="utf-8", errors="replace")
    suffix = path.suffix.lower()
    if suffix in (".json", ".xml"):
        cues, meta = read_rhubarb(path)
        return [(c.start / 100, c.end / 100, c.shape) for c in cues], meta.get("duration")
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[\s,]+", line) if p]
        if len(parts) == 2 and suffix == ".tsv":  # Rhubarb TSV: start shape
            rows.append((parts[0], None, parts[1], n))
            continue
        if len(parts) < 3:
            raise ValueError(f"{path}:{n}: expected 'start end label', got {line!r}")
        rows.append((parts[0], parts[1], parts[2], n))
    if not rows:
        raise ValueError(f"{path}: no units in the file")
    if rows[0][1] is None:  # Rhubarb TSV: each cue ends where the next starts; the last line is the end
        try:
            times = [float(r[0]) for r in rows]
        except ValueError as e:
            raise ValueError(f"{path}: bad time ({e})") from None
        return [(times[i], times[i + 1], rows[i][2]) for i in range(len(rows) - 1)], times[-1]
    htk = all(re.fullmatch(r"-?\d+", r[0]) and re.fullmatch(r"-?\d+", r[1]) for r in rows)
    scale = 1e7 if htk else 1.0  # HTK: 100 ns units
    units = []
    for s, e, label, n in rows:
        try:
            start, end = float(s) / scale, float(e) / scale
        except ValueError:
            raise ValueError(f"{path}:{n}: times must be numbers, got {s!r} {e!r}") from None
        if end < start or start < 0:
            raise ValueError(f"{path}:{n}: unit ends before it starts ({start} > {end})")
        units.append((start, end, label))
    return units, None


def _shape_of(label: str, mapping: dict[str, str] | None) -> str | None:
    if mapping is not None and label in mapping:
        return mapping[label]
    if label in SHAPES:
        return label
    key = re.sub(r"\d+$", "", label.lower())
    return PHONE_TO_SHAPE.get(key)


def units_to_cues(
    units: list[tuple[float, float, str]],
    duration: float | None = None,
    mapping: dict[str, str] | None = None,
    extended_shapes: str = "GHX",
    where: str = "units",
) -> tuple[list[Cue], int]:
    """Map timed units to contiguous Rhubarb cues; returns ``(cues, duration_cs)``.

    Labels map through ``mapping`` (label → shape), then Rhubarb letters, then :data:`PHONE_TO_SHAPE`
    (case-insensitive, stress digits dropped). Gaps and the time after the last unit become X; shapes
    outside ``extended_shapes`` fall back to their basic shape; neighbours with the same shape merge.
    ``duration`` defaults to the end of the last unit; it is rounded down to centiseconds.
    """
    bad = sorted({c for c in extended_shapes if c not in "GHX"})
    if bad:
        raise ValueError(f"extended shapes must be a subset of 'GHX', got {extended_shapes!r}")
    unknown = sorted({u[2] for u in units if _shape_of(u[2], mapping) is None})
    if unknown:
        raise ValueError(f"{where}: no mouth shape for label(s) {unknown[:12]}; give a --shape-map JSON (label -> A..H/X)")
    if duration is None:
        duration = max((u[1] for u in units), default=0.0)
    dur = int(duration * 100 + 1e-6)  # rounded down, as Rhubarb does
    allowed = set("ABCDEF") | set(extended_shapes)

    def target(shape):
        return shape if shape in allowed else BASIC_SHAPE[shape]

    timeline: list[list] = []  # [start, end, shape]
    t = 0
    for start, end, label in sorted(units, key=lambda u: u[0]):
        s, e = max(_cs(start), t), min(_cs(end), dur)
        if e <= s:
            continue
        if s > t:
            timeline.append([t, s, target("X")])
        timeline.append([s, e, target(_shape_of(label, mapping))])
        t = e
    if t < dur:
        timeline.append([t, dur, target("X")])
    merged: list[list] = []
    for seg in timeline:
        if merged and merged[-1][2] == seg[2]:
            merged[-1][1] = seg[1]
        else:
            merged.append(seg)
    return [Cue(*m) for m in merged], dur


def format_rhubarb(
    cues: list[Cue],
    duration_cs: int,
    fmt: str,
    sound_file: str = "",
    extended_shapes: str = "GHX",
    dat_fps: int = 24,
    preston_blair: bool = False,
) -> str:
    """The text of a Rhubarb export: ``fmt`` in ``tsv``, ``json``, ``xml``, ``dat``."""
    closed = "X" if "X" in extended_shapes else "A"
    if fmt == "tsv":
        return "".join(f"{_fmt(c.start)}\t{c.shape}\n" for c in cues) + f"{_fmt(duration_cs)}\t{closed}\n"
    if fmt == "json":
        lines = [
            "{",
            '  "metadata": {',
            f'    "soundFile": {json.dumps(sound_file, ensure_ascii=False)},',
            f'    "duration": {_fmt(duration_cs)}',
            "  },",
            '  "mouthCues": [',
        ]
        body = [f'    {{ "start": {_fmt(c.start)}, "end": {_fmt(c.end)}, "value": "{c.shape}" }}' for c in cues]
        return "\n".join(lines + [",\n".join(body)] if body else lines) + "\n  ]\n}\n"
    if fmt == "xml":
        out = [
            '<?xml version="1.0" encoding="utf-8"?>',
            "<rhubarbResult>",
            "  <metadata>",
            f"    <soundFile>{escape(sound_file)}</soundFile>",
            f"    <duration>{_fmt(duration_cs)}</duration>",
            "  </metadata>",
            "  <mouthCues>",
        ]
        out += [f"    <mouthCue start={quoteattr(_fmt(c.start))} end={quoteattr(_fmt(c.end))}>{c.shape}</mouthCue>" for c in cues]
        out += ["  </mouthCues>", "</rhubarbResult>"]
        return "\n".join(out) + "\n"
    if fmt == "dat":
        if not 24 <= dat_fps <= 100:
            raise ValueError(f"Moho .dat frame rate must be 24..100, got {dat_fps}")
        name = (lambda s: PRESTON_BLAIR[s]) if preston_blair else (lambda s: s)

        def frame(cs):
            return 1 + (dat_fps * cs) // 100

        out, last = ["MohoSwitch1"], 0
        for c in cues:
            f = frame(c.start)
            if f == last:
                continue
            out.append(f"{f} {name(c.shape)}")
            last = f
        f = frame(duration_cs)
        if f == last:
            f += 1
        out.append(f"{f} {name(closed)}")
        return "\n".join(out) + "\n"
    raise ValueError(f"unknown Rhubarb format {fmt!r} (tsv, json, xml, dat)")


def write_rhubarb(path: str | os.PathLike, cues: list[Cue], duration_cs: int, fmt: str, **kw) -> None:
    """:func:`format_rhubarb` written atomically to ``path``."""
    atomic_write_text(path, format_rhubarb(cues, duration_cs, fmt, **kw))


def read_rhubarb(path: str | os.PathLike) -> tuple[list[Cue], dict]:
    """Cues and metadata from a Rhubarb JSON or XML export."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix.lower() == ".json":
            d = json.loads(text)
            cues = [Cue(_cs(c["start"]), _cs(c["end"]), c["value"]) for c in d["mouthCues"]]
            return cues, dict(d.get("metadata", {}))
        if path.suffix.lower() == ".xml":
            import xml.etree.ElementTree as ET

            root = ET.fromstring(text)
            cues = [Cue(_cs(float(c.get("start"))), _cs(float(c.get("end"))), c.text.strip()) for c in root.iter("mouthCue")]
            meta = {}
            md = root.find("metadata")
            if md is not None:
                if md.find("soundFile") is not None:
                    meta["soundFile"] = md.find("soundFile").text or ""
                if md.find("duration") is not None:
                    meta["duration"] = float(md.find("duration").text)
            return cues, meta
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"{path}: not a Rhubarb export ({e})") from None
    raise ValueError(f"{path}: read_rhubarb reads .json or .xml")
