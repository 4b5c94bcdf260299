"""HMM engine throughput against hmmlearn (its C++ log-space recursions), peers run in the same process.

Case ``recursions``: a 5-state left-to-right HMM (self-loop + next), 64 sequences x 300 frames, emissions
precomputed. ``forward_backward`` (with transition posteriors) in the dense ``(S, S)`` and the banded ``(S, 2)``
layout, float64 and float32, against hmmlearn's ``forward_log`` + ``backward_log`` + posteriors +
``compute_log_xi_sum`` per sequence (what its ``_fit_log`` E-step runs); ``viterbi`` against ``_hmmc.viterbi``
per sequence. torchlip's compiled kernel (the CPU default) and the tensor recursion (``engine="tensor"``, the
reference implementation) are both timed.

Case ``gmm``: the same model with 2-component, 39-dim diagonal GMM states: one E-step = emissions +
forward-backward + sufficient statistics (occupancies, first and second moments per component, transition
counts). hmmlearn: ``GMMHMM._do_estep`` and one EM iteration (``_do_estep`` + ``_do_mstep``); pomegranate
(if installed): ``DenseHMM.summarize``. torchlip: :func:`torchlip.hmm.accumulate` (HERest accumulators).

Case ``composite``: composite sentence HMMs (64 sentences of 40 units x 5 states = 200 states, 1000 frames):
forward-backward with the left-to-right (banded) fast path against the dense path, and the full E-step.

Case ``threading``: does a parallel compiled kernel slow the torch ops around it? Each numba threading
layer (and the serial kernel) runs in a fresh process: forward-backward after idle / right after torch ops,
and small elementwise torch ops / a product loop alone and right after the kernel.

Run: ``python benchmarks/bench_hmm.py [--repeats N] [--threads N] [--case all|recursions|gmm|composite|threading]``.
Throughput is frames x states per second; ``xN vs hmmlearn`` is hmmlearn's best time over ours.
Timings are the best (and median) of interleaved repeats; on a shared machine run it a few times.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

from torchlip.functional.hmm import forward_backward, viterbi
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


def left_to_right(S, p_self=0.9):
    """``(S, S)`` transition probabilities: self-loop ``p_self``, next ``1 - p_self``; the last state loops."""
    trans = np.zeros((S, S))
    for i in range(S):
        trans[i, i] = p_self if i < S - 1 else 1.0
        if i < S - 1:
            trans[i, i + 1] = 1 - p_self
    return trans


def case_recursions(repeats):
    S, B, T = 5, 64, 300
    rng = np.random.default_rng(0)
    trans = left_to_right(S)
    start = np.eye(S)[0]
    # log emissions of realistic size (39-dim Gaussians: around -50 per frame), favouring the chain's states
    seg = np.minimum((np.arange(T) * S) // T, S - 1)
    frames = -50.0 + 3.0 * rng.normal(size=(B, T, S))
    frames[:, np.arange(T), seg] += 5.0
    work = B * T * S
    print(f"case recursions: {S}-state left-to-right HMM, {B} sequences x {T} frames, emissions given")
    try:
        from hmmlearn import _hmmc
        from hmmlearn.utils import log_normalize
    except ImportError:
        print("  hmmlearn: not installed")
        return

    def peer_fb():  # per sequence, what hmmlearn's _fit_log + _accumulate_sufficient_statistics_log run
        total, posteriors, xi = 0.0, [], np.zeros((S, S))
        for b in range(B):
            lf = frames[b]
            logprob, fwd = _hmmc.forward_log(start, trans, lf)
            bwd = _hmmc.backward_log(start, trans, lf)
            post = fwd + bwd
            log_normalize(post, axis=1)
            with np.errstate(under="ignore"):
                posteriors.append(np.exp(post))
                xi += np.exp(_hmmc.compute_log_xi_sum(fwd, trans, bwd, lf))
            total += logprob
        return total

    def peer_viterbi():
        return [_hmmc.viterbi(start, trans, frames[b]) for b in range(B)]

    with np.errstate(divide="ignore"):
        logA = torch.from_numpy(np.log(trans))
        logpi = torch.from_numpy(np.log(start))
    nxt = torch.cat([torch.diagonal(logA, 1), logA.new_full((1,), -math.inf)])
    band = torch.stack([torch.diagonal(logA, 0), nxt], 1)  # (S, 2): self-loop, next
    fb_fns, vt_fns = {"hmmlearn": peer_fb}, {"hmmlearn": peer_viterbi}
    checks = {}
    for dtype in (torch.float64, torch.float32):
        d = str(dtype).replace("torch.", "")
        em = torch.from_numpy(frames).to(dtype)
        for layout, A, banded in (("dense", logA.to(dtype), False), ("banded", band.to(dtype), True)):
            for engine in ("compiled", "tensor"):
                name = f"{layout} {d} {engine}"
                fb_fns[name] = (lambda em=em, A=A, banded=banded, engine=engine: forward_backward(
                    em, A, logpi.to(dtype), banded=banded, return_transitions=True, engine=engine))
                vt_fns[name] = (lambda em=em, A=A, banded=banded, engine=engine: viterbi(
                    em, A, logpi.to(dtype), banded=banded, engine=engine))
            checks[f"{layout} {d}"] = float(fb_fns[f"{layout} {d} compiled"]().log_likelihood.double().sum())
    ref_ll = peer_fb()
    for title, fns, reps in (("forward_backward (with transition posteriors)", fb_fns, 2 * repeats),
                             ("viterbi", vt_fns, 8 * repeats)):
        print(f"  {title}")
        fast = {k: f for k, f in fns.items() if not k.endswith("tensor")}
        res = timeit_interleaved(fast, reps)  # the peer and the compiled kernels, round-robin
        for k, f in fns.items():  # the tensor recursion is slower: a few repeats on its own
            if k.endswith("tensor"):
                res[k] = timeit(f, max(1, repeats // 2))
        ref = res["hmmlearn"][0]
        for name in fns:
            best, med = res[name]
            line(("hmmlearn _hmmc (float64)" if name == "hmmlearn" else "torchlip " + name), best, med, work,
                 None if name == "hmmlearn" else ref)
    for name, v in checks.items():
        print(f"    log-likelihood {name}: rel. diff to hmmlearn {abs(v - ref_ll) / abs(ref_ll):.1e}")


def case_gmm_hmm(repeats):
    S, M, D, B, T = 5, 2, 39, 64, 300
    rng = np.random.default_rng(0)
    means = rng.normal(size=(S, M, D))
    covars = rng.uniform(0.5, 2.0, size=(S, M, D))
    weights = rng.dirichlet(np.ones(M), size=S)
    trans = left_to_right(S)
    start = np.eye(S)[0]
    # data drawn along the chain so that every state is visited
    seg = np.minimum((np.arange(T) * S) // T, S - 1)
    X = means[seg, 0][None] + rng.normal(size=(B, T, D))
    work = B * T * S
    print(f"case 1: {S}-state left-to-right GMM-HMM, M={M}, D={D}, {B} sequences x {T} frames (one E-step)")
    fns, checks = {}, {}
    REF = "hmmlearn GMMHMM._do_estep (float64)"
    EM = "hmmlearn GMMHMM EM iteration (_do_estep + _do_mstep)"
    try:
        from hmmlearn import hmm

        ref = hmm.GMMHMM(n_components=S, n_mix=M, covariance_type="diag", implementation="log", init_params="", params="stmcw")
        ref.startprob_, ref.transmat_, ref.means_, ref.covars_, ref.weights_ = start, trans, means, covars, weights
        ref.n_features = D
        ref._check()  # sets the (flat) priors' shapes, as fit() does
        Xf = X.reshape(B * T, D)
        lengths = [T] * B
        fns[REF] = lambda: ref._do_estep(Xf, lengths)

        def em_iteration():
            m = copy.deepcopy(ref)  # the M-step overwrites the parameters (the copy costs < 0.1 ms)
            stats, _ = m._do_estep(Xf, lengths)
            m._do_mstep(stats)

        fns[EM] = em_iteration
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
        line(name, best, med, work, None if name in (REF, EM) else ref_time)
        if EM in res and "accumulate" in name:
            print(f"    E-step x{res[EM][0] / best:.2f} vs one hmmlearn EM iteration")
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


def threading_probe(mode, repeats):
    """One process of case ``threading``: ``mode`` is ``serial`` or ``parallel`` (the layer comes from the
    environment). Prints one line of best / median times."""
    import numba

    from torchlip.functional import _hmm_compiled as HC

    B, T, S = 64, 300, 5
    g = torch.Generator().manual_seed(0)
    em = torch.randn(B, T, S, generator=g, dtype=torch.float64) * 3 - 50
    A = torch.log(torch.tensor([[0.9, 0.1]] * (S - 1) + [[1.0, 0.0]], dtype=torch.float64))
    init = torch.log(torch.eye(S, dtype=torch.float64)[0])
    HC._PARALLEL_WORK = {k: (0 if mode == "parallel" else 1 << 62) for k in HC._PARALLEL_WORK}
    z = torch.randn(B, T, S, dtype=torch.float64)
    y = torch.randn(B * T, 79, dtype=torch.float64)
    w = torch.randn(79, 10, dtype=torch.float64)

    def kernel():
        forward_backward(em, A, init, banded=True, return_transitions=True)

    def small_ops():  # 50 elementwise ops on a (B, T, S) tensor, 10-20 us each
        u = z
        for _ in range(50):
            u = u * 0.999
        return u

    def product():  # the GMM-sized product of an E-step, 5 times
        for _ in range(5):
            y @ w

    for _ in range(3):
        kernel(), small_ops(), product()
    runs = {k: [] for k in ("kernel idle", "kernel after torch ops", "small ops idle", "small ops after kernel",
                            "product idle", "product after kernel")}

    def tm(f):
        t0 = time.perf_counter()
        f()
        return time.perf_counter() - t0

    for _ in range(max(20, 8 * repeats)):
        time.sleep(0.005)
        runs["kernel idle"].append(tm(kernel))
        time.sleep(0.005)
        product()
        runs["kernel after torch ops"].append(tm(kernel))
        time.sleep(0.005)
        runs["small ops idle"].append(tm(small_ops))
        time.sleep(0.005)
        kernel()
        runs["small ops after kernel"].append(tm(small_ops))
        time.sleep(0.005)
        runs["product idle"].append(tm(product))
        time.sleep(0.005)
        kernel()
        runs["product after kernel"].append(tm(product))
    label = "serial kernel" if mode == "serial" else f"parallel, {numba.threading_layer()}"
    if os.environ.get("OMP_WAIT_POLICY"):
        label += f" + OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}"
    print(f"  {label:<40s} " + "  ".join(f"{k} {min(v) * 1e3:.2f}/{statistics.median(v) * 1e3:.2f}"
                                         for k, v in runs.items()))


def case_threading(repeats, threads):
    print("case threading: forward_backward kernel (64 x 300 x 5, banded) and torch ops; best/median ms;"
          " each line a fresh process")
    variants = [("serial", {}), ("parallel", {"NUMBA_THREADING_LAYER": "workqueue"}),
                ("parallel", {"NUMBA_THREADING_LAYER": "omp"}),
                ("parallel", {"NUMBA_THREADING_LAYER": "omp", "OMP_WAIT_POLICY": "passive"})]
    for mode, extra in variants:
        env = dict(os.environ, **extra)
        subprocess.run([sys.executable, __file__, "--probe", mode, "--repeats", str(repeats), "--threads",
                        str(threads)], env=env, check=False)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--case", choices=["all", "recursions", "gmm", "composite", "threading"], default="all")
    ap.add_argument("--probe", choices=["serial", "parallel"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.probe:
        threading_probe(args.probe, args.repeats)
        return
    import numba

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; numba {numba.__version__}, "
          f"{numba.config.NUMBA_NUM_THREADS} threads, layer {numba.config.THREADING_LAYER}")
    if args.case in ("all", "recursions"):
        case_recursions(args.repeats)
    if args.case in ("all", "gmm"):
        case_gmm_hmm(args.repeats)
    if args.case in ("all", "composite"):
        case_composite(args.repeats)
    if args.case in ("all", "threading"):
        case_threading(args.repeats, args.threads)


if __name__ == "__main__":
    main()
