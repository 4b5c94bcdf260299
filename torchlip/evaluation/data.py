"""From a model directory to evaluation pairs: the test utterances, their reference features and units,
and the model's synthesis of their audio.

* Test set: ``model.json``'s ``corpus.test_ids`` in ``corpus.root`` (``"demo"``: the built-in corpus), or
  every utterance with motion of another corpus folder (``data``).
* Reference: the static lip features of :class:`torchlip.corpus.FeatureCache` with the model's feature
  configuration (the synthesis runs the same front end, so frame ``t`` of both is the same time).
* Reference units: the phone labels mapped with :func:`torchlip.units.to_units` (phone set: the config's
  ``units.phone_set``, else the corpus's ``corpus.json`` ``phone_set``, else ARPAbet); silence phones
  become ``units.silence`` when it is non-empty; consecutive identical units are merged. Recognised
  units: the model's segments with triphone context stripped (``a-b+c`` → ``b``), merged the same way.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Iterator, Optional

from torchlip.corpus.labels import Segment, merge_segments, phone_units
from torchlip.evaluation.report import EvaluationError, UtterancePair, align_pair

__all__ = ["model_info", "load_synthesizer", "feature_config", "screen_policy", "config_of", "test_corpus", "split_seen", "phone_set_of", 
           "recognized_units", "synthesize_pairs"]


def _meta(model_dir) -> dict:
    from torchlip.synthesis import read_model_json

    try:
        return read_model_json(model_dir)
    except (FileNotFoundError, ValueError) as e:
        raise EvaluationError(str(e)) from None


def config_of(meta: dict, model_dir=None):
    """The model's typed :class:`~torchlip.config.Config` (:func:`torchlip.config.model_config`)."""
    from torchlip.config import ConfigError, model_config

    try:
        return model_config(meta, f"{model_dir}/model.json" if model_dir else "model.json")
    except ConfigError as e:
        raise EvaluationError(str(e)) from None


def model_info(model_dir) -> dict:
    """``{"dir", "name", "kind", "lip_names", "inventory", "corpus"}`` of a checked model directory."""
    meta = _meta(model_dir)
    return {"dir": str(model_dir), "name": Path(model_dir).resolve().name, "kind": meta.get("kind"),
            "lip_names": list(meta.get("lip_names") or []),
            "inventory": config_of(meta, model_dir).units.inventory,
            "corpus": (meta.get("corpus") or {}).get("root")}


def load_synthesizer(model_dir):
    """``(LipSynthesizer, meta)``; a missing or foreign directory raises :class:`EvaluationError`."""
    from torchlip.synthesis import LipSynthesizer

    meta = _meta(model_dir)
    try:
        return LipSynthesizer.load(model_dir), meta
    except ImportError as e:
        raise EvaluationError(f"{model_dir}: a {meta.get('kind')!r} model, which this torchlip cannot load ({e})") from None
    except (OSError, ValueError, KeyError, RuntimeError) as e:  # missing or damaged weight files
        raise EvaluationError(f"{model_dir}: cannot load the model ({type(e).__name__}: {e})") from None


def feature_config(meta: dict):
    """The model's :class:`~torchlip.features.FeatureConfig` (``model.json`` ``features``)."""
    from torchlip.features.frontend import FeatureConfig

    return FeatureConfig.from_dict(meta.get("features") or {})


def test_corpus(meta: dict, data: Optional[str] = None, model_dir=None):
    """The utterances to evaluate (see the module docstring)."""
    from torchlip.corpus import Corpus, CorpusError, open_corpus
    from torchlip.corpus.readers import open_corpora

    where = data if data is not None else f"{model_dir}/model.json corpus.root"
    c = meta.get("corpus") or {}
    try:
        if data is not None:
            if not Path(data).is_dir():
                raise EvaluationError(f"{data}: no such data folder")
            corpus = open_corpus(data)
        else:
            if not c.get("root"):
                raise EvaluationError(f"{model_dir}: model.json names no corpus; pass --data DIR")
            corpus = open_corpora(c.get("roots") or [c["root"]], c.get("layout") or None)
    except CorpusError as e:
        raise EvaluationError(f"{where}: {e}") from None
    if data is None:
        ids = list(c.get("test_ids") or [])
        if not ids:
            raise EvaluationError(f"{model_dir}: model.json lists no test utterances (corpus.test_ids); pass --data DIR")
        missing = [i for i in ids if i not in corpus.ids]
        if missing:
            raise EvaluationError(f"{where}: test utterances {missing[:5]} are not in the corpus {corpus.root}")
        corpus = Corpus(corpus.name, corpus.root, [corpus[i] for i in ids], corpus.layout)
    with_motion = [u for u in corpus if u.has_motion]
    if not with_motion:
        raise EvaluationError(f"{where}: none of its {len(corpus)} utterances has lip motion; the evaluation "
                              "compares the synthesis with recorded motion")
    return corpus


def split_seen(meta: dict, corpus):
    """``(unseen, seen)``: the utterances of ``corpus`` whose ids are not / are among the ones the model was
    trained on (``model.json`` ``corpus.train_ids``), so that a folder holding the training data is not scored
    as if it were held out."""
    from torchlip.corpus import Corpus

    trained = set((meta.get("corpus") or {}).get("train_ids") or [])
    unseen = [u for u in corpus if u.id not in trained]
    seen = [u for u in corpus if u.id in trained]
    return (Corpus(corpus.name, corpus.root, unseen, corpus.layout),
            Corpus(corpus.name, corpus.root, seen, corpus.layout))


def phone_set_of(meta: dict, corpus) -> str:
    configured = config_of(meta).units.phone_set
    if configured:
        return configured
    f = Path(corpus.root) / "corpus.json"
    if f.is_file():
        try:
            ps = json.loads(f.read_text()).get("phone_set")
        except (UnicodeDecodeError, json.JSONDecodeError, AttributeError):
            ps = None
        if ps:
            return ps
    return "arpabet"


def recognized_units(segments) -> list:
    from torchlip.units import parse_triphone

    return merge_segments([Segment(s.start, s.end, parse_triphone(s.label)[1]) for s in segments])


def screen_policy(meta: dict):
    """The model's ``[corpus]`` screening thresholds (:class:`~torchlip.corpus.ScreenPolicy`), defaults where absent."""
    return config_of(meta).corpus.screen_policy(feature_config(meta).tolerance)


def synthesize_pairs(synth, meta: dict, corpus, cache_dir=None, progress: bool = True,
                     report=None) -> Iterator[UtterancePair]:
    """:class:`UtterancePair` for every usable utterance of ``corpus`` (progress on stderr when ``progress``: a bar
    on a terminal, a few plain lines otherwise, :func:`torchlip.progress.progress`).

    Each utterance is screened as in training (:func:`torchlip.corpus.screen.judge` with the model's
    thresholds); one that cannot be scored (unreadable files, no lip motion, too little valid motion, audio
    that the synthesizer refuses) is left out and recorded in ``report`` (a
    :class:`~torchlip.corpus.ScreenReport`), masked and warned ones are scored and recorded.
    """
    from torchlip.corpus import FeatureCache, ScreenReport, judge
    from torchlip.progress import progress as show_progress
    from torchlip.units import UnknownPhoneError

    cfg = config_of(meta)
    inventory, silence = cfg.units.inventory, cfg.units.silence
    fc = feature_config(meta)
    policy = cfg.corpus.screen_policy(fc.tolerance)
    report = report if report is not None else ScreenReport("test")
    report.total += len(corpus)
    cache = FeatureCache(cache_dir or cfg.features.cache, fc)
    phone_set = phone_set_of(meta, corpus)
    frame_rate = 1.0 / fc.frame_shift
    warned = False
    for utt in show_progress(corpus, desc="evaluate", unit="utt", enabled=progress):
        files = [str(f) for f in utt.files]
        try:
            feats = cache.get(utt)
        except Exception as e:
            report.add(utt.id, "exclude", str(e) or type(e).__name__, files)
            continue
        decisions = judge(feats.quality, policy)
        if feats.lips is None:
            decisions.append(("exclude", "no lip motion"))
        for action, reason in decisions:
            report.add(utt.id, action, reason, files)
        if any(a == "exclude" for a, _ in decisions):
            continue
        D = len(feats.lip_names) // 3
        try:
            audio = utt.load_audio()
            if getattr(synth, "speakers", None) is not None:  # a pooled model: a known voice by its moments
                synth.speaker = utt.speaker if utt.speaker in synth.speakers.speakers else None
            out = synth.synth(audio.waveform, audio.sample_rate)
        except ValueError as e:  # AudioError and the synthesizer's input checks
            report.add(utt.id, "exclude", f"not synthesised: {e}", files)
            continue
        if abs(float(out.frame_rate) - frame_rate) > 1e-6 * frame_rate:
            raise EvaluationError(f"{utt.id}: the model synthesises at {out.frame_rate} frames/s, the features are at "
                                  f"{frame_rate:g}")
        ref_units = None
        if feats.labels and inventory and inventory != "motion":
            try:
                ref_units = phone_units(feats.labels, inventory, phone_set, silence, source=utt.id)
            except (UnknownPhoneError, KeyError, ValueError) as e:
                if not warned:
                    print(f"evaluate.py: {utt.id}: no reference units ({e}); %Corr/%Acc left out", file=sys.stderr)
                    warned = True
        rec_units = recognized_units(out.units) if out.units else None
        yield align_pair(utt.id, feats.lips[:, :D], feats.lip_names[:D], out.trajectory.detach().cpu(),
                         out.lip_names, frame_rate, feats.lips_valid, ref_units, rec_units)
