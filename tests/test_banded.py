"""BandedSPD: both engines against dense linear algebra (solve, log det, band of the inverse, singularity)."""

import pytest
import torch

from torchlip.functional.banded import BandedSPD, SingularSystemError


def random_banded(B, T, p, L, seed=0):
    """Random SPD banded matrices ``(B, L, T, T)`` and their band storage ``(B, p+1, T, L)``."""
    g = torch.Generator().manual_seed(seed)
    i, j = torch.meshgrid(torch.arange(T), torch.arange(T), indexing="ij")
    M = torch.randn(B, L, T, T, generator=g, dtype=torch.float64)
    A = (M @ M.mT) * ((i - j).abs() <= p)
    A = A + (A.abs().sum(-1).amax(-1)[..., None, None] + 1) * torch.eye(T, dtype=torch.float64)
    return A, to_band(A, p)


def to_band(A, p):
    """Upper band by diagonals of ``(B, L, T, T)`` matrices: ``(B, p+1, T, L)``, zero past the end."""
    T = A.shape[-1]
    diags = []
    for o in range(p + 1):
        d = torch.diagonal(A, o, dim1=-2, dim2=-1)
        diags.append(torch.nn.functional.pad(d, (0, T - d.shape[-1])))
    return torch.stack(diags, dim=1).transpose(2, 3).contiguous()


@pytest.mark.parametrize("engine", ["sweep", "cr"])
@pytest.mark.parametrize("T,p", [(1, 2), (2, 2), (3, 2), (7, 2), (10, 1), (13, 3), (33, 4), (64, 2), (5, 0), (100, 6)])
@pytest.mark.slow
def test_solve_logdet_and_inverse_band_match_dense(T, p, engine):
    A, band = random_banded(2, T, p, 3, seed=T * 10 + p)
    fac = BandedSPD(band, engine=engine)
    fac.check()
    rhs = torch.randn(2, T, 3, dtype=torch.float64)
    x = fac.solve(rhs)
    ref = torch.linalg.solve(A, rhs.transpose(1, 2)[..., None])[..., 0].transpose(1, 2)
    torch.testing.assert_close(x, ref, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(fac.logdet(), torch.linalg.slogdet(A)[1], atol=1e-10, rtol=1e-12)
    S = torch.linalg.inv(A)
    torch.testing.assert_close(fac.inverse_band(), to_band(S, p), atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("engine", ["sweep", "cr"])
def test_singular_systems_are_reported_by_position(engine):
    T = 30
    # Second differences only: the constant and linear trends are in the null space.
    W = torch.zeros(T - 2, T, dtype=torch.float64)
    for t in range(T - 2):
        W[t, t : t + 3] = torch.tensor([1.0, -2.0, 1.0])
    A = W.T @ W
    band = to_band(A[None, None], 2)[0, :, :, 0]  # (3, T)
    good = band.clone()
    good[0] += 1.0
    bands = torch.stack([torch.stack([good, good], -1), torch.stack([good, band], -1)])  # (2, 3, T, 2)
    fac = BandedSPD(bands, engine=engine)
    with pytest.raises(SingularSystemError, match="batch element 1, lane 1") as err:
        fac.check()
    assert err.value.systems.tolist() == [[1, 1]]


def test_bad_arguments():
    with pytest.raises(ValueError, match="band"):
        BandedSPD(torch.ones(3, 4))
    with pytest.raises(ValueError, match="engine"):
        BandedSPD(torch.ones(1, 1, 4, 1), engine="magic")


@pytest.mark.parametrize("lanes", [1, 6])  # the few-lane and the lane-vector branches of the factor
def test_relative_pivot_keeps_a_nan_once_seen(lanes):
    """A NaN pivot must stay in the running minimum even when finite rows follow it: a diagonal system (no
    coupling, so the NaN does not spread to later rows) with a NaN at t = 2 of lane 0."""
    from torchlip.functional.banded import BandedSPD

    band = torch.ones(1, 1, 6, lanes, dtype=torch.float64)
    band[0, 0, 2, 0] = float("nan")
    rel = BandedSPD(band, engine="sweep").relative_pivot
    assert torch.isnan(rel[0, 0])
    assert bool((rel[0, 1:] == 1.0).all())
    band2 = torch.ones(1, 2, 6, lanes, dtype=torch.float64) * torch.tensor([2.0, 0.0], dtype=torch.float64).view(1, 2, 1, 1)
    band2[0, 0, 5, 0] = float("nan")  # the last row of a tridiagonal system
    assert torch.isnan(BandedSPD(band2, engine="sweep").relative_pivot[0, 0])
