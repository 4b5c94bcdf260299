"""The ``"pocketsphinx"`` engine: speaker-independent English phones from pocketsphinx 5.

pocketsphinx (CMU Sphinx; ``pip install 'torchlip[english]'``) ships a phonetically-tied-mixture (PTM) en-us
acoustic model (16 kHz), the CMU pronouncing dictionary and an ARPAbet phone bigram inside its wheel, so no
download happens at run time. Two modes:

* **phone recognition** (no transcript): pocketsphinx's *allphone* search — Viterbi over a loop of its
  phone models with the phone bigram ``en-us-phone.lm.bin``, weighted by :data:`PHONE_LM_WEIGHT` (0.8, not
  pocketsphinx's 6.5: chosen on the recorded lip closings of a speaker no model here was trained on,
  ``experiments/phonetic_settings.py``: closing F1 18.8 against 13.0 on 60 utterances; the phone error
  rate on the labelled English recordings rises from 67 % to 73 %, because a weak phone LM lets short
  phones through, and short bilabial closures are what animation needs);
* **forced alignment** (``Speech.text`` given): the words are looked up in the CMU dictionary, aligned to the
  speech (word level), then a second pass aligns their phones and states (pocketsphinx's
  ``set_align_text`` + ``set_alignment``). A transcript that cannot be aligned falls back to phone
  recognition with a :class:`~torchlip.recognition.TranscriptNotAligned` warning.

Every decoding pass starts from the decoder's initial front-end state (pocketsphinx otherwise carries its
noise estimate and cepstral mean over), so a clip's result does not depend on the clips decoded before it.
The speech is resampled to 16 kHz and peak-normalised before it reaches pocketsphinx (its cepstral mean
normalisation is per utterance, ``-cmn batch``). Labels are ARPAbet phones without stress, and ``sil`` for
pocketsphinx's silence and noise models (``SIL``, ``+NSN+``, ``+SPN+``, ...); times are pocketsphinx's
10 ms frames in seconds.
"""

from __future__ import annotations

import re
import warnings
from typing import Dict, List, Optional

import torch

from torchlip.corpus.labels import Segment
from torchlip.recognition.base import RecognizerError, Speech, TranscriptNotAligned

__all__ = ["PHONE_FRAME_STEP", "PHONE_LM_WEIGHT", "POCKETSPHINX_DEFAULTS", "PocketSphinxRecognizer", "RHUBARB_PHONETIC",
           "load_pocketsphinx", "words_of"]

INSTALL_HINT = "pip install 'torchlip[english]' (or pip install 'pocketsphinx>=5')"
SAMPLE_RATE = 16000
FRAME_RATE = 100.0  # pocketsphinx's -frate
# Rhubarb Lip Sync 1.14's phonetic recogniser: context-independent phone loop, a low phone-LM weight (its
# authors' choice for animation) and CMU's recommended beams: PocketSphinxRecognizer(**RHUBARB_PHONETIC).
# On the two Haskins sentences it finds more bilabials; on MOCHA and XRMB its phone error rate is higher
# (many short insertions): see benchmarks/bench_english.py and experiments/english_recognition.py.
RHUBARB_PHONETIC = {"allphone_ci": True, "lw": 0.8, "beam": 1e-20, "pbeam": 1e-20}
# The phone bigram's weight in phone recognition (pocketsphinx's -lw; its own default 6.5 is tuned for words).
PHONE_LM_WEIGHT = 0.8
# Phone recognition scores every second frame (pocketsphinx's -ds 2) at 0.7x the recognition time. On real lip
# closings (experiments/phonetic_settings.py), with the synthesizer's realignment it found more of them (F1 22.1
# against 18.8); on the recogniser's own spans (realign = "transcript", the default) fewer (27.6 against 31.1)
# with a better opening (r 0.25 against 0.21), and only it keeps speech -> trajectory within RTF 0.05.
PHONE_FRAME_STEP = 2
# pocketsphinx's own phone-recognition settings, for comparison: PocketSphinxRecognizer(**POCKETSPHINX_DEFAULTS)
POCKETSPHINX_DEFAULTS = {"lw": 6.5, "ds": 1}


def load_pocketsphinx():
    """The ``pocketsphinx`` module (5 or later), or :class:`RecognizerError` saying how to install it."""
    try:
        import pocketsphinx
    except ImportError as e:
        raise RecognizerError(f"the pocketsphinx recogniser needs the pocketsphinx package ({e}); {INSTALL_HINT}") from None
    if not hasattr(pocketsphinx.Decoder, "set_alignment"):
        raise RecognizerError(f"the pocketsphinx recogniser needs pocketsphinx 5 or later; {INSTALL_HINT}")
    return pocketsphinx


def words_of(text: str) -> List[str]:
    """Dictionary words of a transcript: lower case, punctuation dropped (apostrophes inside words kept)."""
    text = text.lower().replace("-", " ")
    return [w.strip("'") for w in re.findall(r"[a-z0-9']+", text) if w.strip("'")]


def _label(name: str) -> str:
    name = name.strip()
    if name.upper() == "SIL" or name.startswith("+") or name.startswith("<") or name.startswith("["):
        return "sil"
    return re.sub(r"[012]$", "", name.upper())


class PocketSphinxRecognizer:
    """ARPAbet phones with times from pocketsphinx (see the module docstring).

    ``pronunciations``: extra dictionary entries ``{word: "P R AH N"}`` (ARPAbet) for words of a transcript
    that the CMU dictionary lacks; ``phone_lm``: use pocketsphinx's phone bigram in phone recognition
    (``False``: a uniform phone loop); ``**decoder_options``: pocketsphinx ``Config`` settings, e.g.
    :data:`RHUBARB_PHONETIC`, :data:`POCKETSPHINX_DEFAULTS`, or ``topn=2`` to trade accuracy for speed;
    phone recognition takes ``lw`` = :data:`PHONE_LM_WEIGHT` and ``ds`` = :data:`PHONE_FRAME_STEP` unless they
    set them (:attr:`phone_options`).
    """

    name = "pocketsphinx"
    phone_set = "arpabet"

    def __init__(self, pronunciations: Optional[Dict[str, str]] = None, phone_lm: bool = True, **decoder_options):
        self.pronunciations = {k.lower(): v for k, v in (pronunciations or {}).items()}
        self.phone_lm = phone_lm
        self.decoder_options = dict(decoder_options)
        self._decoders = {}
        self._initial_cmn = {}

    @property
    def phone_options(self) -> dict:
        """The pocketsphinx settings phone recognition runs with: the defaults of this version
        (:data:`PHONE_LM_WEIGHT`, :data:`PHONE_FRAME_STEP`) under the ``decoder_options`` given, and whether the
        phone bigram is used (what a cache of recognised labels must be keyed by)."""
        return {"lw": PHONE_LM_WEIGHT, "ds": PHONE_FRAME_STEP, **self.decoder_options, "phone_lm": self.phone_lm}

    # -- the decoders -----------------------------------------------------------------------------------------

    def _new_decoder(self, defaults=None):
        ps = load_pocketsphinx()
        opts = {"lm": None, "loglevel": "FATAL", **(defaults or {}), **self.decoder_options}
        try:
            d = ps.Decoder(ps.Config(**opts))
        except (RuntimeError, ValueError, KeyError) as e:
            raise RecognizerError(f"pocketsphinx: cannot start the decoder with {opts} ({e})") from None
        for w, pron in self.pronunciations.items():
            d.add_word(w, pron.upper(), False)
        self._initial_cmn[id(d)] = d.get_cmn()
        return d

    @property
    def decoder(self):
        """The pocketsphinx ``Decoder`` of phone recognition (built on first use: loading the model takes
        about half a second)."""
        if "phones" not in self._decoders:
            d = self._new_decoder({"lw": PHONE_LM_WEIGHT, "ds": PHONE_FRAME_STEP})
            ps = load_pocketsphinx()
            d.add_allphone_file("phones", ps.get_model_path("en-us/en-us-phone.lm.bin") if self.phone_lm else None)
            d.activate_search("phones")
            self._decoders["phones"] = d
        return self._decoders["phones"]

    @property
    def aligner(self):
        """The pocketsphinx ``Decoder`` of forced alignment: a decoder of its own, because after an allphone
        search pocketsphinx 5.1's word alignment can begin with an empty ``<s>`` that its state alignment
        then fails on."""
        if "align" not in self._decoders:
            self._decoders["align"] = self._new_decoder()
        return self._decoders["align"]

    @staticmethod
    def pcm(speech: Speech) -> bytes:
        """16 kHz, 16-bit little-endian mono samples of ``speech`` (resampled, peak-normalised to 0.9)."""
        import torchaudio

        w = speech.waveform.detach().float().cpu().reshape(-1)
        if speech.sample_rate != SAMPLE_RATE:
            w = torchaudio.functional.resample(w, int(speech.sample_rate), SAMPLE_RATE)
        peak = float(w.abs().max()) if w.numel() else 0.0
        if peak > 0:
            w = w * (0.9 / peak)
        return (w * 32767.0).round().clamp(-32768, 32767).to(torch.int16).numpy().astype("<i2").tobytes()

    def _decode(self, d, pcm: bytes) -> None:
        # every pass starts from the decoder's initial front-end state: pocketsphinx otherwise carries its
        # noise estimate and cepstral mean over from the previous utterance, and the result depends on history
        d.reinit_feat()
        d.set_cmn(self._initial_cmn[id(d)])
        d.start_utt()
        d.process_raw(pcm, full_utt=True)
        d.end_utt()

    # -- the two modes ----------------------------------------------------------------------------------------

    def recognize(self, speech: Speech) -> List[Segment]:
        """ARPAbet phone segments (seconds) of ``speech``: aligned to ``speech.text`` if it has one."""
        pcm = self.pcm(speech)
        if speech.text is not None and words_of(speech.text):
            segs = self.align(pcm, speech.text)
            if segs:
                return segs
            n = len(words_of(speech.text))
            warnings.warn(TranscriptNotAligned(f"pocketsphinx found no alignment of its {n} word{'s' * (n != 1)} to "
                                               f"the {speech.duration:.2f} s of speech"), stacklevel=2)
        return self.recognize_phones(pcm)

    def recognize_phones(self, pcm: bytes) -> List[Segment]:
        """Phone recognition (allphone search) of 16 kHz 16-bit ``pcm``."""
        d = self.decoder
        self._decode(d, pcm)
        out = [Segment(s.start_frame / FRAME_RATE, (s.end_frame + 1) / FRAME_RATE, _label(s.word)) for s in d.seg()]
        return out or [Segment(0.0, len(pcm) / 2 / SAMPLE_RATE, "sil")]

    def check_words(self, text: str) -> List[str]:
        """The transcript's dictionary words; :class:`RecognizerError` naming the words the dictionary lacks."""
        words = words_of(text)
        d = self.aligner
        missing = [w for w in dict.fromkeys(words) if d.lookup_word(w) is None]
        if missing:
            raise RecognizerError(
                f"transcript: {len(missing)} word(s) not in the CMU dictionary: {missing[:10]}; spell them as "
                "dictionary words or give their ARPAbet pronunciations (PocketSphinxRecognizer(pronunciations=...))"
            )
        return words

    def align(self, pcm: bytes, text: str) -> List[Segment]:
        """Forced alignment of ``text`` to ``pcm``: phone segments, or ``[]`` if pocketsphinx finds no path."""
        words = self.check_words(text)
        d = self.aligner
        try:
            d.set_align_text(" ".join(words))
            self._decode(d, pcm)
            if d.hyp() is None:
                return []
            d.set_alignment()
            self._decode(d, pcm)
            al = d.get_alignment()
        except RuntimeError:
            return []
        if al is None:
            return []
        return [Segment(p.start / FRAME_RATE, (p.start + p.duration) / FRAME_RATE, _label(p.name)) for p in al.phones()]
