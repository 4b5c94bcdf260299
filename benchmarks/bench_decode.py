"""Unit-loop Viterbi decoding speed: the compiled kernel vs a per-frame torch implementation.

Setup: B = 1, U = 20 units of 5 emitting states (self-loop, next, skip: K = 3), a random bigram, float32
emissions from noisy Gaussian states along a random unit sequence; T = 6 000 frames (60 s at 100 frames/s)
and T = 60 000 (10 minutes). Both run on one thread (a single sequence is one serial chain); the kernel is
timed warm (compiled once before), as the best of a few repeats. The torch implementation is checked to
give the same score and state path.

    .venv/bin/python benchmarks/bench_decode.py [--quick]
"""

from __future__ import annotations

import sys
import time

import torch

from torchlip.functional.decode import unit_loop_viterbi
from torchlip.hmm.topology import HMMSet

NEG = float("-inf")


def torch_unit_loop(em, A, entry, offsets, E, lb, lm_scale=1.0, insertion_penalty=0.0, entry_width=1):
    """The same search written frame by frame with tensor ops: ``em (T, N)``; returns ``(score, path)``."""
    em = em.double()
    T, N = em.shape
    K = A.shape[1]
    U = E.numel()
    unit = torch.repeat_interleave(torch.arange(U), E)
    pos = torch.arange(N) - offsets[unit]
    # incoming layout: W[g, k] = A[g - k, k] when g - k lies in g's unit
    W = torch.full((N, K), NEG, dtype=torch.float64)
    for k in range(K):
        ok = pos >= k
        W[ok, k] = A[torch.arange(N)[ok] - k, k]
    entry_ok = torch.where(pos < entry_width, entry, torch.full_like(entry, NEG))
    Emax = int(E.max())
    idx = offsets[:, None] + torch.arange(Emax)[None, :]
    inside = torch.arange(Emax)[None, :] < E[:, None]
    idx = torch.where(inside, idx, torch.zeros_like(idx))
    xk = E[:, None] - torch.arange(Emax)[None, :]
    xw = torch.where(inside & (xk < K), A[idx, xk.clamp(max=K - 1)], torch.full(idx.shape, NEG, dtype=torch.float64))
    slm = torch.where(lb == NEG, lb, lb * lm_scale)
    trans_uv = slm[:U, :U]
    bp = torch.empty(T, N, dtype=torch.long)
    pred = torch.empty(T, U, dtype=torch.long)
    xpos = torch.empty(T, U, dtype=torch.long)
    tok = slm[U, :U] + insertion_penalty
    prev = torch.full((N,), NEG, dtype=torch.float64)
    padded = torch.full((N + K - 1,), NEG, dtype=torch.float64)
    for t in range(T):
        padded[K - 1 :] = prev
        cand = torch.stack([padded[K - 1 - k : K - 1 - k + N] for k in range(K)], 1) + W
        within, arg = cand.max(1)
        enter = tok[unit] + entry_ok
        use_entry = enter > within
        cur = torch.where(use_entry, enter, within) + em[t]
        bp[t] = torch.where(use_entry, torch.full_like(arg, -1), arg)
        xt, xpos[t] = (cur[idx] + xw).max(1)
        if t + 1 < T:
            best, pred[t + 1] = (xt[:, None] + trans_uv).max(0)
            tok = best + insertion_penalty
        prev = cur
    final = xt + slm[:U, U]
    score, u = final.max(0)
    u = int(u)
    path = torch.full((T,), -1, dtype=torch.long)
    if score == NEG:
        return float(score), path
    t = T - 1
    g = int(offsets[u] + xpos[t, u])
    bp_l, pred_l, xpos_l = bp.tolist(), pred.tolist(), xpos.tolist()
    off = offsets.tolist()
    out = [0] * T
    while True:
        out[t] = g
        k = bp_l[t][g]
        if k >= 0:
            g -= k
            t -= 1
            continue
        if t == 0:
            break
        u = pred_l[t][u]
        t -= 1
        g = off[u] + xpos_l[t][u]
    return float(score), torch.tensor(out)


def data(T, U=20, E=5, dim=8, seed=0):
    gen = torch.Generator().manual_seed(seed)
    hs = HMMSet([E] * U, max_skip=1, dtype=torch.float64)
    P = (torch.rand(hs.log_transitions.shape, generator=gen, dtype=torch.float64) + 0.1) * hs.transition_mask
    hs.set_transitions(P / P.sum(-1, keepdim=True))
    means = 2.0 * torch.randn(hs.num_states, dim, generator=gen)
    path = []
    while len(path) < T:
        u = int(torch.randint(0, U, (1,), generator=gen))
        for p in range(E):
            path += [u * E + p] * int(torch.randint(1, 4, (1,), generator=gen))
    path = path[:T]
    obs = means[path] + 1.5 * torch.randn(T, dim, generator=gen)
    em = -0.5 * torch.cdist(obs, means) ** 2  # (T, N) float32
    lb = torch.log_softmax(torch.randn(U + 1, U + 1, generator=gen, dtype=torch.float64), -1)
    return hs, em, lb


def main(quick=False):
    torch.set_num_threads(1)
    sizes = [6000] if quick else [6000, 60000]
    kw = dict(lm_scale=2.0, insertion_penalty=-1.0)
    hs, em, lb = data(200)
    args = lambda hs: (hs.log_transitions.detach(), hs.log_entry.detach(), hs.unit_offset, hs.unit_num_states)
    unit_loop_viterbi(em[None], *args(hs), lb, **kw)  # compile
    for T in sizes:
        hs, em, lb = data(T)
        times = []
        for _ in range(5 if T <= 6000 else 3):
            t0 = time.perf_counter()
            d = unit_loop_viterbi(em[None], *args(hs), lb, **kw)
            times.append(time.perf_counter() - t0)
        fast = min(times)
        t0 = time.perf_counter()
        score, path = torch_unit_loop(em, *args(hs), lb, **kw)
        slow = time.perf_counter() - t0
        same = abs(score - float(d.scores[0])) <= 1e-6 * abs(score) and torch.equal(path, d.state_paths[0])
        print(f"T={T:6d} U=20 E=5 K=3: kernel {fast * 1e3:8.1f} ms ({T / fast:12,.0f} frames/s), "
              f"{len(d.units[0])} units | torch per-frame {slow:7.2f} s ({T / slow:8,.0f} frames/s) | "
              f"ratio {slow / fast:6.0f}x | same result: {same}")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
