"""Recognisers for synthesis: speech (and optionally its transcript) → timed phones or units.

``[recognition] engine`` picks one: ``"hmm"`` (the model's own units from its speech streams,
:class:`HMMRecognizer`) or ``"pocketsphinx"`` (speaker-independent English phones, :class:`PocketSphinxRecognizer`,
needs ``pip install 'torchlip[english]'``). Both satisfy :class:`Recognizer`; any object that does can be given
to ``LipSynthesizer.load(dir, recognizer=...)``.
"""

from torchlip.recognition.base import Recognizer, RecognizerError, Speech, TranscriptNotAligned
from torchlip.recognition.hmm import HMMRecognizer, chunk_bounds
from torchlip.recognition.pocketsphinx import PocketSphinxRecognizer
from torchlip.recognition.units import phones_to_units, unit_spans

__all__ = ["ENGINES", "Recognizer", "RecognizerError", "Speech", "TranscriptNotAligned", "HMMRecognizer",
           "PocketSphinxRecognizer",
           "chunk_bounds", "make_recognizer", "phones_to_units", "unit_spans", "pocketsphinx_available"]

ENGINES = ("hmm", "pocketsphinx")


def pocketsphinx_available() -> bool:
    """Whether the pocketsphinx engine can run (the package is installed)."""
    import importlib.util

    try:
        return importlib.util.find_spec("pocketsphinx") is not None
    except (ImportError, ValueError, AttributeError):  # e.g. sys.modules["pocketsphinx"] = None
        return False


def make_recognizer(engine: str, **options) -> Recognizer:
    """A model-independent recogniser by engine name (``"pocketsphinx"``); ``"hmm"`` belongs to a model and is
    made by its synthesizer."""
    if engine == "pocketsphinx":
        return PocketSphinxRecognizer(**options)
    if engine == "hmm":
        raise RecognizerError("the 'hmm' engine is the model's own recogniser: load the model with recognizer='hmm'")
    raise RecognizerError(f"unknown recognition engine {engine!r}; expected one of {list(ENGINES)}")
