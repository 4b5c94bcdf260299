"""Missing frames in a Gaussian stream (all-NaN rows) are marginalised: log b = 0, no statistics."""

import math

import pytest
import torch

from torchlip.functional import forward_backward
from torchlip.hmm import GaussianMixturePool, HMMSet, MultiStreamHMM, accumulate


def _model(seed=0):
    g = torch.Generator().manual_seed(seed)
    hs = HMMSet([2, 3], max_skip=1, dtype=torch.float64)
    a = GaussianMixturePool(hs.num_states, 2, 3, dtype=torch.float64)
    b = GaussianMixturePool(hs.num_states, 1, 2, dtype=torch.float64)
    with torch.no_grad():
        for p in (a, b):
            p.means.copy_(torch.randn(p.means.shape, generator=g, dtype=torch.float64))
            p.log_variances.copy_(0.3 * torch.randn(p.means.shape, generator=g, dtype=torch.float64))
    return MultiStreamHMM(hs, {"a": a, "b": b})


def test_missing_frames_are_marginalised_and_add_no_statistics():
    model = _model()
    g = torch.Generator().manual_seed(1)
    T = 12
    xa = torch.randn(1, T, 3, generator=g, dtype=torch.float64)
    xb = torch.randn(1, T, 2, generator=g, dtype=torch.float64)
    miss = torch.zeros(1, T, dtype=torch.bool)
    miss[0, 4:8] = True
    xb_nan = xb.masked_fill(miss[..., None], float("nan"))
    units = torch.tensor([[0, 1]])
    got = model({"a": xa, "b": xb_nan}, units)
    # oracle: emissions by hand, stream b contributing nothing on the missing frames
    comp = model.composite(units)
    la = model.streams["a"](xa)[..., model.state_to_pool("a")[comp.states[0]]]
    lb = model.streams["b"](xb)[..., model.state_to_pool("b")[comp.states[0]]]
    em = la + torch.where(miss[..., None], torch.zeros(()), lb)
    fb = forward_backward(em, comp.log_transitions, comp.log_initial, log_final=comp.log_final, banded=True)
    assert torch.allclose(got, fb.log_likelihood, atol=1e-10)
    assert not torch.allclose(got, model({"a": xa, "b": xb}, units))
    st = accumulate(model, {"a": xa, "b": xb_nan}, units)
    gamma = fb.state_posteriors[0]  # (T, S)
    keep = (~miss[0]).double()
    occ_b = (gamma * keep[:, None]).sum(0)
    first_b = (gamma * keep[:, None]).t() @ xb[0]
    assert torch.allclose(st.streams["b"].occupancy[:, 0], occ_b, atol=1e-9)
    assert torch.allclose(st.streams["b"].first[:, 0], first_b, atol=1e-9)
    # stream a sees every frame
    assert math.isclose(float(st.streams["a"].occupancy.sum()), T, rel_tol=1e-9)
    assert math.isclose(float(st.streams["b"].occupancy.sum()), T - 4, rel_tol=1e-9)
    assert torch.isfinite(st.streams["b"].second).all()


def test_partially_missing_frame_is_an_error():
    model = _model()
    xa = torch.randn(1, 6, 3, dtype=torch.float64)
    xb = torch.randn(1, 6, 2, dtype=torch.float64)
    xb[0, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="partially NaN"):
        model({"a": xa, "b": xb}, torch.tensor([[0, 1]]))
    xb[0, 2, 0] = float("inf")
    with pytest.raises(ValueError, match="inf"):
        model({"a": xa, "b": xb}, torch.tensor([[0, 1]]))
