"""The recogniser interface of synthesis: speech (and optionally its transcript) → timed labels.

A recogniser is anything with a ``name``, a ``phone_set`` and a ``recognize`` method (:class:`Recognizer`, a
``typing.Protocol``)::

    segments = recognizer.recognize(Speech(waveform, sample_rate, text="the birch canoe"))
    # [Segment(start_s, end_s, label), ...], contiguous or with gaps, in time order

``phone_set`` says what the labels are: the name of a :mod:`torchlip.units` phone set (``"arpabet"`` for
pocketsphinx), whose phones the synthesizer maps to the model's units (:mod:`torchlip.recognition.units`),
or ``None`` when the labels already are the model's units (the HMM system's own recogniser).

The engines: ``"hmm"`` (:class:`~torchlip.recognition.hmm.HMMRecognizer`, the model's own speech streams)
and ``"pocketsphinx"`` (:class:`~torchlip.recognition.pocketsphinx.PocketSphinxRecognizer`, speaker
independent English); :func:`~torchlip.recognition.make_recognizer` builds one by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Protocol, runtime_checkable

from torch import Tensor

from torchlip.corpus.labels import Segment

__all__ = ["Speech", "Recognizer", "RecognizerError", "TranscriptNotAligned"]


class RecognizerError(ValueError):
    """A recogniser that cannot run (missing package, unknown words) or a request it cannot serve."""


class TranscriptNotAligned(UserWarning):
    """Warned by a recogniser whose transcript could not be aligned to the speech and that recognised the speech
    without it: ``reason`` says why, ``instead`` what it did (a command prints them as one line)."""

    def __init__(self, reason: str, instead: str = "recognising phones instead"):
        self.reason, self.instead = reason, instead
        super().__init__(f"the transcript could not be aligned ({reason}); {instead}")


@dataclass
class Speech:
    """One utterance to recognise: a mono float ``waveform (samples,)`` at ``sample_rate`` Hz, and optionally
    its ``text`` (words; a recogniser that takes one force-aligns it instead of recognising freely).

    ``features`` carries what the caller has already computed from the waveform (the synthesizer's speech
    streams, ``{stream: (T, D)}``), so that a recogniser using the same front end does not compute it twice.
    """

    waveform: Tensor
    sample_rate: int
    text: Optional[str] = None
    features: Optional[dict] = field(default=None, repr=False)

    @property
    def duration(self) -> float:
        return int(self.waveform.shape[-1]) / float(self.sample_rate)


@runtime_checkable
class Recognizer(Protocol):
    """Speech → timed labels (see the module docstring)."""

    name: str
    phone_set: Optional[str]

    def recognize(self, speech: Speech) -> List[Segment]:
        ...
