"""The compiled GV iterations (torchlip.functional._gv_kernel) against mlpg_gv's tensor recursion."""

import pytest
import torch

from torchlip.functional import mlpg, mlpg_gv
from torchlip.windows import DELTA_WINDOWS, Window

WIDE = (Window(0, 0, (1.0,)), Window(2, 2, (0.1, -0.4, 0.0, 0.4, -0.1)))  # reaches two frames to each side


def problem(B, T, D, K, seed):
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(B, T, K, D, generator=g, dtype=torch.float64) * torch.linspace(3, 0.3, K)[:, None]
    prec = torch.rand(B, T, K, D, generator=g, dtype=torch.float64) * 2 + 0.1
    return mean.reshape(B, T, K * D), prec.reshape(B, T, K * D)


@pytest.mark.parametrize("windows,D", [(DELTA_WINDOWS, 2), (DELTA_WINDOWS, 5), (WIDE, 3)])
@pytest.mark.parametrize("ragged", [False, True])
@pytest.mark.slow
def test_compiled_equals_tensor_recursion(windows, D, ragged):
    B, T = 3, 120
    mean, prec = problem(B, T, D, len(windows), seed=D + 7 * ragged)
    kw = {}
    if ragged:
        kw["lengths"] = torch.tensor([120, 77, 5])
        mask = torch.ones(B, T, D, dtype=torch.bool)
        mask[0, 40:52] = False  # a gap (MSD-style missing frames)
        kw["mask"] = mask
    g = torch.Generator().manual_seed(100 + D)
    gm = torch.rand(D, generator=g, dtype=torch.float64) * 4 + 0.5
    gp = 1.0 / (torch.rand(D, generator=g, dtype=torch.float64) + 0.1)
    for weight, iters in ((1.0, 20), (0.3, 5), (5.0, 40)):
        ref = mlpg_gv(mean, prec, gm, gp, windows, gv_weight=weight, iterations=iters, compiled=False, **kw)
        out = mlpg_gv(mean, prec, gm, gp, windows, gv_weight=weight, iterations=iters, compiled=True, **kw)
        assert out.dtype == ref.dtype and out.shape == ref.shape
        # the two sum in different orders; 40 accepted/rejected steps amplify that to ~1e-9 at worst
        torch.testing.assert_close(out, ref, rtol=1e-7, atol=1e-7)
        assert not torch.equal(out, mlpg(mean, prec, windows, **kw))  # the iterations did something


def test_float32_and_default_path():
    mean, prec = problem(2, 80, 2, 3, seed=3)
    gm, gp = torch.tensor([2.0, 1.0], dtype=torch.float64), torch.tensor([10.0, 10.0], dtype=torch.float64)
    ref = mlpg_gv(mean.float(), prec.float(), gm, gp, compiled=False)
    out = mlpg_gv(mean.float(), prec.float(), gm, gp)  # CPU: compiled
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
