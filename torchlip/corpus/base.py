"""The corpus abstraction: lazy :class:`Utterance` records grouped in a :class:`Corpus`.

An utterance knows its files and how to load its audio, marker trajectories and labels; nothing is read
until asked. A corpus selects train/test subsets with a glob on utterance ids (``test_glob``), writes a
JSON manifest (ids, speakers, files with sizes and SHA-256), and computes features through a
content-keyed cache (:mod:`torchlip.corpus.cache`).
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, NamedTuple, Optional, Sequence, Union

import torch

from torchlip.corpus.labels import Segment
from torchlip.features.audio import Audio
from torchlip.io import atomic_write_text

__all__ = ["CorpusError", "LipSpec", "Motion", "Utterance", "Corpus", "file_digest"]


class CorpusError(ValueError):
    """A corpus folder or file that does not have the expected layout or content."""


@dataclass(frozen=True)
class LipSpec:
    """Which markers give the two lip features and how "forward" is oriented.

    ``left``/``right`` given: ``[opening, width]``; else ``[opening, protrusion]`` along ``forward_axis``
    (times ``forward_sign``) relative to ``reference`` (a marker name, or ``None`` for head-frame coordinates).
    """

    ul: str = "UL"
    ll: str = "LL"
    left: Optional[str] = None
    right: Optional[str] = None
    reference: Optional[str] = None
    forward_axis: int = 0
    forward_sign: float = 1.0

    @property
    def has_width(self) -> bool:
        return self.left is not None and self.right is not None


class Motion(NamedTuple):
    markers: dict  # name -> (T, C) float64 tensor, NaN where the tracker lost the marker
    rate: float  # frames per second
    lips: LipSpec

    @property
    def n_frames(self) -> int:
        return next(iter(self.markers.values())).shape[0]

    @property
    def duration(self) -> float:
        return self.n_frames / self.rate

    def lip_markers(self) -> dict:
        """Keyword arguments ``ul, ll, left, right, reference`` for :func:`torchlip.features.lip_features`."""
        s = self.lips
        get = lambda k: None if k is None else self._get(k)
        out = dict(ul=get(s.ul), ll=get(s.ll), reference=get(s.reference))
        if s.has_width:
            out.update(left=get(s.left), right=get(s.right))
        return out

    def _get(self, name):
        if name not in self.markers:
            raise CorpusError(f"motion has no marker {name!r} (has {sorted(self.markers)})")
        return self.markers[name]


def file_digest(path: Union[str, os.PathLike], chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's content (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


@dataclass
class Utterance:
    """One recording. ``load_*`` read the files on demand; ``files`` are what its features depend on."""

    id: str
    speaker: str
    files: tuple
    _audio: Callable[[], Audio] = field(repr=False)
    _motion: Optional[Callable[[], Motion]] = field(default=None, repr=False)
    _labels: Optional[Callable[[], list]] = field(default=None, repr=False)
    meta: dict = field(default_factory=dict)
    _text: Optional[Callable[[], Optional[str]]] = field(default=None, repr=False)

    def load_audio(self) -> Audio:
        return self._audio()

    @property
    def has_motion(self) -> bool:
        return self._motion is not None

    @property
    def has_labels(self) -> bool:
        return self._labels is not None

    def load_motion(self) -> Motion:
        if self._motion is None:
            raise CorpusError(f"{self.id}: no motion data")
        return self._motion()

    def load_labels(self) -> Optional[list[Segment]]:
        return None if self._labels is None else self._labels()

    def load_text(self) -> Optional[str]:
        """The words spoken, where the corpus stores them (a transcript for forced alignment), else ``None``."""
        return None if self._text is None else self._text()

    def digest(self) -> str:
        """SHA-256 over the content of all of :attr:`files` (in order)."""
        h = hashlib.sha256()
        for f in self.files:
            h.update(str(Path(f).name).encode())
            h.update(file_digest(f).encode())
        return h.hexdigest()


class Corpus(Sequence):
    """An ordered, lazily loaded set of utterances of one layout."""

    def __init__(self, name: str, root: Union[str, os.PathLike], utterances: Sequence[Utterance], layout: str = ""):
        self.name = name
        self.root = Path(root)
        self.layout = layout
        self.utterances = list(utterances)
        ids = [u.id for u in self.utterances]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise CorpusError(f"{self.root}: duplicate utterance ids {dup[:5]}")
        self._index = {u.id: i for i, u in enumerate(self.utterances)}

    def __len__(self) -> int:
        return len(self.utterances)

    def __getitem__(self, key):
        if isinstance(key, str):
            if key not in self._index:
                raise KeyError(f"{self.name}: no utterance {key!r}")
            return self.utterances[self._index[key]]
        if isinstance(key, slice):
            return Corpus(self.name, self.root, self.utterances[key], self.layout)
        return self.utterances[key]

    def __iter__(self) -> Iterator[Utterance]:
        return iter(self.utterances)

    def __repr__(self) -> str:
        return f"Corpus({self.name!r}, layout={self.layout!r}, {len(self)} utterances, root={str(self.root)!r})"

    @property
    def ids(self) -> list[str]:
        return [u.id for u in self.utterances]

    @property
    def speakers(self) -> list[str]:
        return sorted({u.speaker for u in self.utterances})

    def select(self, pattern: Union[str, Sequence[str]], invert: bool = False) -> "Corpus":
        """Utterances whose id matches the glob(s) (``fnmatch``, case-sensitive); ``invert`` for the rest."""
        pats = [pattern] if isinstance(pattern, str) else list(pattern)
        keep = [u for u in self.utterances if any(fnmatch.fnmatchcase(u.id, p) for p in pats) != invert]
        return Corpus(self.name, self.root, keep, self.layout)

    def split(self, test_glob: Union[str, Sequence[str]]) -> tuple["Corpus", "Corpus"]:
        """``(train, test)``: test = ids matching ``test_glob`` (e.g. ``"*1[4-6]"``), train = the rest.

        Raises :class:`CorpusError` if either side is empty.
        """
        test = self.select(test_glob)
        train = self.select(test_glob, invert=True)
        if len(test) == 0 or len(train) == 0:
            raise CorpusError(
                f"{self.name}: test_glob {test_glob!r} selects {len(test)} of {len(self)} utterances "
                "(both train and test must be non-empty)"
            )
        return train, test

    def manifest(self, digests: bool = True) -> dict:
        """JSON-able description: corpus name/layout/root and, per utterance, id, speaker, files (size, sha256)."""
        utts = []
        for u in self.utterances:
            files = []
            for f in u.files:
                p = Path(f)
                entry = {"path": os.path.relpath(p, self.root) if p.is_relative_to(self.root) else str(p),
                         "bytes": p.stat().st_size}
                if digests:
                    entry["sha256"] = file_digest(p)
                files.append(entry)
            utts.append({"id": u.id, "speaker": u.speaker, "files": files, "has_motion": u.has_motion,
                         "has_labels": u.has_labels, **({"meta": u.meta} if u.meta else {})})
        return {"name": self.name, "layout": self.layout, "root": str(self.root), "utterances": utts}

    def write_manifest(self, path: Union[str, os.PathLike], digests: bool = True) -> Path:
        """Write :meth:`manifest` as JSON (temp file + ``os.replace``)."""
        path = Path(path)
        atomic_write_text(path, json.dumps(self.manifest(digests), indent=1, sort_keys=True))
        return path
