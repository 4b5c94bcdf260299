"""The avatar retargeting solve against SciPy's bounded least squares, on retargeting-sized problems.

    python benchmarks/bench_retarget.py [--threads 1] [--repeats 3]

The programme of :mod:`torchlip.functional.retarget` (``T`` frames, ``K`` morph targets, 3 lip features, the
ridge and first-difference smoothness of :func:`torchlip.animation.retargeting.retarget`, weights in [0, 1]),
built from the ARKit procedural head's measured geometry and a synthetic speech-like trajectory, solved by

* ``box_qp``: ADMM on the Kronecker-diagonalised Hessian, then the exact polish on the free set;
* ``scipy bvls``: ``scipy.optimize.lsq_linear(method="bvls")`` on the stacked dense problem (up to
  ``--bvls-max`` unknowns);
* ``scipy trf``: ``lsq_linear(method="trf", lsmr)`` on the stacked sparse problem, tolerance 1e-10.

It prints the best-of-repeats seconds, the ratio to ``box_qp`` and the largest weight difference from
``box_qp``'s answer (each solver's objective is printed relative to the smallest).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def problem(T: int, avatar):
    from torchlip.animation.retargeting import _FEATURE_WEIGHTS, avatar_targets, measure

    t = torch.arange(T, dtype=torch.float64) / 30.0
    op = 6 + 5 * torch.sin(2 * np.pi * 1.7 * t) + 2 * torch.sin(2 * np.pi * 0.45 * t)
    op[(t * 3.1 % 1.0) < 0.12] = 0.3  # closures
    traj = torch.stack([op, 50 + 3 * torch.sin(2 * np.pi * 0.6 * t)], 1)
    cal = {"opening": {"closed": 0.5, "rest": 5.0, "open": 12.0}, "width": {"closed": 46.0, "rest": 50.0, "open": 54.0}}
    geo = measure(avatar)
    r, _ = avatar_targets(traj, ("opening", "width"), geo, cal)
    s = torch.tensor(_FEATURE_WEIGHTS, dtype=torch.float64) / (geo.open - geo.closed)
    cost = torch.as_tensor(geo.cost)
    rho = 0.02 * (1 + 0.1 * cost / cost.mean())
    return torch.as_tensor(geo.A), r, s, rho, (0.01 * 30.0) ** 2


def stacked(A, r, s, rho, lam, sparse: bool):
    import scipy.sparse as sp

    T, K = r.shape[0], A.shape[1]
    A, r, s, rho = A.numpy(), r.numpy(), s.numpy(), rho.numpy()
    I_T = sp.identity(T, format="csr")
    D = sp.diags([-np.ones(T - 1), np.ones(T - 1)], [0, 1], shape=(T - 1, T))
    C = sp.vstack([sp.kron(I_T, sp.csr_matrix(s[:, None] * A)), sp.kron(I_T, sp.diags(np.sqrt(rho))),
                   np.sqrt(lam) * sp.kron(D, sp.identity(K))]).tocsr()
    d = np.concatenate([(s * r).reshape(-1), np.zeros(T * K), np.zeros((T - 1) * K)])
    return (C if sparse else C.toarray()), d


def best(fn, repeats):
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, nargs="+", default=[30, 90, 300, 900])
    ap.add_argument("--bvls-max", type=int, default=800, help="run BVLS up to this many unknowns T*K (it is cubic)")
    args = ap.parse_args(argv)
    from scipy.optimize import lsq_linear

    from torchlip.animation.avatar import load_avatar
    from torchlip.animation.procedural_avatars import write_procedural_avatar
    from torchlip.functional.retarget import box_qp, lsq_terms, qp_objective

    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as d:
        avatar = load_avatar(write_procedural_avatar(Path(d) / "arkit.glb", "arkit"))
    print(f"ARKit head, K = {len(avatar.target_names)} targets; torch threads {torch.get_num_threads()}")
    for T in args.frames:
        A, r, s, rho, lam = problem(T, avatar)
        M, B = lsq_terms(A, r, s, rho)
        t_ours, W = best(lambda: box_qp(M, B, lam), args.repeats)
        rows = [("box_qp", t_ours, W.numpy())]
        if T * A.shape[1] <= args.bvls_max:
            C, dv = stacked(A, r, s, rho, lam, sparse=False)
            t, res = best(lambda: lsq_linear(C, dv, bounds=(0, 1), method="bvls", tol=1e-12), 1)
            rows.append(("scipy bvls", t, res.x.reshape(T, -1)))
        C, dv = stacked(A, r, s, rho, lam, sparse=True)
        t, res = best(lambda: lsq_linear(C, dv, bounds=(0, 1), method="trf", lsmr_tol="auto", tol=1e-10), 1)
        rows.append(("scipy trf", t, res.x.reshape(T, -1)))
        objs = [float(qp_objective(torch.as_tensor(w), M, B, lam)) for _, _, w in rows]
        low = min(objs)
        for (name, t, w), o in zip(rows, objs):
            print(f"T={T:5d} {name:11s} {t:8.3f} s  {t / t_ours:7.1f}x box_qp  max |w - box_qp| {np.abs(w - W.numpy()).max():.1e}"
                  f"  objective - best {o - low:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
