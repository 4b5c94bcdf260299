"""Skinning speed and peak memory: torchlip.functional.skin against a plain per-frame loop.

    python benchmarks/bench_skin.py [--vertices 10000] [--frames 6000] [--repeats 3]

Float32 on CPU, 4 control points + head bone (5 transforms per frame). Each method runs in a fresh
subprocess so its peak resident memory (``ru_maxrss``) is its own, once per round, rounds interleaving the
methods; the best round counts; the figure reported is the peak above
the process's resident size before skinning, less the output itself (one result is alive at a time;
``out=`` reuses one buffer, which also saves the page faults of a fresh 700 MB result).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

METHODS = {
    "skin (default chunk)": "skin(v, w, M)",
    "skin (chunk=64)": "skin(v, w, M, chunk=64)",
    "skin (one product)": "skin(v, w, M, chunk=None)",
    "skin (out= reused)": "skin(v, w, M, out=buf)",
    "per-frame loop": "skin_loop(v, w, M)",
}

CHILD = r"""
import json, resource, sys, time, torch
from torchlip.functional import skin, skin_loop
V, F, repeats = {V}, {F}, {repeats}
torch.manual_seed(0)
v = torch.randn(V, 3)
w = torch.rand(V, 5); w /= w.sum(1, keepdim=True)
M = torch.eye(4).repeat(F, 5, 1, 1); M[..., :3, 3] = torch.randn(F, 5, 3)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
with torch.no_grad():
    buf = torch.empty(F, V, 3) if "buf" in {expr!r} else None
    _ = {expr}  # warm-up on the full problem
    del _
    times = []
    for _r in range(repeats):
        t = time.perf_counter(); out = {expr}; times.append(time.perf_counter() - t); del out
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps(dict(best=min(times), median=sorted(times)[len(times) // 2], peak_kib=peak, base_kib=base)))
"""


def run(expr: str, V: int, F: int, repeats: int) -> dict:
    code = CHILD.format(V=V, F=F, repeats=repeats, expr=expr)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vertices", type=int, default=10_000)
    p.add_argument("--frames", type=int, default=6_000)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args()
    import torch

    V, F = a.vertices, a.frames
    out_mib = V * F * 3 * 4 / 2**20
    print(f"skinning {V} vertices x {F} frames, 5 bones, float32, CPU, {torch.get_num_threads()} threads")
    print(f"output tensor itself: {out_mib:.0f} MiB (not counted in 'extra peak')\n")
    print(f"{'method':<22}{'best s':>9}{'M vertex-frames/s':>20}{'extra peak MiB':>16}{'vs loop':>9}")
    # Rounds interleave the methods, so that load from other processes on the shared cores hits them alike;
    # each method keeps its best round.
    res: dict[str, dict] = {}
    for _ in range(a.repeats):
        for name, expr in METHODS.items():
            r = run(expr, V, F, 1)
            if name not in res or r["best"] < res[name]["best"]:
                res[name] = {**r, "peak_kib": max(r["peak_kib"], res.get(name, r)["peak_kib"])}
    loop = res["per-frame loop"]["best"]
    for name, r in res.items():
        rate = V * F / r["best"] / 1e6
        extra = (r["peak_kib"] - r["base_kib"]) / 1024 - out_mib
        print(f"{name:<22}{r['best']:>9.3f}{rate:>20.1f}{extra:>16.0f}{loop / r['best']:>8.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
