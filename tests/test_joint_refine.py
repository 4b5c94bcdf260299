"""MGE refinement of the joint-density model (torchlip.joint.refine): the write-back into the mixture, the
objective against a dense-solve oracle, the optimiser, and train.py with ``[joint] refine_epochs``."""

import json

import pytest
import torch

from torchlip.joint import functional as JF
from torchlip.joint.refine import generation_error, joint_from_conditional, refine_conditional
from torchlip.synthesis import LipSynthesizer
from torchlip.windows import DELTA_WINDOWS, as_windows

from fixture_models import TINY_JOINT, train_py

F64 = torch.float64


def _spd(F, g):
    A = torch.randn(F, F, generator=g, dtype=F64)
    return A @ A.T / F + 0.2 * torch.eye(F, dtype=F64)


def _mixture(M=3, P=4, D=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    Q = 3 * D
    covs = torch.stack([_spd(P + Q, g) for _ in range(M)])
    means = torch.randn(M, P + Q, generator=g, dtype=F64)
    return JF.GMM(torch.log(torch.full((M,), 1.0 / M, dtype=F64)), means, covs), g


def _dense_window_matrix(T, D, windows):
    """W (T·K·D, T·D): row (t, k, d) applies window k at frame t to dimension d; and the row mask (T·K·D,):
    a row whose window reaches past the ends gets zero precision (HTS's boundary rule, as MLPG applies it)."""
    ws = as_windows(windows)
    K = len(ws)
    W = torch.zeros(T, K, D, T, D, dtype=F64)
    keep = torch.ones(T, K, D, dtype=F64)
    for k, (left, right, coef) in enumerate(ws):
        for t in range(T):
            if t - left < 0 or t + right >= T:
                keep[t, k] = 0.0
            for j, c in enumerate(coef):
                tau = t + j - left
                if 0 <= tau < T:
                    for d in range(D):
                        W[t, k, d, tau, d] = float(c)
    return W.reshape(T * K * D, T * D), keep.reshape(-1)


def test_joint_from_conditional_conditions_back():
    gmm, g = _mixture()
    P = 4
    cond = JF.condition(gmm, P)
    M, Q, _ = cond.regression.shape
    A = cond.regression + 0.3 * torch.randn(cond.regression.shape, generator=g, dtype=F64)
    b = cond.y_means + torch.randn(cond.y_means.shape, generator=g, dtype=F64)
    S = torch.exp(0.2 * torch.randn(M, Q, generator=g, dtype=F64))
    Dn = S[:, :, None] * cond.covariances * S[:, None, :]
    new = JF.Conditional(cond.z_means, cond.z_precision_cholesky, A, b, Dn)
    joint = joint_from_conditional(gmm, new, P)
    # the speech block and the weights are untouched, the joint covariances stay positive definite
    torch.testing.assert_close(joint.covariances[:, :P, :P], gmm.covariances[:, :P, :P], rtol=0, atol=0)
    torch.testing.assert_close(joint.means[:, :P], gmm.means[:, :P], rtol=0, atol=0)
    assert bool((torch.linalg.eigvalsh(joint.covariances) > 0).all())
    back = JF.condition(joint, P)
    torch.testing.assert_close(back.regression, A, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(back.y_means, b, atol=0, rtol=0)
    torch.testing.assert_close(back.covariances, Dn, atol=1e-10, rtol=1e-10)
    # the unrefined conditionals give the mixture back
    same = joint_from_conditional(gmm, cond, P)
    torch.testing.assert_close(same.covariances, gmm.covariances, atol=1e-12, rtol=1e-12)


def _batch(T=(9, 6), M=3, P=4, D=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    B, Tm = len(T), max(T)
    z = torch.randn(B, Tm, P, generator=g, dtype=F64)
    post = torch.softmax(torch.randn(B, Tm, M, generator=g, dtype=F64), -1)
    y = torch.randn(B, Tm, D, generator=g, dtype=F64)
    valid = torch.rand(B, Tm, generator=g) > 0.2
    lengths = torch.tensor(T)
    for b, t in enumerate(T):
        valid[b, t:] = False
    return z, post, y, valid, lengths


def _dense_error(A, b, s, mz, var, z, post, y, valid, lengths, windows):
    """The same objective with per-utterance dense normal equations (torch.linalg.solve), loops over frames."""
    D = y.shape[-1]
    total, n = 0.0, 0
    for u in range(z.shape[0]):
        T = int(lengths[u])
        prec = torch.exp(-2.0 * s) / var  # (M, Q)
        mu = torch.stack([torch.stack([b[m] + A[m] @ (z[u, t] - mz[m]) for m in range(A.shape[0])])
                          for t in range(T)])  # (T, M, Q)
        pbar = post[u, :T] @ prec
        mbar = (post[u, :T, :, None] * prec[None] * mu).sum(1) / pbar
        W, keep = _dense_window_matrix(T, D, windows)
        Pm = torch.diag(pbar.reshape(-1) * keep)
        c = torch.linalg.solve(W.T @ Pm @ W, W.T @ Pm @ mbar.reshape(-1)).reshape(T, D)
        v = valid[u, :T]
        total = total + ((c - y[u, :T]) ** 2).sum(-1)[v].sum()
        n += int(v.sum()) * D
    return total / n


def test_generation_error_and_gradients_match_a_dense_solve():
    gmm, g = _mixture()
    cond = JF.condition(gmm, 4)
    var = torch.diagonal(cond.covariances, dim1=-2, dim2=-1)
    z, post, y, valid, lengths = _batch()
    args = []
    for t in (cond.regression, cond.y_means, 0.1 * torch.randn(var.shape, generator=g, dtype=F64)):
        args.append(t.clone().requires_grad_(True))
    got = generation_error(*args, cond.z_means, var, z, post, y, valid, DELTA_WINDOWS, lengths)
    got_g = torch.autograd.grad(got, args)
    ref_args = [a.detach().clone().requires_grad_(True) for a in args]
    ref = _dense_error(*ref_args, cond.z_means, var, z, post, y, valid, lengths, DELTA_WINDOWS)
    ref_g = torch.autograd.grad(ref, ref_args)
    torch.testing.assert_close(got, ref, atol=1e-10, rtol=1e-10)
    for a, r in zip(got_g, ref_g):
        torch.testing.assert_close(a, r, atol=1e-9, rtol=1e-8)


def test_refinement_lowers_the_error_and_keeps_frozen_parameters():
    gmm, _ = _mixture()
    cond = JF.condition(gmm, 4)
    z, post, y, valid, lengths = _batch()
    zs = [z[u, : int(t)] for u, t in enumerate(lengths)]
    ps = [post[u, : int(t)] for u, t in enumerate(lengths)]
    ys = [y[u, : int(t)] for u, t in enumerate(lengths)]
    vs = [valid[u, : int(t)] for u, t in enumerate(lengths)]
    res = refine_conditional(cond, zs, ps, ys, vs, DELTA_WINDOWS, epochs=40, lr=0.05)
    assert len(res.history) == 41 and res.history[-1] < 0.8 * res.history[0]
    var = torch.diagonal(cond.covariances, dim1=-2, dim2=-1)
    # history[0] is the ML conditionals' error
    torch.testing.assert_close(torch.tensor(res.history[0], dtype=F64),
                               generation_error(cond.regression, cond.y_means, torch.zeros_like(var), cond.z_means,
                                                var, z, post, y, valid, DELTA_WINDOWS, lengths))
    only = refine_conditional(cond, zs, ps, ys, vs, DELTA_WINDOWS, epochs=10, lr=0.05, parameters=("means",))
    assert torch.equal(only.conditional.regression, cond.regression)
    torch.testing.assert_close(only.conditional.covariances, cond.covariances, atol=0, rtol=0)
    assert not torch.equal(only.conditional.y_means, cond.y_means)
    assert only.history[-1] < only.history[0]
    none = refine_conditional(cond, zs, ps, ys, vs, DELTA_WINDOWS, epochs=0)
    assert torch.equal(none.conditional.y_means, cond.y_means) and len(none.history) == 1
    with pytest.raises(ValueError, match="parameters"):
        refine_conditional(cond, zs, ps, ys, vs, DELTA_WINDOWS, epochs=1, parameters=("bias",))
    with pytest.raises(ValueError, match="no valid lip frames"):
        refine_conditional(cond, zs, ps, ys, [v & False for v in vs], DELTA_WINDOWS, epochs=1)


@pytest.mark.slow
def test_train_py_with_refinement(tmp_path):
    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_JOINT.format(cache=tmp_path / "cache", transitions="none")
                    + "refine_epochs = 6\nrefine_lr = 0.02\nrefine_parameters = [\"means\", \"variances\"]\n")
    r = train_py(["--config", str(toml), "--out", str(tmp_path / "model"), "--no-eval"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads((tmp_path / "model" / "model.json").read_text())
    err = meta["training"]["mge_error"]
    assert len(err) == 7 and err[-1] < err[0]
    assert meta["config"]["joint"]["refine_parameters"] == ["means", "variances"]
    synth = LipSynthesizer.load(tmp_path / "model")
    x = torch.sin(torch.arange(16000, dtype=torch.float32) / 7.0) * 0.1
    out = synth.synth(x, 16000)
    assert bool(torch.isfinite(out.trajectory).all())
