"""E-step throughput of torchlip's HMM engine against hmmlearn (and pomegranate when installed).

Case 1: a 5-state left-to-right GMM-HMM (2 components, 39-dim diagonal Gaussians), 64 sequences of 300 frames:
one E-step = emissions + forward-backward + sufficient statistics (occupancies, first and second moments per
component, transition counts). hmmlearn: ``GMMHMM._do_estep`` (its C++ log-space forward-backward);
pomegranate (if installed): ``DenseHMM.summarize``.
torchlip: :func:`torchlip.hmm.accumulate` (HERest accumulators).

Case 2: composite sentence HMMs (64 sentences of 40 units x 5 states = 200 states, 1000 frames): forward-backward
with the left-to-right (banded) fast path against the dense path, and the full E-step on the fast path.

Run: ``python benchmarks/bench_hmm.py [--repeats N] [--threads N]``. Throughput is frames x states per second.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch

from torchlip.functional.hmm import forward_backward
from torchlip.hmm import GaussianMixturePool, HMMSet, MultiStreamHMM, accumulate


def timeit(fn, repeats, warmup=True):
    if warmup:
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def line(name, best, med, work, ref=None):
    ratio = f"  x{ref / best:6.2f} vs hmmlearn" if ref else ""
    print(f"  {name:<52s} best {best * 1e3:9.1f} ms  median {med * 1e3:9.1f} ms  {work / best / 1e6:8.2f} M frame-states/s{ratio}")


def timeit_interleaved(fns, repeats):
    """Time several callables round-robin (so load changes on a shared machine hit them alike).

    ``fns``: ``{name: fn}``; returns ``{name: (best, median)}``.
    """
    for fn in fns.values():
        fn()  # warm-up
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: (min(ts), statistics.median(ts)) for name, ts in times.items()}


def case_gmm_hmm(repeats):
    S, M, D, B, T = 5, 2, 39, 64, 300
    rng = np.random.default_rng(0)
    means = rng.normal(size=(S, M, D))
    covars = rng.uniform(0.5, 2.0, size=(S, M, D))
    weights = rng.dirichlet(np.ones(M), size=S)
    p_self = 0.9
    trans = np.zeros((S, S))
    for i in range(S):
        trans[i, i] = p_self if i < S - 1 else 1.0
        if i < S - 1:
            trans[i, i + 1] = 1 - p_self
    start = np.eye(S)[0]
    # data drawn along the chain so that every state is visited
    seg = np.minimum((np.arange(T) * S) // T, S - 1)
    X = means[seg, 0][None] + rng.normal(size=(B, T, D))
    work = B * T * S
    print(f"case 1: {S}-state left-to-right GMM-HMM, M={M}, D={D}, {B} sequences x {T} frames (one E-step)")
    fns, checks = {}, {}
    REF = "hmmlearn GMMHMM._do_estep (float64)"
    try:
        from hmmlearn import hmm

        ref = hmm.GMMHMM(n_components=S, n_mix=M, covariance_type="diag", implementation="log", init_params="", params="stmcw")
        ref.startprob_, ref.transmat_, ref.means_, ref.covars_, ref.weights_ = start, trans, means, covars, weights
        ref.n_features = D
        ref._check()  # sets the (flat) priors' shapes, as fit() does
        Xf = X.reshape(B * T, D)
        lengths = [T] * B
        fns[REF] = lambda: ref._do_estep(Xf, lengths)
        ref_logprob = ref._do_estep(Xf, lengths)[1]
    except ImportError:
        print("  hmmlearn: not installed")
        ref_logprob = None

    try:
        import pomegranate
        from pomegranate.distributions import Normal
        from pomegranate.gmm import GeneralMixtureModel
        from pomegranate.hmm import DenseHMM

        f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
        dists = [
            GeneralMixtureModel(
                [Normal(f32(means[s, m]), f32(covars[s, m]), covariance_type="diag") for m in range(M)],
                priors=f32(weights[s]),
            )
            for s in range(S)
        ]
        pm = DenseHMM(dists, edges=f32(trans), starts=f32(start), ends=f32(np.ones(S)))
        Xt = f32(X)
        name = f"pomegranate {pomegranate.__version__} DenseHMM.summarize (float32)"
        fns[name] = lambda: pm.summarize(Xt)
        checks[name] = float(pm.summarize(Xt).double().sum())
    except ImportError:
        print("  pomegranate: not installed")

    for dtype in (torch.float64, torch.float32):
        hs = HMMSet([S], dtype=dtype)
        with torch.no_grad():
            band = torch.tensor([[trans[i, i], 1 - trans[i, i]] for i in range(S)], dtype=torch.float64)
            hs.set_transitions(band)
        pool = GaussianMixturePool(S, M, D, dtype=dtype)
        with torch.no_grad():
            pool.means.copy_(torch.from_numpy(means))
            pool.log_variances.copy_(torch.from_numpy(np.log(covars)))
            pool.log_weights.copy_(torch.from_numpy(np.log(weights)))
        model = MultiStreamHMM(hs, {"speech": pool})
        x = torch.from_numpy(X).to(dtype)
        units = torch.zeros(B, 1, dtype=torch.long)
        feats = {"speech": x}
        dname = str(dtype).replace("torch.", "")
        # same model as hmmlearn (free end): emissions + forward-backward with transition posteriors
        logA = torch.log(band).to(dtype)
        logpi = torch.log(torch.from_numpy(start)).to(dtype)

        def fb(method="backward", pool=pool, x=x, logA=logA, logpi=logpi):
            with torch.no_grad():
                em = pool(x)
                return forward_backward(em, logA, logpi, banded=True, return_transitions=True, method=method)

        fns[f"torchlip accumulate (HERest E-step, {dname})"] = (
            lambda model=model, feats=feats, units=units: accumulate(model, feats, units)
        )
        fns[f"torchlip emissions + forward_backward ({dname})"] = fb
        fns[f"torchlip emissions + forward_backward autograd ({dname})"] = lambda fb=fb: fb("autograd")
        checks[f"torchlip emissions + forward_backward ({dname})"] = float(fb().log_likelihood.double().sum())

    res = timeit_interleaved(fns, repeats)
    ref_time = res[REF][0] if REF in res else None
    for name, (best, med) in res.items():
        line(name, best, med, work, None if name == REF else ref_time)
        if name in checks and ref_logprob is not None:
            ll = checks[name]
            print(f"    log-likelihood {ll:.6f}  hmmlearn {ref_logprob:.6f}  rel.diff {abs(ll - ref_logprob) / abs(ref_logprob):.1e}")


def case_composite(repeats):
    B, U, E, T, D = 64, 40, 5, 1000, 39
    n_units = 50
    g = torch.Generator().manual_seed(0)
    print(f"case 2: composite HMMs, {B} sentences x {U} units x {E} states = {U * E} states, {T} frames, D={D}, M=2")
    hs = HMMSet([E] * n_units, max_skip=1)
    pool = GaussianMixturePool(hs.num_states, 2, D)
    with torch.no_grad():
        pool.means.copy_(torch.randn(pool.means.shape, generator=g))
    model = MultiStreamHMM(hs, {"speech": pool})
    units = torch.randint(0, n_units, (B, U), generator=g)
    x = torch.randn(B, T, D, generator=g)
    feats = {"speech": x}
    comp = hs.composite(units)
    with torch.no_grad():
        em = model.state_log_emissions(model.pool_log_likelihoods(feats), comp.states).detach()
        W = comp.log_transitions.detach()
    S, K = W.shape[1:]
    dense = torch.full((B, S, S), -math.inf)
    idx = torch.arange(S)
    for k in range(K):
        dense[:, idx[: S - k], idx[: S - k] + k] = W[:, : S - k, k]
    init, final = comp.log_initial.detach(), comp.log_final.detach()
    work = B * T * S
    fast = lambda: forward_backward(em, W, init, log_final=final, banded=True)  # noqa: E731
    fast_ag = lambda: forward_backward(em, W, init, log_final=final, banded=True, method="autograd")  # noqa: E731
    slow = lambda: forward_backward(em, dense, init, log_final=final)  # noqa: E731
    bf, mf = timeit(fast, repeats)
    line("forward_backward banded (left-to-right fast path)", bf, mf, work)
    ba, ma = timeit(fast_ag, repeats)
    line("forward_backward banded, posteriors by autograd", ba, ma, work)
    bd, md = timeit(slow, max(1, repeats // 3), warmup=False)
    line("forward_backward dense", bd, md, work)
    p_fast = fast().state_posteriors
    print(f"    fast path speed-up x{bd / bf:.1f}; max |posterior difference| banded vs dense "
          f"{float((p_fast - slow().state_posteriors).abs().max()):.1e}, float32 vs float64 "
          f"{float((p_fast.double() - forward_backward(em.double(), W.double(), init.double(), log_final=final.double(), banded=True).state_posteriors).abs().max()):.1e}")
    be, me = timeit(lambda: accumulate(model, feats, units), max(1, repeats // 2))
    line("accumulate (full E-step incl. emissions, banded)", be, me, work)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--case", choices=["all", "gmm", "composite"], default="all")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    if args.case in ("all", "gmm"):
        case_gmm_hmm(args.repeats)
    if args.case in ("all", "composite"):
        case_composite(args.repeats)


if __name__ == "__main__":
    main()
