import torch

from torchlip.features import MeanVarianceNorm, masked_moments, mean_variance_normalize


def test_per_utterance_uses_only_valid_frames():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 50, 3, generator=g, dtype=torch.float64) * 4 + 7
    mask = torch.ones(2, 50, dtype=torch.bool)
    mask[:, 40:] = False
    x[:, 40:] = 1e6  # junk in masked frames must not move the statistics
    y = mean_variance_normalize(x, mask)
    yv = y[:, :40]
    assert torch.allclose(yv.mean(1), torch.zeros(2, 3, dtype=torch.float64), atol=1e-10)
    assert torch.allclose(yv.std(1, unbiased=False), torch.ones(2, 3, dtype=torch.float64), atol=1e-10)


def test_constant_dimension_gives_zero_not_nan():
    x = torch.ones(10, 2)
    y = mean_variance_normalize(x)
    assert torch.isfinite(y).all() and (y == 0).all()


def test_speaker_statistics_stream_and_invert():
    g = torch.Generator().manual_seed(1)
    parts = [torch.randn(n, 4, generator=g) * 3 - 1 for n in (30, 50, 20)]
    norm = MeanVarianceNorm(4)
    for p in parts:
        norm.fit(p)
    allx = torch.cat(parts)
    n, mean, var = masked_moments(allx.double())
    assert torch.allclose(norm.mean.double(), mean[0], atol=1e-5)
    assert torch.allclose(norm.std.double(), var[0].sqrt(), atol=1e-5)
    y = norm(allx)
    assert torch.allclose(y.mean(0), torch.zeros(4), atol=1e-5)
    assert torch.allclose(norm.inverse(y), allx, atol=1e-5)
    sd = MeanVarianceNorm(4)
    sd.load_state_dict(norm.state_dict())
    assert torch.allclose(sd(allx), y)
