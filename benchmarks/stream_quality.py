"""Streaming against offline synthesis of the same model on its held-out utterances: the quality table of
docs/streaming.md.

    python benchmarks/stream_quality.py MODEL_DIR [MODEL_DIR ...] [--lookaheads 0.02 0.05 0.1 0.2 inf]
                                        [--block 0.01] [--json out.json]

For each model folder (trained on a corpus split: model.json names its test utterances), every test utterance
is synthesised offline (``synth.synth``) and streamed (``torchlip.stream`` at each lookahead, the file's audio
pushed in blocks of ``--block`` seconds at its own sample rate, then flushed), and both are scored by
torchlip's evaluation (:func:`torchlip.evaluation.report.evaluate_pairs`: closure F1 with the per-utterance
thresholds, tolerance 2 frames; Pearson r of the opening per utterance, averaged), the utterances screened as
``evaluate.py`` screens them. By default the utterances go through one stream in turn, ``reset()`` between
them, as one live session would (the running global-variance statistics carry on); ``--fresh`` starts a new
stream for each. Prints one table per model; ``--json`` writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import torch


class _Streamed:
    """A synthesizer-like wrapper: ``synth(waveform, sr)`` streams the waveform through ``torchlip.stream``."""

    def __init__(self, synth, lookahead, block: float, session: bool):
        self.model, self.lookahead, self.block, self.session = synth, lookahead, block, session
        self.frame_rate = synth.frame_rate
        self.seconds = 0.0
        self.latency = None
        self.stream = None

    def synth(self, waveform, sample_rate, text=None):
        import torchlip
        from torchlip.synthesis import Synthesis

        w = torch.as_tensor(waveform)
        w = w.mean(0) if w.dim() == 2 else w
        x = w.float().numpy()
        if self.stream is None or not self.session or self.stream.sample_rate != int(sample_rate):
            self.stream = torchlip.stream(self.model, sample_rate=int(sample_rate), lookahead=self.lookahead)
        else:  # one live session: the running statistics go on from the previous utterances
            self.stream.reset(keep_statistics=True)
        s = self.stream
        self.latency = s.latency
        n = max(1, int(round(self.block * sample_rate)))
        t0 = time.perf_counter()
        parts = [s.push(x[i: i + n]).trajectory for i in range(0, len(x), n)]
        parts.append(s.flush().trajectory)
        self.seconds += time.perf_counter() - t0
        return Synthesis(trajectory=torch.cat(parts), lip_names=tuple(s.names), frame_rate=s.frame_rate)


def score(synth, meta, corpus):
    from torchlip.corpus import ScreenReport
    from torchlip.evaluation.data import synthesize_pairs
    from torchlip.evaluation.report import evaluate_pairs

    pairs = list(synthesize_pairs(synth, meta, corpus, progress=False, report=ScreenReport("test")))
    s = evaluate_pairs(pairs, 2)["summary"]
    key = "opening"
    return {"f1": 100 * s["closure_f1"], "r": s["per_utterance_mean"]["correlation"][key], "n": s["n_utterances"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--lookaheads", nargs="+", default=["0.02", "0.05", "0.1", "0.2", "inf"])
    ap.add_argument("--block", type=float, default=0.01)
    ap.add_argument("--fresh", action="store_true",
                    help="a new stream per utterance (default: one session, the utterances in turn, reset between)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from torchlip.evaluation.data import load_synthesizer, test_corpus

    results = {}
    for model_dir in args.models:
        synth, meta = load_synthesizer(model_dir)
        corpus = test_corpus(meta, None, model_dir)
        off = score(synth, meta, corpus)
        rows = [{"lookahead": "offline", "latency_ms": None, **off}]
        for la in args.lookaheads:
            lookahead = None if math.isinf(float(la)) else float(la)
            st = _Streamed(synth, lookahead, args.block, not args.fresh)
            res = score(st, meta, corpus)
            lat = None if st.latency is None or math.isinf(st.latency) else 1000 * st.latency
            rows.append({"lookahead": la, "latency_ms": lat, **res,
                         "f1_ratio": res["f1"] / off["f1"] if off["f1"] else float("nan"),
                         "r_ratio": res["r"] / off["r"] if off["r"] else float("nan")})
        results[model_dir] = rows
        print(f"{model_dir} ({meta.get('kind')}, {off['n']} held-out utterances)")
        print(f"{'lookahead':>10} {'latency ms':>10} {'F1':>6} {'r':>6} {'F1/off':>7} {'r/off':>6}")
        for r in rows:
            lat = "" if r["latency_ms"] is None else f"{r['latency_ms']:.1f}"
            fr = f"{r['f1_ratio']:.2f}" if "f1_ratio" in r else ""
            rr = f"{r['r_ratio']:.2f}" if "r_ratio" in r else ""
            print(f"{r['lookahead']:>10} {lat:>10} {r['f1']:6.1f} {r['r']:6.3f} {fr:>7} {rr:>6}")
        sys.stdout.flush()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
