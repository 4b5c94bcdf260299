"""Batch animation against one ``torchlip animate`` per file: files per second on many short clips.

    python benchmarks/bench_batch.py [--model models/default] [--clips 1000] [--baseline 30] [-j 2]
                                     [--format arkit-json] [--recognizer hmm] [--workdir /tmp/bench-batch]

Cuts ``--clips`` pieces of 1 s from the built-in demo corpus's audio (windows every 0.1 s over its 150
utterances, 16 kHz) into ``WORKDIR/clips``, then times, wall clock, as a user runs them:

* **batch**: one ``torchlip animate --audio-dir WORKDIR/clips --out-dir ... -j J`` (start-up, model loading
  and the workers included);
* **one call per file**: ``torchlip animate --audio CLIP --out ...`` for the first ``--baseline`` clips, one
  process each, extrapolated to all the clips (files/s of the per-file calls).

Prints both rates, the ratio, and checks that the batch wrote one output per clip and a manifest with every
clip done.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cut_clips(out: Path, n: int, seconds: float = 1.0, stride: float = 0.1) -> int:
    import soundfile as sf

    from torchlip.corpus import open_corpus

    out.mkdir(parents=True, exist_ok=True)
    made = 0
    utts = list(open_corpus("demo"))
    offset = 0.0
    while made < n:
        for u in utts:
            a = u.load_audio()
            w, sr = a.waveform[0].numpy(), a.sample_rate
            start, length = int(offset * sr), int(seconds * sr)
            if start + length > len(w):
                continue
            sf.write(out / f"clip{made:05d}.wav", w[start:start + length], sr)
            made += 1
            if made == n:
                break
        offset += stride
        if offset > 5.0:
            raise SystemExit(f"the demo corpus gave only {made} clips of {seconds} s")
    return made


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(ROOT / "models" / "default"))
    ap.add_argument("--clips", type=int, default=1000)
    ap.add_argument("--baseline", type=int, default=30, help="clips animated one process each (extrapolated)")
    ap.add_argument("-j", "--jobs", type=int, default=2)
    ap.add_argument("--format", default="arkit-json")
    ap.add_argument("--recognizer", default="hmm")
    ap.add_argument("--workdir", default="/tmp/bench-batch")
    args = ap.parse_args(argv)
    if not (Path(args.model) / "model.json").is_file():
        print(f"no model at {args.model}; train one with python train.py", file=sys.stderr)
        return 2
    work = Path(args.workdir)
    shutil.rmtree(work, ignore_errors=True)
    clips = work / "clips"
    n = cut_clips(clips, args.clips)
    cli = [sys.executable, "-m", "torchlip.cli", "animate", "--model", args.model, "--format", args.format,
           "--recognizer", args.recognizer]
    env = dict(os.environ)
    print(f"{n} clips of 1 s in {clips}; format {args.format}, recogniser {args.recognizer}, "
          f"{os.cpu_count()} CPUs; model {args.model}")

    t0 = time.perf_counter()
    r = subprocess.run(cli + ["--audio-dir", str(clips), "--out-dir", str(work / "batch"), "-j", str(args.jobs)],
                       capture_output=True, text=True, env=env)
    batch_s = time.perf_counter() - t0
    if r.returncode != 0:
        print(r.stdout[-2000:], r.stderr[-2000:], file=sys.stderr)
        return 1
    outs = [p for p in (work / "batch").rglob("*") if p.is_file() and not p.name.startswith("manifest")]
    recs = [json.loads(line) for line in (work / "batch" / "manifest.jsonl").read_text().splitlines()]
    assert len(outs) == n and len(recs) == n and all(x["status"] == "done" for x in recs), (len(outs), len(recs))
    print(f"batch (-j {args.jobs}): {n} files in {batch_s:.1f} s, {n / batch_s:.1f} files/s  [{r.stdout.strip()}]")

    files = sorted(clips.glob("*.wav"))[: args.baseline]
    (work / "single").mkdir()
    t0 = time.perf_counter()
    for f in files:
        subprocess.run(cli + ["--audio", str(f), "--out", str(work / "single" / (f.stem + ".json"))],
                       check=True, capture_output=True, env=env)
    single_s = time.perf_counter() - t0
    per_file = single_s / len(files)
    print(f"one call per file: {len(files)} files in {single_s:.1f} s, {1 / per_file:.2f} files/s "
          f"(extrapolated to {n}: {per_file * n:.0f} s)")
    print(f"ratio: batch {per_file * n / batch_s:.1f}x the files/s of one call per file")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
