"""The ``"hmm"`` engine: the trained system's own recogniser (the seed's eq. 5), on its own speech streams.

Viterbi over a loop of the context-independent unit models with the unit bigram, LM scale and insertion
penalty (:func:`torchlip.functional.decode.unit_loop_viterbi`), speech streams only (``[recognition]
streams``). It recognises the model's units directly (``phone_set = None``) and is only as speaker
independent as the model's training data; it takes no transcript. Long input is cut into chunks of at most
``[generation] max_chunk_seconds`` at the quietest frame near each chunk end.

:meth:`HMMRecognizer.fits` tells whether speech sounds like the model's training voice, for ``engine = "auto"``:
the *speaker fit* is the mean over frames of the best recognition state's speech-stream log-likelihood
(nats/frame, :meth:`HMMRecognizer.speaker_fit`); the speech fits when it is at most ``[recognition]
fit_margin`` below the training data's per-frame speech log-likelihood (the last recognition-model EM step
in ``model.json``'s training history; default margin 15). On the default model all 150 utterances of the
built-in voice score −86 to −116 against a training level of −108 (threshold −123); the real English
recordings in ``../shared/data`` (four speakers) −128 to −140.
"""

from __future__ import annotations

from typing import Dict, List

import torch
from torch import Tensor

from torchlip.corpus.labels import Segment
from torchlip.recognition.base import RecognizerError, Speech

__all__ = ["HMMRecognizer", "chunk_bounds"]


def chunk_bounds(energy: Tensor, max_frames: int, search: int = 200) -> List[tuple]:
    """Cut ``T`` frames into chunks of at most ``max_frames``, each cut at the lowest-``energy`` frame among the
    last ``search`` frames of the chunk (a pause, where one exists). Returns ``[(start, end), ...]``."""
    T = int(energy.shape[0])
    out, a = [], 0
    while T - a > max_frames:
        lo = a + max(1, max_frames - search)
        hi = a + max_frames
        cut = lo + int(torch.argmin(energy[lo:hi]))
        out.append((a, cut))
        a = cut
    out.append((a, T))
    return out


class HMMRecognizer:
    """Units of an :class:`~torchlip.system.hmm_system.HMMSystem` recognised from its speech streams (see the module
    docstring). ``recognition``: the model's ``[recognition]`` section (:class:`torchlip.config.RecognitionSection`:
    ``lm_scale``, ``insertion_penalty``, ``streams``, ``fit_margin``)."""

    name = "hmm"
    phone_set = None  # labels are the model's units

    def __init__(self, system, recognition, feature_config, frame_rate: float, max_chunk_seconds: float = 30.0):
        from torchlip.lm import bigram_matrix
        from torchlip.features.streams import MSD_STREAMS

        self.system = system
        self.recognition = recognition
        self.feature_config = feature_config
        self.frame_rate = float(frame_rate)
        self.max_chunk_seconds = float(max_chunk_seconds)
        rec = system.recognizer
        active = set()
        for s in self.recognition.streams:
            active |= set(MSD_STREAMS) if s == "lf0" else {s}
        rec.set_stream_weights(**{s: (1.0 if s in active else 0.0) for s in rec.stream_names})
        self.streams = sorted(active)
        self.log_bigram = bigram_matrix(system.lm, system.units)

    @property
    def training_fit(self):
        """Per-frame speech-stream log-likelihood of the training data under the recognition models (``None``
        when ``model.json`` has no training history)."""
        steps = [h for h in (self.system.meta.get("training") or {}).get("history", [])
                 if (h.get("streams") or {}).get("speech") is not None]
        rec = [h for h in steps if str(h.get("step", "")).startswith(("rec_mix", "embedded"))]
        return float(rec[-1]["streams"]["speech"]) if rec else None

    def speaker_fit(self, streams: Dict[str, Tensor]) -> float:
        """Mean over frames of the best recognition state's speech-stream log-likelihood (nats/frame)."""
        pool = self.system.recognizer.streams["speech"]
        with torch.no_grad():
            ll = pool(streams["speech"][None])
        ll = ll[0] if isinstance(ll, tuple) else ll
        return float(ll.max(-1).values.mean())

    def fits(self, streams: Dict[str, Tensor]) -> bool:
        """Whether the speech fits the model's training voice (see the module docstring); ``True`` when the model
        has no training history to compare with."""
        ref = self.training_fit
        margin = float(self.recognition.fit_margin)
        return ref is None or self.speaker_fit(streams) >= ref - margin

    def features(self, speech: Speech) -> Dict[str, Tensor]:
        """The model's streams ``{stream: (T, D)}`` of ``speech`` (``speech.features`` when the caller has them)."""
        if speech.features is not None:
            return speech.features
        from torchlip.corpus.cache import waveform_features
        from torchlip.features.streams import make_streams

        sp = waveform_features(speech.waveform, speech.sample_rate, self.feature_config)
        speech.features = make_streams(sp.speech, sp.lf0, sp.lf0_voiced)
        return speech.features

    def chunks(self, streams: Dict[str, Tensor]) -> List[tuple]:
        """Chunk bounds ``[(a, b), ...]`` of at most ``max_chunk_seconds``, cut at pauses."""
        energy = streams["speech"][:, self.feature_config.energy_column]
        return chunk_bounds(energy, int(self.max_chunk_seconds * self.frame_rate))

    def recognize_streams(self, streams: Dict[str, Tensor]) -> List[tuple]:
        """``[(unit id, start frame, end frame), ...]`` for one chunk of speech streams ``(T, D)``."""
        from torchlip.functional.decode import unit_loop_viterbi

        system = self.system
        rec = system.recognizer
        feats = {s: streams[s][None] for s in self.streams}
        feats, lengths = rec.check_features(feats)
        em = rec.state_log_emissions(rec.pool_log_likelihoods(feats))
        hs = rec.hmm_set
        d = unit_loop_viterbi(em, hs.log_transitions.detach(), hs.log_entry.detach(), hs.unit_offset,
                              hs.unit_num_states, self.log_bigram, lengths,
                              lm_scale=float(self.recognition.lm_scale),
                              insertion_penalty=float(self.recognition.insertion_penalty),
                              entry_width=hs.entry_width)
        units = list(d.units[0])
        if not units:  # no path at all (e.g. fewer frames than any unit needs): one silence unit
            return [(system.unit_index(system.silence or system.units[-1]), 0, int(lengths[0]))]
        return [(int(u), int(a), int(b)) for u, a, b in zip(units, d.starts[0], d.ends[0])]

    def recognize(self, speech: Speech) -> List[Segment]:
        """The model's units in ``speech``, with times in seconds."""
        if speech.text is not None:
            raise RecognizerError("the 'hmm' engine recognises the model's units and takes no transcript; "
                                  "use engine 'pocketsphinx' to align a transcript")
        streams = self.features(speech)
        shift = 1.0 / self.frame_rate
        out = []
        for a, b in self.chunks(streams):
            chunk = {s: x[a:b] for s, x in streams.items()}
            out += [Segment((a + s) * shift, (a + e) * shift, self.system.units[u]) for u, s, e in self.recognize_streams(chunk)]
        return out
