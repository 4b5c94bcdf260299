"""The held-out score a training run prints: the model on its own test split, as ``evaluate.py`` scores it.

:func:`held_out` is :func:`~torchlip.evaluation.data.synthesize_pairs` + :func:`~torchlip.evaluation.evaluate_pairs`
on ``model.json``'s ``corpus.test_ids`` (screened as in training; what could not be scored is in
``screening``), plus the synthesis real-time factor of the loop (audio seconds per second of synthesis,
the first call's kernel compilation excluded).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import List, Optional

import torch

__all__ = ["held_out", "held_out_line", "evaluate_split", "split_summary"]


def held_out(model_dir, *, tolerance: int = 2, thresholds: str = "utterance", cache_dir=None) -> Optional[dict]:
    """``{"summary", "utterances", "screening", "synthesis_rtf"}`` of the model on its test split; ``None``
    when ``model.json`` lists no test utterances."""
    from torchlip.corpus import ScreenReport
    from torchlip.evaluation.data import load_synthesizer, synthesize_pairs, test_corpus
    from torchlip.evaluation.report import EvaluationError, evaluate_pairs

    model_dir = Path(model_dir)
    synth, meta = load_synthesizer(model_dir)
    if not (meta.get("corpus") or {}).get("test_ids"):
        return None
    corpus = test_corpus(meta, None, model_dir)
    warm = next((u for u in corpus if u.has_motion), corpus[0])
    try:  # the first call compiles the kernels: not part of the timing
        a = warm.load_audio()
        synth.synth(a.waveform[:, : a.sample_rate], a.sample_rate)
    except ValueError:
        pass  # an unusable first utterance is screened (and named) below
    screening = ScreenReport("test")
    audio_s = 0.0
    t0 = time.perf_counter()
    pairs = []
    for p in synthesize_pairs(synth, meta, corpus, cache_dir, progress=False, report=screening):
        pairs.append(p)
        audio_s += p.n_frames / p.frame_rate
    seconds = time.perf_counter() - t0
    if not pairs:
        raise EvaluationError(f"{model_dir}: none of the {len(corpus)} test utterances can be scored: "
                              + "; ".join(f.describe() for f in screening.of("exclude")))
    ev = evaluate_pairs(pairs, tolerance, thresholds=thresholds)
    return {"summary": ev["summary"], "utterances": ev["utterances"], "screening": screening,
            "synthesis_rtf": seconds / max(audio_s, 1e-9)}


def held_out_line(res: dict) -> str:
    """One line: ``held-out (N utterances): closure score ... opening r = ... (mean per utterance ...)``."""
    s = res["summary"]
    key = "opening" if "opening" in s["lip_names"] else s["lip_names"][0]
    r, r_u = s["correlation"][key], s["per_utterance_mean"]["correlation"][key]
    return (f"held-out ({s['n_utterances']} utterances): closure score {s['closure_score']:.1f} "
            f"(precision {100 * s['closure_precision']:.1f}, F1 {100 * s['closure_f1']:.1f}), {key} r = {r:.3f} "
            f"(mean per utterance {r_u:.3f}), synthesis RTF {res['synthesis_rtf']:.4f}")


@torch.no_grad()
def evaluate_split(synth, items: List[dict], batch_size: int = 8) -> Optional[dict]:
    """The evaluation summary (:func:`torchlip.evaluation.evaluate_pairs`: closure scores, RMSE, pooled and
    per-utterance r, dynamic range) of a frame-level model (a :class:`~torchlip.synthesis.FrameSynthesizer`) on
    ``items`` (:func:`torchlip.corpus.frame_items`) — the same scores as ``evaluate.py``, computed from the cached
    features instead of the audio. ``None`` when no item has two valid lip frames."""
    from torchlip.evaluation import align_pair, evaluate_pairs

    D = len(synth.lip_names)
    pairs = []
    for s in range(0, len(items), batch_size):
        chunk = items[s: s + batch_size]
        outs = synth.synth_features([it["speech"] for it in chunk], [it["lf0"] for it in chunk],
                                    [it["voiced"] for it in chunk])
        for it, o in zip(chunk, outs):
            if int(it["valid"].sum()) >= 2:
                pairs.append(align_pair(it["id"], it["y"][:, :D], synth.lip_names, o.trajectory, synth.lip_names,
                                        synth.frame_rate, it["valid"]))
    return evaluate_pairs(pairs)["summary"] if pairs else None


def split_summary(metrics: Optional[dict], motion, what: str = "") -> str:
    """One line of :func:`evaluate_split`'s figures for a training log: the opening's (else the first lip
    feature's) RMSE and r, the closure score; ``what`` names the model after the utterance count."""
    if not metrics:
        return "held-out test split: no utterance with lip motion to score"
    key = "opening" if "opening" in motion else motion[0]
    return (f"held-out test split ({metrics['n_utterances']} utterances){what}: {key} RMSE {metrics['rmse'][key]:.3f}, "
            f"r {metrics['correlation'][key]:.3f} (mean per utterance "
            f"{metrics['per_utterance_mean']['correlation'][key]:.3f}); closure score {metrics['closure_score']:.1f} "
            f"(F1 {100 * metrics['closure_f1']:.1f})")
