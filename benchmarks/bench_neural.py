"""Neural lip model: training time per epoch and synthesis real-time factor.

    python benchmarks/bench_neural.py [--config configs/neural.toml] [--epochs 2] [--seconds 60] [--threads 1]

* training: ``train_neural`` on the configured corpus (default: the demo corpus, 130 training utterances)
  for ``--epochs`` epochs; the per-epoch times come from the training log (first epoch reported apart: it
  includes one-off kernel set-up);
* synthesis: demo utterances concatenated to ``--seconds`` of audio, synthesised as one waveform through
  ``LipSynthesizer.load(model_dir).synth`` (front end + network + MLPG); RTF = processing time / audio
  duration (best of ``--repeats``), also reported without the speech front end.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "neural.toml"))
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: leave as set)")
    ap.add_argument("--cache", default="", help="feature cache folder (default: the config's)")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    from torchlip.config import load_config
    from torchlip.corpus import open_corpus
    from torchlip.features import load_audio
    from torchlip.nn.train import train_neural
    from torchlip.synthesis import LipSynthesizer

    cfg = load_config(args.config)
    if cfg.model.kind != "neural":
        raise SystemExit(f"{args.config}: [model] kind must be \"neural\"")
    cfg.neural.epochs = args.epochs
    cfg.neural.patience = 0
    cfg.neural.progress = False
    if args.cache:
        cfg.features.cache = args.cache
    n = cfg.neural
    print(f"config {args.config}: {n.encoder} x{n.layers} ({n.hidden}), {n.head} head, batch {n.batch_size}; "
          f"torch threads {torch.get_num_threads()}")

    with tempfile.TemporaryDirectory() as tmp:
        lines = []
        model_dir = Path(tmp) / "model"
        train_neural(cfg, model_dir, log=lines.append)
        secs = [float(m.group(1)) for s in lines if (m := re.match(r"epoch \d+/\d+ .* ([0-9.]+)s", s))]
        print(next(s for s in lines if s.startswith("model:")))
        print(f"training: epoch 1 {secs[0]:.2f}s; later epochs mean {sum(secs[1:]) / max(len(secs) - 1, 1):.2f}s "
              f"(min {min(secs[1:] or secs):.2f}s) over {len(secs)} epochs")

        synth = LipSynthesizer.load(model_dir)
        waves, total, sr = [], 0.0, None
        corpus = open_corpus("demo")
        while total < args.seconds:
            for u in corpus:
                a = load_audio(u.files[0])
                sr = sr or a.sample_rate
                if a.sample_rate != sr:
                    continue
                waves.append(a.waveform.mean(0) if a.waveform.dim() == 2 else a.waveform)
                total += waves[-1].shape[-1] / sr
                if total >= args.seconds:
                    break
        wave = torch.cat(waves)[: int(args.seconds * sr)]
        dur = wave.shape[-1] / sr
        synth.synth(wave[: sr], sr)  # warm-up
        best = best_net = float("inf")
        from torchlip.corpus import waveform_features

        for _ in range(args.repeats):
            t0 = time.perf_counter()
            out = synth.synth(wave, sr)
            best = min(best, time.perf_counter() - t0)
            st = waveform_features(wave, sr, synth.feature_config)
            t0 = time.perf_counter()
            synth.synth_features([st.speech], [st.lf0], [st.lf0_voiced])
            best_net = min(best_net, time.perf_counter() - t0)
        print(f"synthesis of {dur:.1f}s of audio ({out.n_frames} frames): {best:.3f}s, RTF {best / dur:.4f}; "
              f"network + MLPG only {best_net:.3f}s, RTF {best_net / dur:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
