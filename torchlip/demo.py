"""A generated example of trajectory generation: state-level Gaussians -> MLPG -> MLPG with global variance.

    python -m torchlip.demo [--out out/demo] [--seed 0]

A sequence of mouth shapes (closed, half open, open, rounded) is laid out as a left-to-right state sequence
with random durations, as a trained HMM would emit it: each state has a mean and variance for the mouth
opening and for its Δ and Δ² (the dynamic means are zero, as they are for a stationary state). The
"recording" is a smooth trajectory through the same targets. The demo generates the trajectory with MLPG,
then with MLPG + global variance, prints how each compares with the recording (RMSE, correlation, dynamic
range) and writes the three trajectories to ``OUT/trajectories.csv``.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from torchlip.functional import global_variance, mlpg, mlpg_gv, mlpg_variance
from torchlip.windows import apply_windows
from torchlip.io import atomic_write_text

SHAPES = {"closed": 2.0, "half": 9.0, "open": 16.0, "round": 7.0}  # mouth opening targets, mm


def generate(seed: int, n_units: int = 40, states: int = 3, frame_rate: float = 100.0):
    g = torch.Generator().manual_seed(seed)
    names = list(SHAPES)
    units = torch.randint(len(names), (n_units,), generator=g)
    durations = torch.randint(2, 7, (n_units, states), generator=g)  # frames per state
    T = int(durations.sum())
    target = torch.repeat_interleave(
        torch.tensor([SHAPES[names[u]] for u in units], dtype=torch.float64), durations.sum(1)
    )
    # The recording: targets smoothed by a critically damped articulator (two first-order lags) plus jitter.
    rec = torch.empty(T, dtype=torch.float64)
    x = v = float(target[0])
    a = 0.35
    for t in range(T):
        v += a * (float(target[t]) - v)
        x += a * (v - x)
        rec[t] = x
    rec += 0.3 * torch.randn(T, generator=g, dtype=torch.float64)
    # State statistics as an HMM would hold them: static mean = target; dynamic means 0; the variance of
    # each state measured from the recording's frames in that state (plus a floor).
    feats = apply_windows(rec[:, None])  # (T, 3)
    bounds = torch.cumsum(durations.flatten(), 0)
    mean = torch.zeros(T, 3, dtype=torch.float64)
    var = torch.zeros(T, 3, dtype=torch.float64)
    start = 0
    for end in bounds.tolist():
        seg = feats[start:end]
        mean[start:end, 0] = target[start]
        var[start:end] = (seg - torch.tensor([float(target[start]), 0.0, 0.0])).pow(2).mean(0) + 0.05
        start = end
    return names, units, durations, rec, mean, 1.0 / var, frame_rate


def _write_csv_atomic(path: str, header: list[str], columns: list[torch.Tensor]) -> None:
    rows = [",".join(header)] + [",".join(f"{v:.6g}" for v in row) for row in zip(*[c.tolist() for c in columns])]
    atomic_write_text(path, "\n".join(rows) + "\n")


def _report(name, c, rec):
    rmse = float((c - rec).pow(2).mean().sqrt())
    r = float(torch.corrcoef(torch.stack([c, rec]))[0, 1])
    ratio = float(c.std() / rec.std())
    print(f"  {name:<22} RMSE {rmse:5.2f} mm   r {r:5.3f}   dynamic range (std ratio) {ratio:5.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join("out", "demo"), help="output folder (default: out/demo)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    names, units, durations, rec, mean, prec, fps = generate(args.seed)
    T = rec.shape[0]
    print(f"torchlip MLPG demo: {len(units)} mouth shapes, {T} frames ({T / fps:.1f} s at {fps:.0f} frames/s)")
    t0 = time.perf_counter()
    c = mlpg(mean, prec)[:, 0]
    t1 = time.perf_counter()
    gv_target = global_variance(rec[None, :, None])[0]
    c_gv = mlpg_gv(mean, prec, gv_target, torch.tensor([10.0], dtype=torch.float64))[:, 0]
    t2 = time.perf_counter()
    sd = mlpg_variance(prec)[:, 0].sqrt()
    piecewise = mean[:, 0]
    print("compared with the recording:")
    _report("state means (no MLPG)", piecewise, rec)
    _report("MLPG", c, rec)
    _report("MLPG + global variance", c_gv, rec)
    print(f"MLPG took {1e3 * (t1 - t0):.1f} ms, MLPG + GV {1e3 * (t2 - t1):.1f} ms "
          f"(first calls include compiling the kernels)")
    path = os.path.join(args.out, "trajectories.csv")
    _write_csv_atomic(path, ["frame", "recording", "state_mean", "mlpg", "mlpg_sd", "mlpg_gv"],
                      [torch.arange(T), rec, piecewise, c, sd, c_gv])
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
