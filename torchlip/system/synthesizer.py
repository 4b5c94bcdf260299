"""Speech → lip trajectory with the trained HMM system (the seed's Fig. 1, synthesis side).

For each utterance:

1. speech streams from the waveform (:func:`torchlip.corpus.waveform_features`, the training front end);
2. recognition, by the model's ``[recognition] engine`` or the ``recognizer`` it was loaded with
   (:mod:`torchlip.recognition`): ``"hmm"`` (seed eq. 5) runs Viterbi over a loop of the context-independent
   unit models with the unit bigram, LM scale and insertion penalty, speech streams only
   (:class:`~torchlip.recognition.HMMRecognizer`); ``"pocketsphinx"`` recognises English phones speaker
   independently (or aligns a transcript), and its phones map to the model's units
   (:func:`~torchlip.recognition.phones_to_units`);
3. the recognised units in context (triphones, unseen ones answered by the trees) are force-aligned to the same
   speech with the tied context-dependent models, speech streams only: state durations follow the audio;
4. the lip stream's state Gaussians along that alignment give per-frame means and precisions of
   ``[static | Δ | Δ²]``, and MLPG (seed eq. 9–11) generates the static trajectory — mixtures by EM
   (:func:`~torchlip.functional.mlpg_em`), global variance on by config (:func:`~torchlip.functional.mlpg_gv`).

With an external recogniser (pocketsphinx) step 3 depends on ``[recognition] realign``. With a transcript
(``"transcript"``, the default) the units it gives, mapped to the model's, are aligned in blocks of 12 between
its unit boundaries as above: the sequence is right, and the model's speech streams refine the timing (each
unit's states spread evenly over pocketsphinx's spans closed the lips at 4 instead of 5 of the 6 bilabials of
``benchmarks/bench_english.py``). Without one the recognised sequence has errors, and letting the model's
speech streams, trained on another voice, move the boundaries of wrong units costs more than it gains: the
recogniser's spans are kept and each unit's states spread evenly over its span (on 60 utterances of a speaker
no model here heard, ``experiments/phonetic_settings.py``: lip-closing F1 27.6 against 22.1, opening r 0.25
against 0.09). ``"always"`` and ``"never"`` apply one rule to both.
With ``engine = "auto"`` the choice is made per utterance: the model's own recogniser where the speech fits
the voice it was trained on (:meth:`torchlip.recognition.HMMRecognizer.fits`), pocketsphinx otherwise and
whenever a transcript is given.

Long input (engine ``"hmm"``): recognition and alignment run on chunks of at most ``[generation] max_chunk_seconds``, cut at
the quietest frame (a pause) near each chunk end, so memory is bounded by the chunk length (the decoder's
backpointers are ``O(chunk frames × states)``); MLPG then runs once over the whole utterance (banded, linear
in its length), so there is no seam in the trajectory.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import torch
from torch import Tensor

from torchlip.config import model_config
from torchlip.corpus.labels import Segment
from torchlip.recognition import HMMRecognizer, Recognizer, RecognizerError, Speech, chunk_bounds
from torchlip.synthesis import LipSynthesizer, Synthesis
from torchlip.features.streams import SPEECH_STREAMS, make_streams
from torchlip.system.data import contexts
from torchlip.system.hmm_system import HMMSystem

__all__ = ["HMMLipSynthesizer", "chunk_bounds", "generate_lips"]


def generate_lips(log_weights: Tensor, means: Tensor, variances: Tensor, *, mixture: str = "em",
                  em_iterations: int = 5, gv: Optional[tuple] = None, gv_weight: float = 1.0,
                  gv_iterations: int = 20, windows=None) -> tuple:
    """MLPG along a state sequence. ``log_weights (T, M)``, ``means/variances (T, M, 3D)`` → ``(c (T, D), var (T, D))``.

    ``mixture="best"`` uses each frame's heaviest component; ``"em"`` maximises the mixture likelihood by EM.
    ``gv = (gv_mean (D,), gv_precision (D,))`` switches on generation with global variance.
    """
    from torchlip.functional import mlpg, mlpg_em, mlpg_gv, mlpg_variance
    from torchlip.windows import DELTA_WINDOWS

    windows = DELTA_WINDOWS if windows is None else windows
    T, M, KD = means.shape
    prec = 1.0 / variances
    if M == 1 or mixture == "best" or em_iterations == 0:
        k = log_weights.argmax(-1)
        mu = means.gather(1, k[:, None, None].expand(T, 1, KD))[:, 0]
        p = prec.gather(1, k[:, None, None].expand(T, 1, KD))[:, 0]
    else:
        # the EM solution's posterior-weighted statistics (HTS boundary rule), for GV or the final solve
        _, _, (mu, p) = mlpg_em(log_weights[None].double(), means[None].double(), prec[None].double(), windows,
                                max_iterations=em_iterations, return_statistics=True)
        mu, p = mu[0], p[0]
    mu, p = mu[None].double(), p[None].double()
    if gv is not None and gv_weight > 0:
        c = mlpg_gv(mu, p, gv[0].double(), gv[1].double(), windows, gv_weight=gv_weight, iterations=gv_iterations)
    else:
        c = mlpg(mu, p, windows)
    var = mlpg_variance(p, windows)
    return c[0].float(), var[0].float()


class HMMLipSynthesizer(LipSynthesizer):
    """:class:`~torchlip.synthesis.LipSynthesizer` for the multi-stream HMM system (see the module docstring)."""

    kind = "hmm"
    accepts_text = True

    def __init__(self, system: HMMSystem, recognizer=None):
        from torchlip.corpus.cache import FeatureConfig

        self.system = system
        meta = system.meta
        self.feature_config = FeatureConfig.from_dict(meta["features"])
        self.lip_names = tuple(meta["lip_names"])
        self.frame_rate = float(meta["frame_rate"])
        self.config = model_config(meta)  # the typed Config the model was trained with
        self.recognition = self.config.recognition
        self.generation = self.config.generation
        self.own_recognizer = HMMRecognizer(system, self.recognition, self.feature_config, self.frame_rate,
                                            self.generation.max_chunk_seconds)
        self.rec_streams = self.own_recognizer.streams
        self.log_bigram = self.own_recognizer.log_bigram
        self.auto = False  # engine "auto": per utterance, the own recogniser where the speech fits its voice
        self.recognizer = self.resolve_recognizer(recognizer if recognizer is not None else self.recognition.engine)
        gv = meta.get("gv")
        self.gv = None
        if gv is not None and self.generation.global_variance:
            self.gv = (torch.tensor(gv["mean"], dtype=torch.float64), torch.tensor(gv["precision"], dtype=torch.float64))

    @classmethod
    def _load(cls, model_dir: Path, meta: dict, recognizer=None, **kwargs) -> "HMMLipSynthesizer":
        if kwargs:
            raise TypeError(f"HMMLipSynthesizer.load: unexpected argument(s) {sorted(kwargs)}")
        return cls(HMMSystem.load(model_dir, meta), recognizer=recognizer)

    def save(self, model_dir) -> Path:
        """Write the system's model folder (:meth:`HMMSystem.save <torchlip.system.hmm_system.HMMSystem.save>`)."""
        return self.system.save(model_dir)

    def resolve_recognizer(self, recognizer) -> Recognizer:
        """The recogniser for ``recognizer``: an engine name (``"hmm"``: the model's own; ``"pocketsphinx"``;
        ``"auto"``: per utterance, the model's own where the speech fits its training voice
        (:meth:`~torchlip.recognition.HMMRecognizer.fits`), else pocketsphinx — when pocketsphinx is installed and
        the model's units come from phones; else always ``"hmm"``) or any :class:`~torchlip.recognition.Recognizer`."""
        from torchlip.recognition import make_recognizer, pocketsphinx_available

        if isinstance(recognizer, str):
            self.auto = False
            if recognizer == "auto":
                phones = self.config.units.inventory != "motion"
                self.auto = phones and pocketsphinx_available()
                recognizer = "pocketsphinx" if self.auto else "hmm"
            if recognizer == "hmm":
                return self.own_recognizer
            recognizer = make_recognizer(recognizer)
        if not isinstance(recognizer, Recognizer):
            raise TypeError(f"recognizer: expected an engine name or an object with name, phone_set and recognize(), "
                            f"got {type(recognizer).__name__}")
        if recognizer.phone_set is not None and self.config.units.inventory == "motion":
            raise RecognizerError("this model's units are data-driven motion units, which no phone maps to; "
                                  "use its own recogniser (engine 'hmm')")
        return recognizer

    @property
    def unit_shapes(self) -> Optional[dict]:
        """``{unit: Rhubarb shape}`` when the model's units come from phones (``None`` for motion units)."""
        from torchlip.units.maps import inventory_shapes

        inventory = self.config.units.inventory
        if inventory == "motion":
            return None
        return inventory_shapes(inventory, self.system.meta.get("phone_set") or "arpabet", self.system.silence)

    # -- steps ------------------------------------------------------------------------------------------------

    def recognize(self, streams: Dict[str, Tensor]) -> List[tuple]:
        """``[(unit id, start frame, end frame), ...]`` for one chunk of speech streams ``(T, D)`` (engine "hmm")."""
        return self.own_recognizer.recognize_streams(streams)

    def recognize_units(self, speech: Speech, n_frames: int) -> tuple:
        """Units of ``speech`` from the loaded (external) recogniser: ``(spans [(unit id, a, b)], phones)``,
        ``phones`` being the recogniser's own segments when they are phones (else ``[]``)."""
        from torchlip.recognition import phones_to_units, unit_spans

        segs = self.recognizer.recognize(speech)
        phone_set = self.recognizer.phone_set
        meta = self.system.meta
        if phone_set is None:
            units = segs
        else:
            units = phones_to_units(segs, phone_set, model_phone_set=meta.get("phone_set") or "arpabet",
                                    inventory=self.config.units.inventory, silence=self.system.silence,
                                    units=self.system.units)
        spans = unit_spans(units, n_frames, self.frame_rate, self.system.unit_index)
        if not spans:
            spans = [(self.system.unit_index(self.system.silence or self.system.units[-1]), 0, n_frames)]
        return spans, (list(segs) if phone_set is not None else [])

    def align(self, streams: Dict[str, Tensor], rec: Sequence[tuple], block: int = 12) -> Tensor:
        """State alignment ``(T,)`` (lip-pool ids) of the context-dependent models of the recognised units.

        ``rec``: ``[(unit id, start, end), ...]`` from :meth:`recognize`. The triphone sequence is aligned to
        the speech (speech streams only) in blocks of ``block`` units between the recogniser's unit boundaries,
        so the cost is ``O(T x block x states)`` instead of growing with the utterance's unit count; a block
        that cannot be traversed keeps the recogniser's spans with states spread evenly.
        """
        ctxs = self._contexts(rec)
        model = self.system.cd_model(ctxs)
        model.set_stream_weights(**{s: (1.0 if s in SPEECH_STREAMS else 0.0) for s in model.stream_names})
        lips_of = model.state_to_pool("lips")
        out = []
        for k in range(0, len(rec), block):
            part = rec[k : k + block]
            a, b = part[0][1], part[-1][2]
            feats = {s: streams[s][None, a:b] for s in SPEECH_STREAMS}
            v = model.align(feats, torch.arange(k, k + len(part))[None])
            ids = v.paths[0]
            if bool((ids < 0).any()):
                out.append(self._segment_states([(u, s - a, e - a) for u, s, e in part], ctxs[k : k + len(part)]))
            else:
                out.append(lips_of[ids])
        return torch.cat(out)

    def _synth_one(self, waveform: Tensor, sample_rate: int, text: Optional[str] = None) -> Synthesis:
        from torchlip.corpus.cache import waveform_features

        clock = time.perf_counter
        times = {"features": 0.0, "recognition": 0.0, "alignment": 0.0, "generation": 0.0}
        t0 = clock()
        rate = self.feature_config.model_rate
        waveform = self.resample(waveform, sample_rate)  # once, for the front end and an external recogniser
        sp = waveform_features(waveform, rate, self.feature_config)
        times["features"] += clock() - t0
        streams = make_streams(sp.speech, sp.lf0, sp.lf0_voiced)
        T = sp.speech.shape[0]
        if T < 1:
            raise ValueError("waveform: shorter than one analysis frame")
        pool_ids, segments, phones = [], [], []
        shift = 1.0 / self.frame_rate
        t0 = clock()
        own = self.recognizer is self.own_recognizer or (self.auto and text is None and self.own_recognizer.fits(streams))
        times["recognition"] += clock() - t0
        if own:
            if text is not None:
                raise RecognizerError("the 'hmm' engine recognises the model's units and takes no transcript; "
                                      "load the model with recognizer='pocketsphinx' to align a transcript")
            for a, b in self.own_recognizer.chunks(streams):
                chunk = {s: x[a:b] for s, x in streams.items()}
                t0 = clock()
                rec = self.recognize(chunk)
                t1 = clock()
                ids = self.align(chunk, rec)
                times["recognition"] += t1 - t0
                times["alignment"] += clock() - t1
                pool_ids.append(ids)
                segments += [Segment((a + s) * shift, (a + e) * shift, self.system.units[u]) for u, s, e in rec]
        else:
            t0 = clock()
            rec, phones = self.recognize_units(Speech(waveform, rate, text, features=streams), T)
            t1 = clock()
            mode = self.recognition.realign
            realign = mode == "always" or (mode == "transcript" and text is not None)
            pool_ids.append(self.align(streams, rec) if realign else self.span_states(rec))
            times["recognition"] += t1 - t0
            times["alignment"] += clock() - t1
            segments = [Segment(s * shift, e * shift, self.system.units[u]) for u, s, e in rec]
        t0 = clock()
        pid = torch.cat(pool_ids)
        pool = self.system.pools["lips"]
        means = pool.means.detach()[pid].float()
        variances = pool.log_variances.detach()[pid].float().exp()
        log_w = torch.log_softmax(pool.log_weights.detach()[pid].float(), -1)
        g = self.generation
        c, var = generate_lips(log_w, means, variances, mixture=g.mixture, em_iterations=g.em_iterations,
                               gv=self.gv, gv_weight=g.gv_weight, gv_iterations=g.gv_iterations,
                               windows=self.feature_config.windows)
        times["generation"] += clock() - t0
        self.last_timings = times
        return Synthesis(c, self.lip_names, self.frame_rate, units=segments, states=pid, variance=var, phones=phones,
                         phone_set=self.recognizer.phone_set if phones else None,
                         recognizer=(self.own_recognizer if own else self.recognizer).name)

    def resample(self, waveform: Tensor, sample_rate: int) -> Tensor:
        """``waveform`` at the front end's rate, exactly as :func:`torchlip.features.audio.resample` gives it, with
        the sinc kernel of each input rate computed once (it costs more than the filtering of a short clip)."""
        from torchlip.features.audio import RESAMPLE_OPTIONS

        rate = int(self.feature_config.model_rate)
        if int(sample_rate) == rate:
            return waveform
        cache = self.__dict__.setdefault("_resamplers", {})
        if sample_rate not in cache:
            import torchaudio

            cache[sample_rate] = torchaudio.transforms.Resample(int(sample_rate), rate, dtype=torch.float32, **RESAMPLE_OPTIONS)
        return cache[sample_rate](waveform.float())

    def _contexts(self, rec: Sequence[tuple]) -> list:
        """The recognised units in context: ``(left, unit, right)`` per unit (or the unit alone, ``context = "none"``)."""
        names = [self.system.units[u] for u, _, _ in rec]
        if self.config.units.context == "none":
            return [(n, n, n) for n in names]
        return contexts(names, self.system.silence or "#")

    def span_states(self, rec: Sequence[tuple]) -> Tensor:
        """Lip-pool ids ``(T,)`` of the recognised units in context on the recogniser's own spans, each unit's
        states spread evenly over its span (no alignment to the speech)."""
        return self._segment_states(rec, self._contexts(rec))

    def _segment_states(self, rec, ctxs) -> Tensor:
        """Lip-pool ids from unit spans alone: each unit's states spread evenly over its span."""
        leaves = self.system.tree_leaves(ctxs)["lips"]  # (L, E)
        E = leaves.shape[1]
        out = []
        for k, (_, a, b) in enumerate(rec):
            n = b - a
            pos = (torch.arange(n) * E) // max(n, 1)
            out.append(leaves[k, pos])
        return torch.cat(out)

    def _synth_batch(self, waveforms: List[Tensor], sample_rate: int, texts: Optional[Sequence] = None) -> List[Synthesis]:
        texts = [None] * len(waveforms) if texts is None else list(texts)
        return [self._synth_one(w, sample_rate, t) for w, t in zip(waveforms, texts)]
