"""MLPG specification: dense oracles, gradients, boundary/MSD rules, mixtures, GV, bad input."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import torchlip
from torchlip.functional import (
    DELTA_WINDOWS,
    global_variance,
    mlpg,
    mlpg_em,
    mlpg_gv,
    mlpg_variance,
    trajectory_log_likelihood,
)
from torchlip.functional.banded import SingularSystemError

from mlpg_oracle import dense_W, dense_mlpg, dense_per_sequence, dense_trajectory_ll

WINDOW_SETS = {
    "seed": DELTA_WINDOWS,
    "static+delta": DELTA_WINDOWS[:2],
    "static": DELTA_WINDOWS[:1],
    "five-tap": [(0, 0, [1.0]), (2, 2, [-0.2, -0.1, 0.0, 0.1, 0.2]), (2, 2, [0.3, 0.0, -0.6, 0.0, 0.3])],
    "asymmetric": [(0, 0, [1.0]), (0, 1, [-1.0, 1.0]), (1, 0, [1.0, -1.0])],
}
ENGINES = ["sweep", "cr"]


def random_problem(B, T, K, D, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(B, T, K * D, generator=g, dtype=torch.float64).to(dtype)
    prec = (torch.rand(B, T, K * D, generator=g, dtype=torch.float64) * 2 + 0.1).to(dtype)
    return mean, prec


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", list(WINDOW_SETS))
def test_matches_dense_solve_on_ragged_batches(name, dtype, engine):
    windows = WINDOW_SETS[name]
    K = len(windows)
    mean, prec = random_problem(3, 23, K, 2, dtype)
    lengths = torch.tensor([23, 17, 6])
    c = mlpg(mean, prec, windows, lengths=lengths, engine=engine)
    assert c.dtype == dtype and c.shape == (3, 23, 2)
    ref = dense_per_sequence(mean.double(), prec.double(), windows, lengths)
    tol = 1e-10 if dtype == torch.float64 else 2e-4
    torch.testing.assert_close(c.double(), ref, atol=tol, rtol=tol)
    assert bool((c[1, 17:] == 0).all()) and bool((c[2, 6:] == 0).all())


@pytest.mark.parametrize("engine", ENGINES)
def test_batched_equals_per_sequence_and_unbatched(engine):
    mean, prec = random_problem(4, 40, 3, 3)
    lengths = torch.tensor([40, 31, 12, 1])
    batched = mlpg(mean, prec, lengths=lengths, engine=engine)
    for b in range(4):
        L = int(lengths[b])
        single = mlpg(mean[b, :L], prec[b, :L], engine=engine)
        assert single.shape == (L, 3)
        torch.testing.assert_close(batched[b, :L], single, atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("D", [2, 5])
@pytest.mark.slow
def test_engines_agree_on_long_sequences(D):
    # Several assembly/factorisation blocks, with sequence ends and excluded frames on block boundaries.
    mean, prec = random_problem(2, 1500, 3, D, seed=3)
    lengths = torch.tensor([1500, 1001])
    mask = torch.rand(2, 1500, D, generator=torch.Generator().manual_seed(4)) > 0.02
    mask[:, 250:258] = False
    mask[0, 511:513] = False
    a = mlpg(mean, prec, lengths=lengths, mask=mask, engine="sweep")
    b = mlpg(mean, prec, lengths=lengths, mask=mask, engine="cr")
    torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)
    ref = dense_per_sequence(mean[:, :600], prec[:, :600], DELTA_WINDOWS, torch.tensor([600, 600]), mask[:, :600])
    torch.testing.assert_close(mlpg(mean[:, :600], prec[:, :600], mask=mask[:, :600]), ref, atol=1e-10, rtol=1e-10)


def test_padding_values_have_no_influence():
    mean, prec = random_problem(2, 30, 3, 2)
    lengths = torch.tensor([30, 18])
    c = mlpg(mean, prec, lengths=lengths)
    mean2, prec2 = mean.clone(), prec.clone()
    mean2[1, 18:] = float("nan")
    prec2[1, 18:] = 1e6
    c2 = mlpg(mean2, prec2, lengths=lengths)
    torch.testing.assert_close(c, c2, atol=0, rtol=0)


@pytest.mark.parametrize("engine", ENGINES)
def test_global_precision_equals_broadcast_per_frame(engine):
    mean, _ = random_problem(2, 25, 3, 2)
    g = torch.tensor([2.0, 0.5, 3.0, 1.5, 0.7, 0.2], dtype=torch.float64)
    a = mlpg(mean, g, engine=engine)
    b = mlpg(mean, g.expand(2, 25, 6).clone(), engine=engine)
    torch.testing.assert_close(a, b, atol=1e-13, rtol=1e-13)


@pytest.mark.parametrize("name", list(WINDOW_SETS))
@pytest.mark.slow
def test_unit_precision_is_the_least_squares_projection(name):
    windows = WINDOW_SETS[name]
    K = len(windows)
    T = 19
    mean, _ = random_problem(1, T, K, 1)
    c = mlpg(mean[0], torch.ones(K, dtype=torch.float64), windows)[:, 0]
    W, use = dense_W(T, windows)
    Wu = W[use]
    mu = mean[0].T.reshape(-1)[use]
    ref = torch.linalg.solve(Wu.T @ Wu, Wu.T @ mu)  # (W^T W)^{-1} W^T mu over the usable rows
    torch.testing.assert_close(c, ref, atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("T", [1, 2, 3])
def test_very_short_sequences(T, engine):
    mean, prec = random_problem(2, T, 3, 2)
    c = mlpg(mean, prec, engine=engine)
    ref = dense_per_sequence(mean, prec, DELTA_WINDOWS)
    torch.testing.assert_close(c, ref, atol=1e-12, rtol=1e-12)
    if T <= 2:  # no delta window fits: the static means come out unchanged
        torch.testing.assert_close(c, mean[..., :2], atol=1e-14, rtol=0)


@pytest.mark.parametrize("engine", ENGINES)
def test_msd_mask_generates_each_voiced_region_on_its_own(engine):
    T = 40
    mean, prec = random_problem(1, T, 3, 1, seed=5)
    voiced = torch.zeros(1, T, dtype=torch.bool)
    voiced[0, 3:15] = True
    voiced[0, 18:19] = True  # a single voiced frame: only its static row survives
    voiced[0, 22:37] = True
    c = mlpg(mean, prec, mask=voiced, engine=engine)[0, :, 0]
    assert bool((c[~voiced[0]] == 0).all())
    for a, b in [(3, 15), (18, 19), (22, 37)]:
        seg = mlpg(mean[0, a:b], prec[0, a:b], engine=engine)[:, 0]
        torch.testing.assert_close(c[a:b], seg, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(c[18], mean[0, 18, 0], atol=1e-14, rtol=0)
    ref = dense_mlpg(mean[0].reshape(T, 3), prec[0].reshape(T, 3), DELTA_WINDOWS, voiced[0])
    torch.testing.assert_close(c, ref, atol=1e-12, rtol=1e-12)


def test_per_dimension_mask():
    mean, prec = random_problem(2, 20, 3, 2, seed=9)
    mask = torch.ones(2, 20, 2, dtype=torch.bool)
    mask[0, 5:9, 1] = False
    c = mlpg(mean, prec, mask=mask)
    ref = dense_per_sequence(mean, prec, DELTA_WINDOWS, mask=mask)
    torch.testing.assert_close(c, ref, atol=1e-12, rtol=1e-12)


def test_zero_precision_rows_carry_no_information():
    mean, prec = random_problem(1, 30, 3, 1, seed=2)
    prec[0, 10:20, 0] = 0.0  # no static information there: filled in by the dynamics
    c = mlpg(mean, prec)
    mean2 = mean.clone()
    mean2[0, 10:20, 0] = 1e9  # irrelevant where the precision is zero
    torch.testing.assert_close(c, mlpg(mean2, prec), atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(c, dense_per_sequence(mean, prec, DELTA_WINDOWS), atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.slow
def test_gradcheck_mean_and_precision_on_a_ragged_batch(engine):
    mean, prec = random_problem(2, 9, 3, 2, seed=4)
    mean.requires_grad_(True)
    prec.requires_grad_(True)
    lengths = torch.tensor([9, 6])
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[0, 4] = False
    f = lambda m, p: mlpg(m, p, lengths=lengths, mask=mask, engine=engine)  # noqa: E731
    assert torch.autograd.gradcheck(f, (mean, prec), eps=1e-6, atol=1e-7)


def test_gradients_match_autograd_through_a_dense_solve():
    mean, prec = random_problem(1, 12, 3, 1, seed=8)
    m1, p1 = mean.clone().requires_grad_(), prec.clone().requires_grad_()
    w = torch.randn(1, 12, 1, dtype=torch.float64)
    (mlpg(m1, p1) * w).sum().backward()
    m2, p2 = mean.clone().requires_grad_(), prec.clone().requires_grad_()
    W, use = dense_W(12, DELTA_WINDOWS)
    mu = m2[0].T.reshape(-1)
    p = p2[0].T.reshape(-1) * use
    c = torch.linalg.solve(W.T @ (p[:, None] * W), W.T @ (p * mu))
    (c * w[0, :, 0]).sum().backward()
    torch.testing.assert_close(m1.grad, m2.grad, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(p1.grad, p2.grad, atol=1e-10, rtol=1e-10)


def test_global_precision_gradient_is_summed_over_frames():
    mean, _ = random_problem(2, 15, 3, 1)
    g = torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64, requires_grad=True)
    mlpg(mean, g).pow(2).sum().backward()
    full = g.detach().expand(2, 15, 3).clone().requires_grad_()
    mlpg(mean, full).pow(2).sum().backward()
    torch.testing.assert_close(g.grad, full.grad.sum((0, 1)), atol=1e-12, rtol=1e-12)


def test_float32_gradients_are_float32():
    mean, prec = random_problem(2, 10, 3, 2, dtype=torch.float32)
    mean.requires_grad_(True)
    mlpg(mean, prec).sum().backward()
    assert mean.grad.dtype == torch.float32 and torch.isfinite(mean.grad).all()


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("name", ["seed", "five-tap"])
def test_trajectory_log_likelihood_equals_dense_multivariate_normal(name, engine):
    windows = WINDOW_SETS[name]
    K = len(windows)
    mean, prec = random_problem(2, 14, K, 2, seed=6)
    lengths = torch.tensor([14, 9])
    c = torch.randn(2, 14, 2, dtype=torch.float64)
    ll = trajectory_log_likelihood(c, mean, prec, windows, lengths=lengths, engine=engine)
    ref = torch.zeros(2, dtype=torch.float64)
    for b in range(2):
        L = int(lengths[b])
        for d in range(2):
            cols = [k * 2 + d for k in range(K)]
            ref[b] += dense_trajectory_ll(c[b, :L, d], mean[b, :L][:, cols], prec[b, :L][:, cols], windows)
    torch.testing.assert_close(ll, ref, atol=1e-9, rtol=1e-10)


@pytest.mark.parametrize("engine", ENGINES)
def test_trajectory_log_likelihood_gradcheck(engine):
    mean, prec = random_problem(2, 8, 3, 1, seed=7)
    c = torch.randn(2, 8, 1, dtype=torch.float64, requires_grad=True)
    mean.requires_grad_(True)
    prec.requires_grad_(True)
    lengths = torch.tensor([8, 5])
    f = lambda c_, m, p: trajectory_log_likelihood(c_, m, p, lengths=lengths, engine=engine)  # noqa: E731
    assert torch.autograd.gradcheck(f, (c, mean, prec), eps=1e-6, atol=1e-6)


def test_trajectory_likelihood_is_maximised_by_the_mlpg_output():
    mean, prec = random_problem(1, 30, 3, 2, seed=1)
    c = mlpg(mean, prec)
    best = trajectory_log_likelihood(c, mean, prec)
    for s in range(5):
        noisy = c + 0.01 * torch.randn(c.shape, generator=torch.Generator().manual_seed(s), dtype=c.dtype)
        assert float(trajectory_log_likelihood(noisy, mean, prec)) < float(best)


@pytest.mark.parametrize("engine", ENGINES)
def test_posterior_variance_is_the_diagonal_of_the_inverse(engine):
    mean, prec = random_problem(1, 16, 3, 1, seed=3)
    var = mlpg_variance(prec, engine=engine)[0, :, 0]
    W, use = dense_W(16, DELTA_WINDOWS)
    p = prec[0].T.reshape(-1) * use
    ref = torch.linalg.inv(W.T @ (p[:, None] * W)).diagonal()
    torch.testing.assert_close(var, ref, atol=1e-12, rtol=1e-12)


# --- mixtures -----------------------------------------------------------------------------------------------


def mixture_problem(B=2, T=40, M=3, D=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(B, T, M, 3 * D, generator=g, dtype=torch.float64) * 2
    precs = torch.rand(B, T, M, 3 * D, generator=g, dtype=torch.float64) * 3 + 0.2
    logw = torch.log_softmax(torch.randn(B, T, M, generator=g, dtype=torch.float64), -1)
    return logw, means, precs


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.slow
def test_mlpg_em_likelihood_never_decreases(seed):
    logw, means, precs = mixture_problem(seed=seed)
    c, hist = mlpg_em(logw, means, precs, lengths=torch.tensor([40, 27]), max_iterations=30)
    assert c.shape == (2, 40, 2)
    diffs = hist[1:] - hist[:-1]
    assert bool((diffs >= -1e-9 * hist[:-1].abs()).all()), diffs
    assert bool((hist[-1] > hist[0]).all())


def test_mlpg_em_statistics_at_the_solution():
    # converged: the posterior-weighted single Gaussian at c regenerates c, and its posteriors are the
    # boundary-rule ones (a dense oracle: rows whose window leaves the sequence take no part)
    logw, means, precs = mixture_problem(B=1, T=25, M=3, D=2, seed=5)
    c, hist, (mu, p) = mlpg_em(logw, means, precs, max_iterations=300, tolerance=1e-15, return_statistics=True)
    assert mu.shape == p.shape == (1, 25, 6)
    torch.testing.assert_close(mlpg(mu, p), c, atol=1e-7, rtol=1e-7)
    W, use = dense_W(25, DELTA_WINDOWS)
    for d in range(2):
        o = (W @ c[0, :, d]).reshape(3, 25).T  # (T, K)
        cols = [k * 2 + d for k in range(3)]
        pr, mn = precs[0][..., cols], means[0][..., cols]
        lp = 0.5 * (pr.log() - pr * (o[:, None, :] - mn) ** 2)
        ok = use.reshape(3, 25).T[:, None, :]
        lp_all = torch.where(ok, lp, 0.0).sum(-1)
        if d == 0:
            total = lp_all
        else:
            total = total + lp_all
    g = torch.softmax(total + logw[0], -1)  # (T, M), both dimensions share the component
    want_p = (g[..., None] * precs[0]).sum(1)
    torch.testing.assert_close(p[0], want_p, atol=1e-10, rtol=1e-10)
    c2, _ = mlpg_em(logw, means, precs, max_iterations=300, tolerance=1e-15)
    assert torch.equal(c2, c)


def test_mlpg_em_with_one_component_is_mlpg():
    logw, means, precs = mixture_problem(M=1, seed=3)
    c, hist = mlpg_em(logw, means, precs)
    torch.testing.assert_close(c, mlpg(means[:, :, 0], precs[:, :, 0]), atol=1e-12, rtol=1e-12)
    assert hist.shape[0] <= 2


def test_mlpg_em_reaches_a_stationary_point_of_the_mixture_likelihood():
    logw, means, precs = mixture_problem(B=1, T=25, M=2, D=1, seed=11)
    c, hist = mlpg_em(logw, means, precs, max_iterations=200, tolerance=1e-14)
    # The gradient of L(c) = sum_t log sum_m w N((Wc)_t) at the EM fixed point is ~0.
    x = c.detach().clone().requires_grad_(True)
    W, use = dense_W(25, DELTA_WINDOWS)
    o = (W @ x[0, :, 0]).reshape(3, 25).T  # (T, K)
    lp = 0.5 * (precs[0].log() - math.log(2 * math.pi) - precs[0] * (o[:, None, :] - means[0]) ** 2)
    lp = torch.where(use.reshape(3, 25).T[:, None, :], lp, 0.0).sum(-1) + logw[0]
    L = torch.logsumexp(lp, -1).sum()
    L.backward()
    assert float(x.grad.abs().max()) < 1e-5
    torch.testing.assert_close(L.detach(), hist[-1, 0], atol=1e-8, rtol=1e-10)


# --- global variance ---------------------------------------------------------------------------------------


def test_gv_raises_variance_toward_target_and_stays_close_to_mlpg():
    T = 200
    t = torch.arange(T, dtype=torch.float64)
    static = torch.sin(t / 6.0)[None, :, None]
    mean = torch.cat([static * 0.5, torch.zeros(1, T, 2, dtype=torch.float64)], -1)  # over-smoothed model
    prec = torch.tensor([1.0, 30.0, 30.0], dtype=torch.float64)
    c0 = mlpg(mean, prec)
    v0 = global_variance(c0)
    target = torch.tensor([0.5], dtype=torch.float64)  # variance of sin = 0.5
    c1 = mlpg_gv(mean, prec, target, torch.tensor([100.0], dtype=torch.float64), iterations=30)
    v1 = global_variance(c1)
    assert float(v1) > float(v0)
    assert abs(float(v1) - 0.5) < abs(float(v0) - 0.5) * 0.2
    # Likelihood per frame of the static+dynamic model drops only moderately.
    ll0 = trajectory_log_likelihood(c0, mean, prec) / T
    ll1 = trajectory_log_likelihood(c1, mean, prec) / T
    assert float(ll0) > float(ll1) > float(ll0) - 1.0
    # Shape is kept: strongly correlated with the MLPG trajectory.
    r = torch.corrcoef(torch.stack([c0.flatten(), c1.flatten()]))[0, 1]
    assert float(r) > 0.99


def test_gv_weight_zero_is_mlpg_and_module_modes():
    mean, prec = random_problem(2, 30, 3, 2)
    gm, gvar = torch.tensor([1.0, 2.0]), torch.tensor([0.1, 0.1])
    torch.testing.assert_close(mlpg_gv(mean, prec, gm, 1 / gvar, gv_weight=0.0), mlpg(mean, prec))
    layer = torchlip.MLPGWithGV(gm, gvar)
    layer.train()
    torch.testing.assert_close(layer(mean, prec), mlpg(mean, prec))
    layer.eval()
    out = layer(mean, prec)
    assert out.shape == (2, 30, 2) and torch.isfinite(out).all()
    assert float(global_variance(out)[0, 1]) > float(global_variance(mlpg(mean, prec))[0, 1])


def test_mlpg_module_is_a_differentiable_layer():
    layer = torchlip.MLPG()
    net = torch.nn.Linear(4, 6).double()
    x = torch.randn(2, 20, 4, dtype=torch.float64)
    out = net(x)
    c = layer(out, torch.ones(6, dtype=torch.float64))
    c.pow(2).mean().backward()
    assert net.weight.grad is not None and torch.isfinite(net.weight.grad).all()
    assert "windows" in repr(layer)


# --- bad input ------------------------------------------------------------------------------------------


def test_bad_input_raises_value_errors_naming_the_argument():
    mean, prec = random_problem(2, 10, 3, 2)
    with pytest.raises(ValueError, match="mean"):
        mlpg(mean[..., :5], prec[..., :5])  # 5 is not a multiple of 3 windows
    with pytest.raises(ValueError, match="mean"):
        mlpg(torch.zeros(3), torch.ones(3))
    with pytest.raises(ValueError, match="precision"):
        mlpg(mean, prec[..., :3])
    bad = mean.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="mean: contains NaN"):
        mlpg(bad, prec)
    badp = prec.clone()
    badp[1, 2, 0] = float("inf")
    with pytest.raises(ValueError, match="precision: contains NaN or Inf"):
        mlpg(mean, badp)
    badp[1, 2, 0] = -1.0
    with pytest.raises(ValueError, match="precision: must be non-negative"):
        mlpg(mean, badp)
    with pytest.raises(ValueError, match="lengths"):
        mlpg(mean, prec, lengths=torch.tensor([10]))
    with pytest.raises(ValueError, match="lengths"):
        mlpg(mean, prec, lengths=torch.tensor([10, 11]))
    with pytest.raises(ValueError, match="mask"):
        mlpg(mean, prec, mask=torch.ones(2, 10))
    with pytest.raises(ValueError, match="windows"):
        mlpg(mean, prec, windows=[(1, 1, [1.0, 2.0])])
    with pytest.raises(ValueError, match="engine"):
        mlpg(mean, prec, engine="lapack")


def test_bad_input_is_checked_by_both_engines():
    mean, prec = random_problem(1, 10, 3, 1)
    prec[0, 4, 1] = float("nan")
    for engine in ENGINES:
        with pytest.raises(ValueError, match="precision"):
            mlpg(mean, prec, engine=engine)


@pytest.mark.parametrize("engine", ENGINES)
def test_singular_system_is_a_clear_error(engine):
    mean, prec = random_problem(2, 50, 3, 2)
    prec[1, :, 1] = 0.0  # dimension 1 of batch element 1: no static information at all
    with pytest.raises(SingularSystemError, match="batch element 1, dimension 1"):
        mlpg(mean, prec, engine=engine)
    # ... which is a ValueError
    with pytest.raises(ValueError):
        mlpg(mean, prec, engine=engine)


# --- property-based ---------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    T=st.integers(1, 30),
    D=st.integers(1, 3),
    seed=st.integers(0, 10_000),
    window=st.sampled_from(list(WINDOW_SETS)),
    cut=st.floats(0.0, 1.0),
)
def test_random_problems_match_the_dense_oracle(T, D, seed, window, cut):
    windows = WINDOW_SETS[window]
    mean, prec = random_problem(2, T, len(windows), D, seed=seed)
    lengths = torch.tensor([T, max(1, int(round(cut * T)))])
    c = mlpg(mean, prec, windows, lengths=lengths)
    ref = dense_per_sequence(mean, prec, windows, lengths)
    torch.testing.assert_close(c, ref, atol=1e-9, rtol=1e-9)


def test_many_short_sequences_regrouped_into_lanes_match_both_references():
    # B * D = 27 sequences of D = 3 are regrouped into lanes of 16 (with padding lanes) on CPU.
    mean, prec = random_problem(9, 21, 3, 3, seed=12)
    lengths = torch.tensor([21, 20, 3, 1, 21, 7, 15, 2, 9])
    mask = torch.rand(9, 21, generator=torch.Generator().manual_seed(1)) > 0.1
    ref = dense_per_sequence(mean, prec, DELTA_WINDOWS, lengths, mask)
    m1, p1 = mean.clone().requires_grad_(), prec.clone().requires_grad_()
    m2, p2 = mean.clone().requires_grad_(), prec.clone().requires_grad_()
    c1 = mlpg(m1, p1, lengths=lengths, mask=mask, engine="sweep")
    c2 = mlpg(m2, p2, lengths=lengths, mask=mask, engine="cr")
    torch.testing.assert_close(c1, ref, atol=1e-11, rtol=1e-11)
    torch.testing.assert_close(c2, ref, atol=1e-11, rtol=1e-11)
    w = torch.randn(c1.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    (c1 * w).sum().backward()
    (c2 * w).sum().backward()
    torch.testing.assert_close(m1.grad, m2.grad, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(p1.grad, p2.grad, atol=1e-10, rtol=1e-10)
    ll1 = trajectory_log_likelihood(c1.detach(), mean, prec, lengths=lengths, mask=mask, engine="sweep")
    ll2 = trajectory_log_likelihood(c1.detach(), mean, prec, lengths=lengths, mask=mask, engine="cr")
    torch.testing.assert_close(ll1, ll2, atol=1e-9, rtol=1e-11)
    torch.testing.assert_close(mlpg_variance(prec, lengths=lengths, mask=mask, engine="sweep"),
                               mlpg_variance(prec, lengths=lengths, mask=mask, engine="cr"), atol=1e-12, rtol=1e-12)


def test_concurrent_calls_from_python_threads_are_safe():
    from concurrent.futures import ThreadPoolExecutor

    problems = [random_problem(3, 200, 3, 4, seed=s) for s in range(6)]
    expected = [mlpg(m, p) for m, p in problems]
    with ThreadPoolExecutor(max_workers=3) as pool:
        results = list(pool.map(lambda mp: mlpg(*mp), problems))
    for got, exp in zip(results, expected):
        torch.testing.assert_close(got, exp, atol=0, rtol=0)


@pytest.mark.slow
def test_serial_and_parallel_kernels_agree(monkeypatch):
    from torchlip.functional import _ldl_sweep

    mean, prec = random_problem(5, 300, 3, 9, seed=21)
    lengths = torch.tensor([300, 250, 3, 100, 299])
    results = []
    for threshold in (1 << 62, 0):  # always serial, then always parallel
        monkeypatch.setattr(_ldl_sweep._Kernel, "PARALLEL_FROM", threshold)
        m, p = mean.clone().requires_grad_(), prec.clone().requires_grad_()
        c = mlpg(m, p, lengths=lengths)
        c.pow(2).sum().backward()
        var = mlpg_variance(prec, lengths=lengths)
        results.append((c.detach(), m.grad, p.grad, var))
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_window_objects_are_validated_too():
    from torchlip.windows import Window

    mean, prec = random_problem(1, 10, 2, 1)
    with pytest.raises(ValueError, match="windows"):
        mlpg(mean, prec, windows=(Window(0, 0, (1.0,)), Window(1, 1, (1.0, 2.0))))
