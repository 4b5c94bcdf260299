"""Real English with the shipped default model: do the lips close at real bilabials, and how fast?

    python benchmarks/bench_english.py [--model models/default] [--data ../shared/data/haskins-ieee]
                                       [--engines hmm pocketsphinx pocketsphinx+text] [--repeats 3]

On the two Haskins IEEE sentences (*The birch canoe slid on the smooth planks*, a female and a male speaker,
never heard by the model; 6 labelled bilabials B, M, P in their PHONES tables) it synthesises the lip
trajectory with each recognition engine and prints, per engine:

* **bilabials closed**: labelled B/M/P phones with a closing of the generated opening within 50 ms of the
  phone (a closing as in :func:`torchlip.metrics.closure_events`: the first frame of a run at or below
  ``close`` entered from above ``open``, ≥ 2 frames);
* **stray closings**: closings more than 50 ms away from every labial phone (B M P F V W);
* **A cues**: bilabials overlapped (±50 ms) by an A (closed) cue of the Rhubarb cues ``torchlip animate``
  writes for the same synthesis (:func:`torchlip.animation.rhubarb.synthesis_cues`);
* **opening on vowels / bilabials**: the generated opening's mean over the frames of the labelled vowels and
  of the labelled bilabials (mm; the lips should open on vowels);
* **RTF**: compute seconds / audio seconds of speech → trajectory (``synth.synth``: features, recognition,
  alignment, MLPG), the best of ``--repeats`` after one untimed warm-up call, per stage and in total.

The closing thresholds are the model speaker's: ``close = P5 + 0.15 (P95 − P5)``, ``open = P5 + 0.30 (P95 −
P5)`` of the recorded opening of the model's held-out training-corpus utterances, because the generated
trajectory is in that speaker's millimetres (the recorded Haskins speakers' are not comparable).
``pocketsphinx+text`` aligns the sentence stored in each file (``Utterance.load_text()``) (Rhubarb's ``--dialogFile``);
``pocketsphinx/rhubarb`` recognises phones with Rhubarb's phonetic-recogniser settings
(:data:`torchlip.recognition.pocketsphinx.RHUBARB_PHONETIC`). Rhubarb 1.14's
figures on the same clips (``../shared/reference/rhubarb-1.14/haskins``): A cues over 2 of 6 bilabials
(pocketSphinx recogniser), 5 of 6 (phonetic); RTF 1.26 and 0.146 with one recognition thread.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
BILABIALS = {"B", "M", "P"}
LABIALS = BILABIALS | {"F", "V", "W"}
VOWELS = {"AA", "AE", "AH", "AO", "AW", "AY", "EH", "ER", "EY", "IH", "IY", "OW", "OY", "UH", "UW"}
TOLERANCE = 0.05  # s


def model_thresholds(model_dir: Path, cache_dir: str | None):
    """Closing thresholds from the recorded opening of the model's held-out utterances (its own speaker)."""
    from torchlip.corpus import FeatureCache
    from torchlip.evaluation.data import feature_config, test_corpus
    from torchlip.metrics import closure_thresholds
    from torchlip.synthesis import read_model_json

    meta = read_model_json(model_dir)
    fc = feature_config(meta)
    cache = FeatureCache(cache_dir or (meta["config"].get("features") or {}).get("cache") or "out/cache", fc)
    openings = [cache.get(u).lips[:, 0] for u in test_corpus(meta, model_dir=model_dir)]
    return closure_thresholds(torch.cat(openings))


def near(t: float, segs, tol: float = TOLERANCE) -> bool:
    return any(s.start - tol <= t <= s.end + tol for s in segs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "haskins-ieee"))
    ap.add_argument("--engines", nargs="+", default=["hmm", "pocketsphinx", "pocketsphinx+text", "pocketsphinx/rhubarb", "auto"],
                    help="engine names (+text: align the file's sentence; pocketsphinx/rhubarb: Rhubarb's phonetic settings)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", default=None, help="feature cache of the model's corpus (default: its config's)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args(argv)
    import torchlip  # noqa: F401  (its compiled dependencies may reset torch's thread count)
    from torchlip import LipSynthesizer
    from torchlip.animation.rhubarb import synthesis_cues
    from torchlip.corpus import open_corpus
    from torchlip.metrics import closure_events

    if args.threads:
        torch.set_num_threads(args.threads)
    model = Path(args.model)
    if not (model / "model.json").is_file():
        print(f"no model at {model}; train one with python train.py", file=sys.stderr)
        return 2
    if not Path(args.data).is_dir():
        print(f"no Haskins recordings at {args.data}", file=sys.stderr)
        return 2
    th = model_thresholds(model, args.cache)
    corpus = open_corpus(args.data)
    clips = []
    for u in corpus:
        a = u.load_audio()
        phones = [s._replace(label=s.label.rstrip("012").upper()) for s in u.load_labels()]
        clips.append((u.id, a, phones, u.load_text()))
    n_bil = sum(s.label in BILABIALS for _, _, ph, _ in clips for s in ph)
    print(f"model {model}; closing thresholds (model speaker) close {th.close:.2f}, open {th.open:.2f} mm; "
          f"{len(clips)} clips, {n_bil} bilabials; torch threads {torch.get_num_threads()}")
    for engine in args.engines:
        name, _, mode = engine.partition("+")
        if name == "pocketsphinx/rhubarb":  # Rhubarb 1.14's phonetic-recogniser settings
            from torchlip.recognition.pocketsphinx import RHUBARB_PHONETIC, PocketSphinxRecognizer

            synth = LipSynthesizer.load(model, recognizer=PocketSphinxRecognizer(**RHUBARB_PHONETIC))
        else:
            synth = LipSynthesizer.load(model, recognizer=name)
        closed = stray = a_cues = 0
        on = {"vowels": [], "bilabials": []}
        audio_s = 0.0
        best = {}
        for uid, a, phones, sentence in clips:
            text = sentence if mode == "text" else None
            synth.synth(a.waveform, a.sample_rate, text=text)  # warm-up: decoder start, numba, caches
            runs = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                out = synth.synth(a.waveform, a.sample_rate, text=text)
                runs.append((time.perf_counter() - t0, dict(getattr(synth, "last_timings", {}))))
            total, stages = min(runs, key=lambda r: r[0])
            audio_s += a.waveform.shape[-1] / a.sample_rate
            for k, v in {"total": total, **stages}.items():
                best[k] = best.get(k, 0.0) + v
            ev = closure_events(out.trajectory[:, 0], th).double() / out.frame_rate
            bil = [s for s in phones if s.label in BILABIALS]
            lab = [s for s in phones if s.label in LABIALS]
            hits = [s for s in bil if any(s.start - TOLERANCE <= t <= s.end + TOLERANCE for t in ev.tolist())]
            strays = [t for t in ev.tolist() if not near(t, lab)]
            cues, _ = synthesis_cues(out, a.waveform.shape[-1] / a.sample_rate)
            a_spans = [(c.start / 100, c.end / 100) for c in cues if c.shape == "A"]
            with_a = [s for s in bil if any(x < s.end + TOLERANCE and y > s.start - TOLERANCE for x, y in a_spans)]
            closed, stray, a_cues = closed + len(hits), stray + len(strays), a_cues + len(with_a)
            op = out.trajectory[:, 0]
            for key, segs in (("vowels", [s for s in phones if s.label in VOWELS]), ("bilabials", bil)):
                for s in segs:
                    on[key].append(op[int(s.start * out.frame_rate) : max(int(s.end * out.frame_rate), int(s.start * out.frame_rate) + 1)])
            print(f"  {engine:18s} {uid}: bilabials closed {len(hits)}/{len(bil)} "
                  f"({', '.join(f'{s.label}@{s.start:.2f}' + ('+' if s in hits else '-') for s in bil)}), "
                  f"stray closings {len(strays)} {[round(t, 2) for t in strays]}, A cues {len(with_a)}/{len(bil)}; "
                  f"units: {' '.join(x.label for x in out.units)}")
        rtf = {k: v / audio_s for k, v in best.items()}
        mean = {k: float(torch.cat(v).mean()) for k, v in on.items()}
        print(f"{engine:20s} bilabials closed {closed}/{n_bil}, stray closings {stray}, A cues {a_cues}/{n_bil}; "
              f"opening on vowels {mean['vowels']:.1f} mm, on bilabials {mean['bilabials']:.1f} mm; "
              f"RTF {rtf['total']:.3f} (" + ", ".join(f"{k} {v:.3f}" for k, v in rtf.items() if k != "total") + ")")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
