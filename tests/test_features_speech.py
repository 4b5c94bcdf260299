import math

import numpy as np
import pytest
import torch

from torchlip.features import SpeechFeatures, frame_count, frame_energy, mel_cepstrum, speech_features
from torchlip.windows import DELTA_WINDOWS, apply_windows


def _signal(sr, seconds=0.6, seed=0):
    """Harmonic signal with a smooth F0 glide plus a little noise, defined in continuous time."""
    t = torch.arange(int(sr * seconds), dtype=torch.float64) / sr
    f0 = 140 + 60 * t
    phase = 2 * math.pi * (140 * t + 30 * t**2)  # instantaneous frequency f0(t)
    x = sum((0.6 / k) * torch.sin(k * phase) for k in range(1, 25) if k * (140 + 60 * seconds) < 7400)
    g = torch.Generator().manual_seed(seed)
    freqs = 50 + 7400 * torch.rand(200, generator=g, dtype=torch.float64)
    phases = 2 * math.pi * torch.rand(200, generator=g, dtype=torch.float64)
    x = x + 0.003 * torch.sin(2 * math.pi * freqs[:, None] * t[None] + phases[:, None]).sum(0)
    return x.float()


def _htk_mel_oracle(x, sr, n_ceps=12, n_mels=26, hop=160, win=400, pre=0.97, lifter=22):
    """Independent numpy implementation of the documented maths."""
    x = np.asarray(x, dtype=np.float64)
    n_fft = 512
    xe = np.concatenate([x[:1] * (1 - pre), x[1:] - pre * x[:-1]])
    xp = np.pad(xe, n_fft // 2, mode="reflect")
    T = 1 + len(x) // hop
    w = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(win) / win)
    wpad = np.zeros(n_fft)
    off = (n_fft - win) // 2
    wpad[off : off + win] = w
    mel = lambda f: 2595 * np.log10(1 + f / 700)
    imel = lambda m: 700 * (10 ** (m / 2595) - 1)
    edges = imel(np.linspace(mel(0), mel(sr / 2), n_mels + 2))
    freqs = np.linspace(0, sr / 2, n_fft // 2 + 1)
    fb = np.zeros((n_fft // 2 + 1, n_mels))
    for m in range(n_mels):
        lo, c, hi = edges[m : m + 3]
        fb[:, m] = np.maximum(0, np.minimum((freqs - lo) / (c - lo), (hi - freqs) / (hi - c)))
    out = []
    n = np.arange(n_mels)
    dct = np.array([np.sqrt(2 / n_mels) * np.cos(np.pi / n_mels * (n + 0.5) * k) for k in range(1, n_ceps + 1)])
    for t in range(T):
        fr = xp[t * hop : t * hop + n_fft] * wpad
        P = np.abs(np.fft.rfft(fr)) ** 2
        c = dct @ np.log(P @ fb + 1e-10)
        c *= 1 + lifter / 2 * np.sin(np.pi * np.arange(1, n_ceps + 1) / lifter)
        out.append(c)
    return np.array(out)


def test_mel_cepstrum_matches_numpy_oracle():
    x = _signal(16000)
    got = mel_cepstrum(x, 16000, energy=False).double().numpy()
    ref = _htk_mel_oracle(x.numpy(), 16000)
    assert got.shape == ref.shape == (1 + len(x) // 160, 12)
    np.testing.assert_allclose(got, ref, atol=2e-3, rtol=1e-3)


def test_frame_energy_is_log_sum_of_squares():
    sr = 16000
    x = torch.full((1600,), 0.25)
    e = frame_energy(x, sr)
    assert e.shape == (11,)
    assert torch.allclose(e[2:-2], torch.full((7,), math.log(400 * 0.0625)), atol=1e-5)
    # the edge frames only see half of the frame (zero padding)
    assert e[0] < e[5]


@pytest.mark.parametrize("shift", [0.01, 0.005])
def test_shapes_and_deltas_use_the_shared_windows(shift):
    x = _signal(16000)
    f = speech_features(x, 16000, frame_shift=shift)
    T = frame_count(len(x), 16000, shift)
    assert f.shape == (T, 39)
    s = f[:, :13]
    assert torch.allclose(f, apply_windows(s, DELTA_WINDOWS))
    assert torch.allclose(f[1:-1, 13:26], 0.5 * (s[2:] - s[:-2]), atol=1e-5)
    assert torch.allclose(f[1:-1, 26:], s[2:] - 2 * s[1:-1] + s[:-2], atol=1e-4)


def test_batched_equals_single():
    x = torch.stack([_signal(16000), 0.5 * _signal(16000, seed=1).flip(0)])
    fb = speech_features(x[None], 16000)  # (1, 2, T, 39)
    for i in range(2):
        assert torch.allclose(fb[0, i], speech_features(x[i], 16000), atol=1e-4)


@pytest.mark.parametrize("rate", [16000, 22050, 44100, 48000])
@pytest.mark.slow
def test_any_input_rate_gives_the_model_rate_features(rate):
    # mel bands below the resampler's transition band (a 16 kHz file has nothing above it either)
    ref = SpeechFeatures(16000, f_max=7000)(_signal(16000, 1.0))
    got = SpeechFeatures(rate, f_max=7000)(_signal(rate, 1.0))
    assert got.shape[-1] == 39 and abs(got.shape[0] - ref.shape[0]) <= 1
    T = min(got.shape[0], ref.shape[0])
    # static cepstra of the same continuous signal agree after resampling (interior frames)
    assert (got[2 : T - 2, :12] - ref[2 : T - 2, :12]).abs().max() < 0.02
    assert (got[2 : T - 2, 12] - ref[2 : T - 2, 12]).abs().max() < 0.01


def test_module_names_and_silence_is_finite():
    m = SpeechFeatures(16000)
    names = m.feature_names()
    assert len(names) == 39 and names[12] == "logE" and names[13] == "d_c1" and names[-1] == "dd_logE"
    f = m(torch.zeros(1600))
    assert torch.isfinite(f).all()
