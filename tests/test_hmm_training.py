"""EM (HERest), HInit, HCompV flat start, HHEd MU splitting and the M-step numerics."""

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchlip.hmm import (
    GaussianMixturePool,
    HMMSet,
    MSDPool,
    MultiStreamHMM,
    accumulate,
    flat_start,
    global_statistics,
    herest,
    hinit,
    hrest,
    split_mixtures,
    uniform_segmentation,
    update,
)

D64 = torch.float64


def make_data(seed, B=4, T=24, D=2, num_units=3, L=3, f0=False):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(T // 2, T + 1, (B,), generator=g)
    lengths[0] = T
    x = torch.randn(B, T, D, generator=g, dtype=D64) + torch.linspace(-2, 2, T, dtype=D64)[None, :, None]
    units = torch.randint(0, num_units, (B, L), generator=g)
    feats = {"speech": x}
    if f0:
        v = torch.rand(B, T, generator=g) < 0.6
        f = torch.randn(B, T, 1, generator=g, dtype=D64) * 0.5 + 5.0
        feats["f0"] = torch.where(v[..., None], f, torch.full_like(f, float("nan")))
    return {"features": feats, "units": units, "lengths": lengths}


def make_model(num_units=3, E=2, M=1, D=2, f0=False, max_skip=1):
    hs = HMMSet([E] * num_units, max_skip=max_skip, dtype=D64)
    streams = {"speech": GaussianMixturePool(hs.num_states, M, D, dtype=D64)}
    if f0:
        streams["f0"] = MSDPool(hs.num_states, M, 1, dtype=D64)
    return MultiStreamHMM(hs, streams)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), M=st.integers(1, 3), f0=st.booleans())
@pytest.mark.slow
def test_em_log_likelihood_non_decreasing(seed, M, f0):
    batches = [make_data(seed, f0=f0), make_data(seed + 1, f0=f0)]
    model = make_model(M=1, f0=f0)
    flat_start(model, batches)
    herest(model, batches, 1)
    for pool in model.streams.values():
        split_mixtures(pool, M)
    history = herest(model, batches, 6)
    assert all(math.isfinite(h) for h in history)
    for a, b in zip(history, history[1:]):
        assert b >= a - 1e-7 * abs(a), history
    for p in model.parameters():
        assert not torch.isnan(p).any()


def test_herest_history_is_log_likelihood_before_update():
    batches = [make_data(1)]
    model = make_model()
    flat_start(model, batches)
    b = batches[0]
    before = float(model(b["features"], b["units"], b["lengths"]).detach().sum()) / float(b["lengths"].sum())
    h = herest(model, batches, 1)
    assert h[0] == pytest.approx(before, rel=1e-12)


def test_m_step_single_state_is_sample_mean_and_variance():
    hs = HMMSet([1], dtype=D64)
    model = MultiStreamHMM(hs, {"speech": GaussianMixturePool(1, 1, 3, dtype=D64)})
    x = torch.randn(2, 50, 3, dtype=D64) * torch.tensor([1.0, 2.0, 0.01], dtype=D64) + 3.0
    lengths = torch.tensor([50, 31])
    batch = {"features": {"speech": x}, "units": torch.zeros(2, 1, dtype=torch.long), "lengths": lengths}
    model.streams["speech"].set_variance_floor(torch.ones(3, dtype=D64), 0.01)
    herest(model, [batch], 1)
    frames = torch.cat([x[0], x[1, :31]])
    pool = model.streams["speech"]
    torch.testing.assert_close(pool.means[0, 0].detach(), frames.mean(0))
    var = frames.var(0, unbiased=False)
    torch.testing.assert_close(pool.log_variances[0, 0].detach().exp(), torch.clamp(var, min=0.01))
    assert float(pool.log_variances.detach()[0, 0, 2].exp()) == pytest.approx(0.01)  # floored
    # self-loop probability = (frames - 1) / frames per sequence, pooled: exit count 2 of 81 occupancy
    p = hs.log_transitions.detach().exp()[0]
    torch.testing.assert_close(p, torch.tensor([79 / 81, 2 / 81], dtype=D64))


def test_min_occupancy_keeps_unvisited_states():
    model = make_model(num_units=4)
    batches = [make_data(2, num_units=3)]  # unit 3 never occurs
    flat_start(model, batches)
    pool = model.streams["speech"]
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    herest(model, batches, 1)
    unused = model.hmm_set.state_unit == 3
    assert torch.equal(pool.means[unused], before["streams.speech.means"][unused])
    assert torch.equal(model.hmm_set.log_transitions[unused], before["hmm_set.log_transitions"][unused])
    assert not torch.equal(pool.means[~unused], before["streams.speech.means"][~unused])


def test_split_mixtures_mu():
    pool = GaussianMixturePool(2, 1, 2, dtype=D64)
    with torch.no_grad():
        pool.means.copy_(torch.tensor([[[0.0, 1.0]], [[2.0, 3.0]]], dtype=D64))
        pool.log_variances.copy_(torch.log(torch.tensor([[[4.0, 1.0]], [[1.0, 9.0]]], dtype=D64)))
    split_mixtures(pool, 3)
    w = pool.log_weights.detach().exp()
    torch.testing.assert_close(w, torch.tensor([[0.25, 0.5, 0.25]] * 2, dtype=D64))
    # first split: mu +- 0.2 sigma (slots 0, 1); the tie goes to slot 0, split again into slots 0 and 2
    m = pool.means[0].detach()
    s = torch.tensor([2.0, 1.0], dtype=D64)
    mu = torch.tensor([0.0, 1.0], dtype=D64)
    torch.testing.assert_close(m[0], mu + 0.2 * s + 0.2 * s)
    torch.testing.assert_close(m[1], mu - 0.2 * s)
    torch.testing.assert_close(m[2], mu + 0.2 * s - 0.2 * s)
    assert torch.equal(pool.log_variances[:, 1:], pool.log_variances[:, :1].expand(-1, 2, -1))
    split_mixtures(pool, 3)  # already there: no change
    assert pool.num_mixtures == 3 and torch.isfinite(pool.log_weights).all()
    with pytest.raises(ValueError, match="num_mixtures"):
        split_mixtures(pool, 0)


def test_flat_start_and_floor():
    batches = [make_data(3, f0=True)]
    model = make_model(f0=True)
    flat_start(model, batches, floor_fraction=0.1)
    mean, var = global_statistics(batches, "speech")
    pool = model.streams["speech"]
    torch.testing.assert_close(pool.means.detach(), mean.expand_as(pool.means))
    torch.testing.assert_close(pool.variance_floor, 0.1 * var)
    f0 = model.streams["f0"]
    fm, _ = global_statistics(batches, "f0")
    assert 4.0 < float(fm) < 6.0
    x = batches[0]["features"]["f0"]
    L = batches[0]["lengths"]
    inside = torch.arange(x.shape[1])[None, :] < L[:, None]
    frac = float((inside & ~torch.isnan(x[..., 0])).sum() / inside.sum())
    torch.testing.assert_close(f0.log_space_weights.detach().exp()[:, 0], torch.full((6,), frac, dtype=D64))


def test_uniform_segmentation_and_hinit():
    pos = uniform_segmentation(torch.tensor([3, 2]), torch.tensor([6, 5]), 6)
    assert pos.tolist() == [[0, 0, 1, 1, 2, 2], [0, 0, 0, 1, 1, -1]]
    with pytest.raises(ValueError, match="shorter"):
        uniform_segmentation(torch.tensor([3]), torch.tensor([2]), 4)
    # two units with well separated means: HInit recovers them from labelled segments
    g = torch.Generator().manual_seed(0)
    true = torch.tensor([[-4.0], [0.0], [4.0], [8.0]], dtype=D64)
    segs = []
    for u in (0, 1):
        x = torch.cat([true[2 * u].expand(10, 1), true[2 * u + 1].expand(14, 1)])[None].repeat(6, 1, 1)
        x = x + 0.3 * torch.randn(x.shape, generator=g, dtype=D64)
        segs.append({"features": {"speech": x}, "units": torch.full((6, 1), u)})
    hs = HMMSet([2, 2], dtype=D64)
    model = MultiStreamHMM(hs, {"speech": GaussianMixturePool(4, 1, 1, dtype=D64)})
    flat_start(model, segs)
    history = hinit(model, segs, iterations=3)
    assert all(b >= a - 1e-9 for a, b in zip(history, history[1:]))
    torch.testing.assert_close(model.streams["speech"].means[:, 0].detach(), true, atol=0.2, rtol=0)
    h2 = hrest(model, segs, iterations=3)
    assert h2[0] >= history[-1] - 1e-9  # Baum-Welch likelihood >= best-path likelihood
    assert all(b >= a - 1e-9 for a, b in zip(h2, h2[1:]))
    torch.testing.assert_close(model.streams["speech"].means[:, 0].detach(), true, atol=0.2, rtol=0)


def test_update_bad_options():
    model = make_model()
    batches = [make_data(0)]
    s = accumulate(model, batches[0]["features"], batches[0]["units"], batches[0]["lengths"])
    with pytest.raises(ValueError, match="update"):
        update(model, s, update="x")
    with pytest.raises(ValueError, match="min_occupancy"):
        update(model, s, min_occupancy=-1)
    with pytest.raises(ValueError, match="no data"):
        herest(model, [], 1)


def test_all_reduce_needs_an_initialised_group():
    model = make_model()
    batches = [make_data(0)]
    with pytest.raises(ValueError, match="not initialised"):
        herest(model, batches, 1, distributed=True)
