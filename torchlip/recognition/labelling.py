"""Phone labels for unlabelled corpora from a speaker-independent recogniser (``[units] labels``).

A corpus without phone labels (STEM-E2VA, any folder of recordings with motion) can still be trained with the
seed's labelled-data recipe: each training utterance is labelled by a recogniser that needs no training on it
(pocketsphinx's phone recognition, :class:`~torchlip.recognition.PocketSphinxRecognizer`), and the recipe then
runs exactly as on hand-labelled data (phones → the configured inventory, triphones, trees). The labels are
cached as JSON beside the feature cache, keyed by the utterance's file digest and the recogniser's settings,
and written atomically.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import List, Optional

from torchlip.corpus.labels import Segment

__all__ = ["LABELLERS", "recognized_labels"]

LABELLERS = ("pocketsphinx",)
_RECOGNIZERS: dict = {}  # one per labeller and process: starting a pocketsphinx decoder takes half a second


def _recognizer(name: str):
    if name not in LABELLERS:
        raise ValueError(f"[units] labels = {name!r}: known labellers {list(LABELLERS)}")
    if name not in _RECOGNIZERS:
        from torchlip.recognition import PocketSphinxRecognizer

        _RECOGNIZERS[name] = PocketSphinxRecognizer()
    return _RECOGNIZERS[name]


def recognized_labels(utt, labeller: str, cache_dir: Optional[os.PathLike] = None, recognizer=None) -> List[Segment]:
    """ARPAbet phone segments (seconds) of ``utt``'s audio from ``labeller``, cached under
    ``cache_dir/labels-<labeller>/`` when given (key: SHA-256 of the utterance's files and the settings)."""
    from torchlip.recognition.base import Speech

    rec = recognizer if recognizer is not None else _recognizer(labeller)
    options = getattr(rec, "phone_options", None)
    if options is None:
        options = {**getattr(rec, "decoder_options", {}), "phone_lm": getattr(rec, "phone_lm", None)}
    settings = json.dumps({"labeller": labeller, "options": options}, sort_keys=True, default=str)
    path = None
    if cache_dir is not None:
        key = hashlib.sha256((utt.digest() + settings).encode()).hexdigest()[:32]
        path = Path(cache_dir) / f"labels-{labeller}" / f"{utt.id}-{key}.json"
        if path.is_file():
            return [Segment(float(a), float(b), str(c)) for a, b, c in json.loads(path.read_text())]
    audio = utt.load_audio()
    segs = rec.recognize(Speech(audio.waveform[0], audio.sample_rate))
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump([[s.start, s.end, s.label] for s in segs], f)
        os.replace(tmp, path)
    return list(segs)
