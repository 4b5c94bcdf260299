"""Real-time factor of speech → lip trajectory with a trained HMM system, and its training time.

    python benchmarks/bench_synth.py [--model models/default] [--seconds 60] [--repeats 3] [--threads N]

The input is held-out utterances of the built-in corpus joined into one waveform of ``--seconds``; the
first call (numba compilation, caches) is not timed. Prints the RTF (compute seconds / audio seconds) per
stage and in total, against the target RTF <= 0.01; Rhubarb Lip Sync 1.14, what animators use today, is
documented to run at about real time (RTF ~ 1). Without a model at ``--model`` it trains one first with
configs/default.toml and reports that training time too.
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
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
    print(f"model {model}: {meta['config']['units']['inventory']} units, trained in {tr.get('seconds', float('nan')):.0f} s "
          f"with {tr.get('processes', 1)} process(es)")

    from torchlip import LipSynthesizer
    from torchlip.corpus import open_corpus

    synth = LipSynthesizer.load(model)
    corpus = open_corpus(meta["corpus"]["root"], meta["corpus"].get("layout") or None)
    ids = meta["corpus"]["test_ids"] or corpus.ids
    waves, total, sr, k = [], 0.0, None, 0
    while total < args.seconds:
        a = corpus[ids[k % len(ids)]].load_audio()
        sr = sr or a.sample_rate
        waves.append(a.waveform[0])
        total += a.waveform.shape[-1] / a.sample_rate
        k += 1
    w = torch.cat(waves)
    seconds = w.shape[0] / sr
    synth.synth(w[: sr * 5], sr)  # warm-up
    runs, stages = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        out = synth.synth(w, sr)
        runs.append(time.perf_counter() - t0)
        stages.append(dict(getattr(synth, "last_timings", {})))
    best = min(range(len(runs)), key=lambda i: runs[i])
    med = statistics.median(runs)
    print(f"input: {seconds:.1f} s of audio ({len(waves)} utterances), {out.n_frames} frames, {len(out.units)} units, "
          f"torch threads {torch.get_num_threads()}")
    for name, t in stages[best].items():
        print(f"  {name:<12} {t:7.3f} s   RTF {t / seconds:.4f}")
    print(f"total: median {med:.3f} s over {args.repeats} runs (best {runs[best]:.3f} s)")
    print(f"RTF {med / seconds:.4f} (target <= 0.01: {'met' if med / seconds <= 0.01 else 'NOT met'}); "
          f"{seconds / med:.0f}x faster than real time (Rhubarb Lip Sync: ~1x)")


if __name__ == "__main__":
    main()
