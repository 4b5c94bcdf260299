"""``torchlip serve`` under load: concurrent real-time streams, their frame delay and lost frames, and the
server's memory over one long stream.

    python benchmarks/bench_serve.py --model DIR [--streams 1,4,8] [--seconds 60] [--long 600] [--block 0.02]
                                     [--lookahead 0.1] [--json out.json]

The server is the ``torchlip serve`` command in its own process (``--max-streams`` one above the largest
count, its default thread pool). For each count in ``--streams``, that many clients in this process each send
``--seconds`` of speech (the built-in corpus's utterances, joined, each client from another offset) in
``--block`` blocks *at real time* (block ``k`` leaves at ``t0 + (k + 1) · block``), and read every frame:

* **frame delay** = arrival time − ``(t0 + frame time)``: from the moment the frame's audio was "captured"
  to its frame's arrival; the budget of issue 26 is ``p95 ≤ latency + 50 ms`` (the frames of the final flush,
  the last ``latency`` s, are left out: they have no live delay);
* **lost frames**: the indices must be ``0, 1, 2, ...`` without a gap, as many as the stream's own count
  (``1 + samples // hop``) and the server's ``end`` message.

The peer in the same run is the bare stream in this process (``torchlip.stream``, no server, no socket, one
stream), on the same audio and blocks: its frame delay on the virtual clock of ``torchlip live --fast``
(latency plus synthesis) and its compute per block, so the served delay reads as a ratio to what synthesis
alone gives. ``--long`` then sends one stream of that many seconds as fast as the
server takes it (TCP backpressure paces it) and samples the server's resident memory (``/proc/PID/status``, with its worker processes)
every 10 % of the audio: flat memory is a slope near 0 MB per audio minute.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def speech(seconds: float, rate: int = 16000) -> np.ndarray:
    import soundfile

    parts, total = [], 0
    files = sorted((ROOT / "torchlip" / "corpus" / "vtl_demo" / "audio").glob("*.wav"))
    while total < seconds * rate:
        for f in files:
            x, sr = soundfile.read(str(f), dtype="float32")
            assert sr == rate, f
            parts.append(x)
            total += len(x)
            if total >= seconds * rate:
                break
    return np.concatenate(parts)[: int(seconds * rate)]


def rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and its descendants (the server's worker processes), MB."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def client(url, x, rate, block, paced=True, on_progress=None):
    from torchlip.serve.client import send_audio

    r = await send_audio(url, x, rate, block=block, paced=paced, on_progress=on_progress)
    t = np.array([f["time"] for f in r.frames])
    return r.ready, np.array([f["index"] for f in r.frames]), t, r.arrival, r.end


def pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def load_run(url, count, x, rate, block, seconds, pid):
    offsets = np.linspace(0, len(x), count, endpoint=False).astype(int)
    clips = [np.roll(x, -o)[: int(seconds * rate)] for o in offsets]
    rss = []

    async def sample():
        while True:
            rss.append(rss_mb(pid))
            await asyncio.sleep(1.0)

    async def main():
        s = asyncio.create_task(sample())
        try:
            return await asyncio.gather(*(client(url, c, rate, block) for c in clips))
        finally:
            s.cancel()

    results = asyncio.run(main())
    delays, lost, per_stream = [], 0, []
    for c, (ready, index, times, arrival, end) in zip(clips, results):
        expected = 1 + len(c) // 160
        lost += expected - len(index) + int(not np.array_equal(index, np.arange(len(index)))) + \
            int(end["frames"] != expected)
        live = times + ready["latency"] < len(c) / rate
        d = arrival[live] - times[live]
        delays.append(d)
        per_stream.append(pct(d, 95))
    d = np.concatenate(delays)
    lat = results[0][0]["latency"]
    return {"streams": count, "latency_ms": 1000 * lat, "p50_ms": 1000 * pct(d, 50), "p95_ms": 1000 * pct(d, 95),
            "max_ms": 1000 * float(d.max()), "worst_stream_p95_ms": 1000 * max(per_stream), "lost_frames": lost,
            "frames": int(sum(len(r[1]) for r in results)), "within_budget": bool(pct(d, 95) <= lat + 0.05),
            "server_rss_mb": [round(min(rss), 1), round(max(rss), 1)]}


def long_run(url, x, rate, seconds, pid):
    clip = np.resize(x, int(seconds * rate))
    marks, rss = set(range(1, 11)), []

    def progress(sent):
        tenth = int(10 * sent / len(clip))
        if tenth in marks:
            marks.discard(tenth)
            rss.append((sent / rate, rss_mb(pid)))

    rss.append((0.0, rss_mb(pid)))
    t = time.monotonic()
    ready, index, times, arrival, end = asyncio.run(client(url, clip, rate, 0.1, paced=False, on_progress=progress))
    wall = time.monotonic() - t
    a = np.array(rss)
    slope = float(np.polyfit(a[1:, 0] / 60, a[1:, 1], 1)[0]) if len(a) > 2 else float("nan")
    lost = int(not np.array_equal(index, np.arange(1 + len(clip) // 160)))
    return {"audio_s": seconds, "wall_s": round(wall, 1), "rss_mb": [(round(s, 0), round(m, 1)) for s, m in rss],
            "slope_mb_per_audio_min": round(slope, 3), "lost_frames": lost}


def bare_stream(model, x, rate, block, lookahead):
    """The peer: the stream alone in this process, on the virtual clock of ``torchlip live --fast``
    (:func:`torchlip.serve.live.simulate`): its frame delays are the latency plus synthesis, nothing else."""
    import torchlip
    from torchlip.serve.live import percentiles, simulate
    from torchlip.serve.session import warm_up

    warm_up(torchlip.stream(model, sample_rate=rate, lookahead=lookahead))
    r = simulate(torchlip.stream(model, sample_rate=rate, lookahead=lookahead), x, block=block, realtime=False)
    (d50, d95, dmax), (c50, c95, cmax) = percentiles(r.delays), percentiles(r.compute)
    return {"latency_ms": 1000 * r.latency, "p50_ms": 1000 * d50, "p95_ms": 1000 * d95, "max_ms": 1000 * dmax,
            "compute_p50_ms": 1000 * c50, "compute_p95_ms": 1000 * c95, "compute_max_ms": 1000 * cmax,
            "rtf": float(r.compute.sum() / r.audio_seconds)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, help="a trained model folder of a streaming kind (joint, ensemble)")
    p.add_argument("--streams", default="1,4,8", help="comma-separated counts of concurrent streams")
    p.add_argument("--seconds", type=float, default=60.0, help="audio seconds per stream in the load runs")
    p.add_argument("--long", type=float, default=600.0, help="audio seconds of the memory run (0: skip)")
    p.add_argument("--block", type=float, default=0.02, help="seconds per PCM block (the page sends 20 ms)")
    p.add_argument("--lookahead", type=float, default=0.1)
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    counts = [int(c) for c in args.streams.split(",")]
    rate = 16000
    x = speech(max(args.seconds, 60.0) * 2, rate)
    out = {"machine": f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start"}
    out["bare_stream"] = bare_stream(args.model, x[: int(args.seconds * rate)], rate, args.block, args.lookahead)
    b = out["bare_stream"]
    print(f"bare stream (no server, one stream): latency {b['latency_ms']:.1f} ms, frame delay p50 {b['p50_ms']:.1f} / "
          f"p95 {b['p95_ms']:.1f} / max {b['max_ms']:.1f} ms, compute per {1000 * args.block:g} ms block p50 "
          f"{b['compute_p50_ms']:.2f} / p95 {b['compute_p95_ms']:.2f} / max {b['compute_max_ms']:.2f} ms, "
          f"RTF {b['rtf']:.3f}", flush=True)
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "torchlip.cli", "serve", "--model", args.model, "--port", str(port),
                             "--lookahead", str(args.lookahead), "--max-streams", str(max(counts) + 1)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        print(proc.stdout.readline().strip(), flush=True)
        url = f"ws://127.0.0.1:{port}/ws"
        out["load"] = []
        for count in counts:
            r = load_run(url, count, x, rate, args.block, args.seconds, proc.pid)
            out["load"].append(r)
            print(f"{count} streams x {args.seconds:g} s: frame delay p50 {r['p50_ms']:.1f} / p95 {r['p95_ms']:.1f} / "
                  f"max {r['max_ms']:.1f} ms (worst stream p95 {r['worst_stream_p95_ms']:.1f}); budget latency + 50 = "
                  f"{r['latency_ms'] + 50:.1f} ms: {'met' if r['within_budget'] else 'NOT met'}; p95 / the bare stream's p95 "
                  f"= {r['p95_ms'] / b['p95_ms']:.2f}x; lost frames {r['lost_frames']} of "
                  f"{r['frames']}; server RSS {r['server_rss_mb'][0]}-{r['server_rss_mb'][1]} MB", flush=True)
        if args.long > 0:
            r = long_run(url, x, rate, args.long, proc.pid)
            out["long"] = r
            print(f"one stream of {args.long:g} s of audio (as fast as the server takes it, {r['wall_s']} s): server "
                  f"RSS {r['rss_mb'][0][1]} MB at the start, {r['rss_mb'][1][1]} MB after 10 %, {r['rss_mb'][-1][1]} MB "
                  f"at the end; slope {r['slope_mb_per_audio_min']} MB per audio minute; lost frames "
                  f"{r['lost_frames']}", flush=True)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    out["machine"] += f", {os.getloadavg()[0]:.1f} at the end"
    print(out["machine"])
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
