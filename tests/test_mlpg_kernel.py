"""The streaming three-tap MLPG kernel (CPU, fewer than 8 dimensions) against the band kernel, the tensor
path (cyclic reduction) and dense oracles: values, gradients, ragged and masked batches, bad input."""

from __future__ import annotations

import pytest
import torch

from torchlip.functional import DELTA_WINDOWS, mlpg, mlpg_variance, trajectory_log_likelihood
from torchlip.functional import _mlpg_kernel, _mlpg_system
from torchlip.functional.banded import SingularSystemError
from torchlip.windows import as_windows

from mlpg_oracle import dense_W, dense_per_sequence

THREE_TAP = {
    "seed": DELTA_WINDOWS,
    "static+delta": DELTA_WINDOWS[:2],
    "static": DELTA_WINDOWS[:1],
    "asymmetric": [(0, 0, [1.0]), (0, 1, [-1.0, 1.0]), (1, 0, [1.0, -1.0])],
    "forward-difference": [(0, 0, [1.0]), (0, 1, [-1.0, 1.0])],
    "smoothing-first": [(1, 1, [0.25, 0.5, 0.25]), (0, 0, [1.0]), (1, 1, [-0.5, 0.0, 0.5])],
}


def random_problem(B, T, K, D, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(B, T, K * D, generator=g, dtype=torch.float64).to(dtype)
    prec = (torch.rand(B, T, K * D, generator=g, dtype=torch.float64) * 2 + 0.1).to(dtype)
    return mean, prec


def ragged(B, T, seed=1):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    lengths[0] = T
    mask = torch.rand(B, T, generator=g) > 0.15
    return lengths, mask


@pytest.fixture
def kernel_calls(monkeypatch):
    """Counts the calls of the streaming kernels."""
    calls = {"forward": 0, "gradients": 0}
    for name in calls:
        original = getattr(_mlpg_kernel, "mlpg_" + name)

        def counted(*args, _original=original, _name=name, **kwargs):
            calls[_name] += 1
            return _original(*args, **kwargs)

        monkeypatch.setattr(_mlpg_kernel, "mlpg_" + name, counted)
    return calls


def band_kernel(monkeypatch):
    """Route every CPU solve through the band kernel (the streaming one is used below 8 dimensions)."""
    monkeypatch.setattr(_mlpg_system, "_STREAM_BELOW_D", 0)


def values_and_gradients(mean, prec, windows, weights, **kw):
    m, p = mean.clone().requires_grad_(), prec.clone().requires_grad_()
    c = mlpg(m, p, windows, **kw)
    (c * weights).sum().backward()
    return c.detach(), m.grad, p.grad


@pytest.mark.parametrize("name", list(THREE_TAP))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("B,T,D", [(1, 1, 1), (1, 2, 2), (1, 40, 2), (6, 37, 2), (9, 300, 3), (3, 61, 7)])
@pytest.mark.slow
def test_streaming_kernel_matches_band_kernel_tensor_path_and_dense(name, dtype, B, T, D, kernel_calls, monkeypatch):
    windows = THREE_TAP[name]
    K = len(windows)
    mean, prec = random_problem(B, T, K, D, dtype, seed=B * T + D)
    lengths, mask = ragged(B, T)
    kw = dict(lengths=lengths, mask=mask)
    w = torch.randn(B, T, D, generator=torch.Generator().manual_seed(3), dtype=torch.float64).to(dtype)
    ref = dense_per_sequence(mean.double(), prec.double(), windows, lengths, mask)
    stream = values_and_gradients(mean, prec, windows, w, **kw)
    assert kernel_calls == {"forward": 1, "gradients": 1}
    tensor = values_and_gradients(mean, prec, windows, w, engine="cr", **kw)
    band_kernel(monkeypatch)
    band = values_and_gradients(mean, prec, windows, w, **kw)
    assert kernel_calls == {"forward": 1, "gradients": 1}  # the band kernel took the last one
    tol = 1e-10 if dtype == torch.float64 else 2e-4
    torch.testing.assert_close(stream[0].double(), ref, atol=tol, rtol=tol)
    for a, b, c in zip(stream, tensor, band):
        assert a.dtype == dtype and a.shape == b.shape == c.shape
        torch.testing.assert_close(a, b, atol=tol, rtol=tol)
        torch.testing.assert_close(a, c, atol=tol, rtol=tol)


@pytest.mark.parametrize("name", ["seed", "asymmetric", "smoothing-first"])
@pytest.mark.slow
def test_streaming_gradcheck_ragged_masked_broadcast_and_unbatched(name):
    windows = THREE_TAP[name]
    K = len(windows)
    mean, prec = random_problem(3, 8, K, 2, seed=5)
    lengths = torch.tensor([8, 5, 7])
    mask = torch.ones(3, 8, 2, dtype=torch.bool)
    mask[0, 3, 1] = False
    mask[2, 0] = False
    m, p = mean.clone().requires_grad_(), prec.clone().requires_grad_()
    f = lambda m_, p_: mlpg(m_, p_, windows, lengths=lengths, mask=mask)  # noqa: E731
    assert torch.autograd.gradcheck(f, (m, p), eps=1e-6, atol=1e-7)
    g = (torch.rand(K * 2, dtype=torch.float64) + 0.5).requires_grad_()  # one global precision
    assert torch.autograd.gradcheck(lambda m_, g_: mlpg(m_, g_, windows), (m, g), eps=1e-6, atol=1e-7)
    m1, p1 = mean[1].clone().requires_grad_(), prec[1].clone().requires_grad_()  # unbatched (T, K*D)
    assert torch.autograd.gradcheck(lambda m_, p_: mlpg(m_, p_, windows), (m1, p1), eps=1e-6, atol=1e-7)


def test_streaming_gradients_equal_autograd_through_a_dense_solve():
    T, D = 14, 2
    mean, prec = random_problem(1, T, 3, D, seed=9)
    w = torch.randn(1, T, D, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    c, gm, gp = values_and_gradients(mean, prec, DELTA_WINDOWS, w)
    W, use = dense_W(T, DELTA_WINDOWS)
    for d in range(D):
        m = mean[0, :, d::D].clone().requires_grad_()  # (T, K): window k at column k
        p = prec[0, :, d::D].clone().requires_grad_()
        pw = p.T.reshape(-1) * use
        cd = torch.linalg.solve(W.T @ (pw[:, None] * W), W.T @ (pw * m.T.reshape(-1)))
        (cd * w[0, :, d]).sum().backward()
        torch.testing.assert_close(c[0, :, d], cd.detach(), atol=1e-12, rtol=1e-12)
        torch.testing.assert_close(gm[0, :, d::D], m.grad, atol=1e-12, rtol=1e-12)
        torch.testing.assert_close(gp[0, :, d::D], p.grad, atol=1e-12, rtol=1e-12)


@pytest.mark.slow
def test_broadcast_upstream_gradient_equals_an_explicit_one():
    mean, prec = random_problem(4, 50, 3, 2, seed=6)
    lengths, mask = ragged(4, 50, seed=2)
    m1, p1 = mean.clone().requires_grad_(), prec.clone().requires_grad_()
    mlpg(m1, p1, lengths=lengths, mask=mask).sum().backward()  # dL/dc: an expanded scalar (stride 0)
    ones = torch.ones(4, 50, 2, dtype=torch.float64)
    _, gm, gp = values_and_gradients(mean, prec, DELTA_WINDOWS, ones, lengths=lengths, mask=mask)
    torch.testing.assert_close(m1.grad, gm, atol=0, rtol=0)
    torch.testing.assert_close(p1.grad, gp, atol=0, rtol=0)


def test_wide_batches_and_wide_windows_take_the_band_kernel(kernel_calls):
    mean, prec = random_problem(2, 30, 3, _mlpg_system._STREAM_BELOW_D)
    mlpg(mean, prec)
    five = [(0, 0, [1.0]), (2, 2, [-0.2, -0.1, 0.0, 0.1, 0.2])]
    mlpg(*random_problem(2, 30, 2, 2), five)
    assert kernel_calls["forward"] == 0
    mlpg(*random_problem(2, 30, 3, _mlpg_system._STREAM_BELOW_D - 1))
    assert kernel_calls["forward"] == 1


def test_likelihood_and_variance_use_the_streaming_factor(kernel_calls, monkeypatch):
    mean, prec = random_problem(3, 40, 3, 2, seed=7)
    lengths, mask = ragged(3, 40, seed=4)
    c = mlpg(mean, prec, lengths=lengths, mask=mask) + 0.05
    ll = trajectory_log_likelihood(c, mean, prec, lengths=lengths, mask=mask)
    var = mlpg_variance(prec, lengths=lengths, mask=mask)
    assert kernel_calls["forward"] == 3
    torch.testing.assert_close(ll, trajectory_log_likelihood(c, mean, prec, lengths=lengths, mask=mask, engine="cr"),
                               atol=1e-9, rtol=1e-12)
    torch.testing.assert_close(var, mlpg_variance(prec, lengths=lengths, mask=mask, engine="cr"),
                               atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("D", [2, 16])  # the streaming kernel and the band kernel
def test_exactly_singular_system_is_a_singular_system_error(D):
    # A zero pivot (not just a tiny one): frame 7 of dimension 0 has no static precision and no dynamic
    # rows at all (it used to end in a ZeroDivisionError inside the kernel).
    mean, prec = random_problem(2, 20, 3, D, seed=1)
    prec[1, 7, 0] = 0.0
    prec[1, :, D:] = 0.0
    with pytest.raises(SingularSystemError, match="batch element 1, dimension 0"):
        mlpg(mean, prec)


def test_bad_values_in_used_rows_raise_and_in_unused_rows_do_not():
    mean, prec = random_problem(2, 20, 3, 2)
    lengths = torch.tensor([20, 12])
    for what, row, value, message in (
        ("prec", (1, 5, 2), float("nan"), "precision: contains NaN"),
        ("prec", (1, 5, 2), -1.0, "precision: must be non-negative"),
        ("mean", (1, 5, 4), float("inf"), "mean: contains NaN"),
    ):
        m, p = mean.clone(), prec.clone()
        (p if what == "prec" else m)[row] = value
        with pytest.raises(ValueError, match=message):
            mlpg(m, p, lengths=lengths)
        unused = (1, 15) + row[2:]  # past the length of batch element 1
        m, p = mean.clone(), prec.clone()
        (p if what == "prec" else m)[unused] = value
        edge = (0, 0, 2)  # the Δ² row at the first frame: cut by the boundary rule
        (p if what == "prec" else m)[edge] = value
        torch.testing.assert_close(mlpg(m, p, lengths=lengths), mlpg(mean, prec, lengths=lengths))


def test_long_masked_sequences_match_the_tensor_path():
    mean, prec = random_problem(3, 3000, 3, 2, seed=11)
    mask = torch.ones(3, 3000, dtype=torch.bool)
    mask[1, 255:260] = False
    mask[2, 1000:1700] = False
    lengths = torch.tensor([3000, 2999, 2500])
    a = mlpg(mean, prec, lengths=lengths, mask=mask)
    b = mlpg(mean, prec, lengths=lengths, mask=mask, engine="cr")
    torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    assert bool((a[1, 255:260] == 0).all()) and bool((a[2, 2500:] == 0).all())


def general_path(mean, prec, windows, w):
    """Every system of a complete batch through the general per-system routines of the kernel
    (``_forward_system``, ``_gradients_system``), for comparison with the paired path ``mlpg`` takes."""
    import numpy as np

    B, T, KD = mean.shape
    K = len(windows)
    D = KD // K
    taps, cf, left, right = _mlpg_system._three_taps(as_windows(windows))
    mm, pp = mean.reshape(B, T, K, D), prec.reshape(B, T, K, D)
    mf, ms = _mlpg_system._flat(mm)
    pf, ps = _mlpg_system._flat(pp)
    no_mask = _mlpg_system._NO_MASK
    c = np.zeros((B, T, D))
    gm, gp = np.zeros((B, T, K, D)), np.zeros((B, T, K, D))
    for b in range(B):
        for d in range(D):
            l1, l2, ds = np.zeros(T), np.zeros(T), np.zeros(T)
            y = c[b, :, d]
            _mlpg_kernel._forward_system(mf, ms, pf, ps, T, cf, left, right, T, False, no_mask, b, d, l1, l2, ds, y)
            g = np.ascontiguousarray(w[b, :, d].numpy())
            _mlpg_kernel._gradients_system(mf, ms, pf, ps, T, taps, left, right, T, False, no_mask, b, d, l1, l2, ds,
                                           y.copy(), g, gm[b, :, :, d], gp[b, :, :, d], np.zeros(T))
    return (torch.from_numpy(c), torch.from_numpy(gm).flatten(-2), torch.from_numpy(gp).flatten(-2))


@pytest.mark.parametrize("name", list(THREE_TAP))
@pytest.mark.parametrize("B,T,D", [(1, 1, 1), (1, 2, 2), (3, 3, 1), (2, 40, 3), (5, 33, 2), (2, 17, 7)])
@pytest.mark.slow
def test_paired_systems_equal_the_general_path_bit_for_bit(name, B, T, D):
    # Complete systems go through the kernel two at a time (assembly, then factor and solve side by side);
    # the arithmetic is the same as the one-system path's, so the results are identical, not just close.
    windows = THREE_TAP[name]
    mean, prec = random_problem(B, T, len(windows), D, seed=B + T + D)
    w = torch.randn(B, T, D, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    got = values_and_gradients(mean, prec, windows, w)
    for a, b in zip(got, general_path(mean, prec, windows, w)):
        assert torch.equal(a, b)


@pytest.mark.parametrize("name", ["seed", "asymmetric", "static"])
@pytest.mark.slow
def test_paired_and_single_systems_mixed_match_dense_and_gradcheck(name, monkeypatch):
    # B D = 9 systems: pairs of complete ones, a pair with an incomplete one (one system at a time) and a
    # last system on its own; a global precision (stride 0) and a float64 gradcheck.
    windows = THREE_TAP[name]
    K = len(windows)
    mean, prec = random_problem(3, 9, K, 3, seed=3)
    lengths = torch.tensor([9, 6, 9])
    w = torch.randn(3, 9, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    ref = dense_per_sequence(mean, prec, windows, lengths)
    got = values_and_gradients(mean, prec, windows, w, lengths=lengths)
    torch.testing.assert_close(got[0], ref, atol=1e-11, rtol=1e-11)
    band_kernel(monkeypatch)
    for a, b in zip(got, values_and_gradients(mean, prec, windows, w, lengths=lengths)):
        torch.testing.assert_close(a, b, atol=1e-11, rtol=1e-11)
    monkeypatch.undo()
    m, p = mean.clone().requires_grad_(), prec.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda m_, p_: mlpg(m_, p_, windows, lengths=lengths), (m, p), eps=1e-6,
                                    atol=1e-7)
    assert torch.autograd.gradcheck(lambda m_, p_: mlpg(m_, p_, windows), (m, p), eps=1e-6, atol=1e-7)
    g = (torch.rand(K * 3, dtype=torch.float64) + 0.5).requires_grad_()
    assert torch.autograd.gradcheck(lambda m_, g_: mlpg(m_, g_, windows), (m, g), eps=1e-6, atol=1e-7)


def test_kernel_reports_flags_and_worst_pivot():
    mean, prec = random_problem(2, 12, 3, 2, seed=4)
    inp = _mlpg_system._Inputs(mean, prec, DELTA_WINDOWS, None, None)
    sys_ = _mlpg_system._System(inp)
    assert sys_._fac.worst == float(sys_._fac.relative_pivot.min())
    prec[1, 4, 1] = float("nan")
    with pytest.raises(ValueError, match="precision: contains NaN"):
        mlpg(mean, prec)
    inp = _mlpg_system._Inputs(mean, prec, DELTA_WINDOWS, None, None)
    sys_ = _mlpg_system._System(inp, check_finite=False)  # no raise: flags ignored, the NaN system flagged by its pivot
    assert not (sys_._fac.worst > 0)
    with pytest.raises(SingularSystemError):
        sys_.factor()


@pytest.mark.parametrize("D", [2, 3, 24])  # the paired and single streaming kernels, and the band sweep
@pytest.mark.parametrize("t", [5, 19])
def test_relative_pivot_records_a_nan_row_without_the_finite_check(D, t):
    """With ``check_finite=False`` (what ``mlpg_em`` runs) a NaN precision must still reach the relative pivot,
    also in the last frame, whose NaN diagonal no later row inherits."""
    from torchlip.functional._mlpg_system import _Inputs, _System
    from torchlip.windows import DELTA_WINDOWS

    m = torch.zeros(1, 20, 3 * D, dtype=torch.float64)
    p = torch.ones_like(m)
    p[0, t, 0] = float("nan")
    rel = _System(_Inputs(m, p, DELTA_WINDOWS, None, None), check_finite=False, keep_factor=False)._fac.relative_pivot
    assert torch.isnan(rel[0, 0]) and bool((rel[0, 1:] > 0).all())
