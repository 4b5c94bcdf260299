"""Real-time factor of speech → lip trajectory (``LipSynthesizer.synth``), per stage, on real and built-in audio.

    python benchmarks/bench_synth.py [--model models/default] [--source demo|stem|haskins|all]
                                     [--seconds 60] [--repeats 3] [--threads N] [--recognizer hmm|pocketsphinx|auto]

Two ways of calling, as users call it, each timed after one untimed warm-up call (numba compilation,
decoder start, resampling kernels):

* **long**: the source's utterances joined into one waveform of ``--seconds`` at their own rate, one call;
* **clips**: every utterance of 2–5 s on its own, one call each (batch of one); RTF = the sum of the
  compute seconds over the sum of the audio seconds.

RTF = compute seconds / audio seconds, the median over ``--repeats``, per stage (``synth.last_timings``:
features, recognition, alignment, generation) and in total. Sources: ``demo`` (the built-in corpus's
held-out utterances, 16 kHz), ``stem`` (STEM-E2VA speaker CXY in ``../shared/data``, real speech recorded at
48 kHz, never heard by the default model), ``haskins`` (the two Haskins IEEE sentences, real English).
Targets: RTF ≤ 0.01 (long) and ≤ 0.015 (clips), front end included, with the model's own recogniser
(``--recognizer hmm``). The ``pocketsphinx`` engine adds pocketsphinx's phone search (its own target,
RTF ≤ 0.05 on clips, is ``benchmarks/bench_english.py``'s).

Rhubarb Lip Sync 1.14, measured on this kind of machine (not here: it is not installed), on the same
Haskins clips with one recognition thread: RTF 1.26 (pocketSphinx recogniser), 0.146 (phonetic); on one 60 s
file with 2 threads 0.23 and 0.031.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


def source_audio(name: str, meta: dict):
    """``[(id, waveform (N,), sample_rate)]`` of a source."""
    from torchlip.corpus import open_corpus

    if name == "demo":
        corpus = open_corpus(meta["corpus"]["root"], meta["corpus"].get("layout") or None)
        ids = meta["corpus"]["test_ids"] or corpus.ids
    else:
        root = SHARED / {"stem": "stem-e2va", "haskins": "haskins-ieee"}[name]
        if not root.is_dir():
            return []
        corpus = open_corpus(root)
        ids = corpus.ids
    out = []
    for i in ids:
        a = corpus[i].load_audio()
        out.append((i, a.waveform[0], a.sample_rate))
    return out


def timed(synth, w, sr, repeats):
    """Median total seconds and the per-stage seconds of the median run."""
    synth.synth(w, sr)  # warm-up
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        synth.synth(w, sr)
        runs.append((time.perf_counter() - t0, dict(getattr(synth, "last_timings", {}))))
    runs.sort(key=lambda r: r[0])
    return runs[len(runs) // 2]


def report(label, seconds, total, stages, target):
    parts = ", ".join(f"{k} {v / seconds:.4f}" for k, v in stages.items())
    print(f"  {label:<44} RTF {total / seconds:.4f} ({parts}) target <= {target}: "
          f"{'met' if total / seconds <= target else 'NOT met'}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--source", default="all", choices=["demo", "stem", "haskins", "all"])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--recognizer", default="hmm", help="hmm (the model's own), pocketsphinx or auto")
    args = ap.parse_args()
    import torchlip  # noqa: F401  (importing its compiled dependencies may reset torch's thread count)

    if args.threads:
        torch.set_num_threads(args.threads)
    model = Path(args.model)
    if not (model / "model.json").exists():
        print(f"no model at {model}: training configs/default.toml first")
        subprocess.run([sys.executable, str(ROOT / "train.py"), "--out", str(model), "--quiet"], check=True, cwd=ROOT)
    meta = json.loads((model / "model.json").read_text())
    tr = meta.get("training", {})
    print(f"model {model}: {meta['config']['units']['inventory']} units, trained in {tr.get('seconds', float('nan')):.0f} s; "
          f"recogniser {args.recognizer}; torch threads {torch.get_num_threads()}")

    from torchlip import LipSynthesizer

    synth = LipSynthesizer.load(model, recognizer=args.recognizer)
    for name in (["demo", "stem", "haskins"] if args.source == "all" else [args.source]):
        audio = source_audio(name, meta)
        if not audio:
            print(f"{name}: not present, left out")
            continue
        rates = sorted({sr for _, _, sr in audio})
        print(f"{name}: {len(audio)} utterances at {'/'.join(map(str, rates))} Hz")
        sr = rates[0]
        same = [w for _, w, r in audio if r == sr]
        if name != "haskins":
            waves, total = [], 0.0
            while total < args.seconds:
                waves.append(same[len(waves) % len(same)])
                total += waves[-1].shape[0] / sr
            w = torch.cat(waves)
            t, st = timed(synth, w, sr, args.repeats)
            report(f"long: {w.shape[0] / sr:.1f} s in one call", w.shape[0] / sr, t, st, 0.01)
        clips = [(w, r) for _, w, r in audio if 2.0 <= w.shape[0] / r <= 5.0][:20]
        tot, secs, stages = 0.0, 0.0, {}
        for w, r in clips:
            t, st = timed(synth, w, r, args.repeats)
            tot, secs = tot + t, secs + w.shape[0] / r
            for k, v in st.items():
                stages[k] = stages.get(k, 0.0) + v
        if clips:
            report(f"clips: {len(clips)} of 2-5 s ({secs / len(clips):.1f} s mean), one call each", secs, tot, stages, 0.015)


if __name__ == "__main__":
    main()
