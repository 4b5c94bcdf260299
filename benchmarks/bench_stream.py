"""Cost of streaming synthesis (``torchlip.stream``) per 10 ms block on one core, against the offline
synthesizer on the same audio in the same run.

    python benchmarks/bench_stream.py --model MODEL_DIR [--audio a.wav ...] [--lookahead 0.1 ...] [--block 0.01]
                                      [--repeats 3] [--json out.json]

``torch.set_num_threads(1)`` (and the stream's own ``threads=1``): one core per stream. The audio (default:
the STEM-E2VA CXY test utterances in ``../shared/data/stem-e2va``, texts 14–16, 48 kHz as recorded) is joined
into one waveform and pushed in blocks of ``--block`` seconds at its own rate, each ``push`` timed alone (the
front end, resampling included); then flushed. One untimed warm-up utterance first (numba compilation).
Printed per lookahead: the algorithmic latency (``s.latency``), the per-block compute time p50 / p95 / max (ms),
the real-time factor of the stream (compute seconds / audio seconds) and of the offline ``synth.synth`` on
the same waveform, and their ratio; in wall-clock time and in the CPU time of the calling thread
(``time.thread_time``: what the computation costs on its core, apart from waits for a core on a shared machine).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import soundfile as sf
import torch

ROOT = Path(__file__).resolve().parents[1]
STEM = ROOT.parent / "shared" / "data" / "stem-e2va" / "wavfiles"


def _audio(paths):
    xs, rate = [], None
    for p in paths:
        x, sr = sf.read(p, dtype="float32")
        x = x if x.ndim == 1 else x.mean(1)
        if rate is not None and sr != rate:
            raise SystemExit(f"{p}: {sr} Hz, the others {rate} Hz")
        rate = sr
        xs.append(x)
    return np.concatenate(xs), rate


def main(argv=None) -> int:
    import torchlip

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--audio", nargs="*")
    ap.add_argument("--lookahead", nargs="+", type=float, default=[0.05, 0.1, 0.2])
    ap.add_argument("--block", type=float, default=0.01)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    paths = args.audio or sorted(p for p in glob.glob(str(STEM / "*.wav")) if int(Path(p).stem[-2:]) >= 14)
    if not paths:
        raise SystemExit("no audio: pass --audio FILE ... (the default, ../shared/data/stem-e2va, is absent)")
    x, sr = _audio(paths)
    seconds = len(x) / sr
    synth = torchlip.LipSynthesizer.load(args.model)
    synth.threads = 1
    warm = torch.from_numpy(x[: 2 * sr])
    synth.synth(warm, sr)
    off, off_cpu = [], []
    for _ in range(args.repeats):
        c0, t0 = time.thread_time(), time.perf_counter()
        synth.synth(torch.from_numpy(x), sr)
        off.append(time.perf_counter() - t0)
        off_cpu.append(time.thread_time() - c0)
    off_rtf = statistics.median(off) / seconds
    off_cpu_rtf = statistics.median(off_cpu) / seconds
    print(f"{args.model} ({synth.kind}), {len(paths)} files joined: {seconds:.1f} s at {sr} Hz, blocks of "
          f"{1000 * args.block:g} ms, 1 thread")
    print(f"offline synth: RTF {off_rtf:.4f} (CPU time {off_cpu_rtf:.4f}); load average {os.getloadavg()[0]:.1f}")
    print(f"{'lookahead':>9} {'latency':>8} {'p50 ms':>7} {'p95 ms':>7} {'max ms':>7} {'RTF':>7} {'x offline':>9}"
          " | the same in CPU time of the thread")
    rows = []
    n = max(1, int(round(args.block * sr)))
    for la in args.lookahead:
        s = torchlip.stream(synth, sample_rate=sr, lookahead=la)
        for i in range(0, 2 * sr, n):  # warm-up
            s.push(x[i: i + n])
        s.flush()
        best = None
        for _ in range(args.repeats):
            s.reset(keep_statistics=False)
            times, cpu = [], []
            for i in range(0, len(x), n):
                c0, t0 = time.thread_time(), time.perf_counter()
                s.push(x[i: i + n])
                times.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
            c0, t0 = time.thread_time(), time.perf_counter()
            s.flush()
            flush, flush_cpu = time.perf_counter() - t0, time.thread_time() - c0
            total = sum(times) + flush
            if best is None or total < best[0]:
                best = (total, times, flush, sum(cpu) + flush_cpu, cpu)
        total, times, flush, total_cpu, cpu = best
        ms, cms = np.array(times) * 1000, np.array(cpu) * 1000
        row = {"lookahead": la, "latency_ms": 1000 * s.latency, "p50_ms": float(np.percentile(ms, 50)),
               "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max()), "flush_ms": 1000 * flush,
               "rtf": total / seconds, "offline_rtf": off_rtf, "ratio": (total / seconds) / off_rtf,
               "cpu_p50_ms": float(np.percentile(cms, 50)), "cpu_p95_ms": float(np.percentile(cms, 95)),
               "cpu_max_ms": float(cms.max()), "cpu_rtf": total_cpu / seconds, "offline_cpu_rtf": off_cpu_rtf,
               "blocks": len(times), "block_ms": 1000 * args.block}
        rows.append(row)
        print(f"{la:9.3f} {row['latency_ms']:6.1f}ms {row['p50_ms']:7.3f} {row['p95_ms']:7.3f} {row['max_ms']:7.2f} "
              f"{row['rtf']:7.4f} {row['ratio']:9.1f} | cpu {row['cpu_p50_ms']:6.3f} {row['cpu_p95_ms']:6.3f} "
              f"{row['cpu_max_ms']:6.2f} {row['cpu_rtf']:7.4f} {row['cpu_rtf'] / off_cpu_rtf:6.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.model, "seconds": seconds, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
