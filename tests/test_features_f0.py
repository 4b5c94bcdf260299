import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torchaudio

from torchlip.features import (
    PitchTracker,
    f0_msd_streams,
    gross_pitch_error,
    load_audio,
    track_pitch,
    voicing_decision_error,
)
from torchlip.windows import DELTA_WINDOWS, apply_windows

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def shared_data():
    if not DATA.is_dir():
        pytest.skip(f"real corpora not found at {DATA}")
    return DATA


def _pulses(f0_of_t, sr, seconds, seed=0, n_harm=30):
    """Harmonic (glottal-like, 1/k spectrum) signal with instantaneous F0 ``f0_of_t(t)``."""
    t = torch.arange(int(sr * seconds), dtype=torch.float64) / sr
    f = f0_of_t(t)
    phase = 2 * math.pi * torch.cumsum(f, 0) / sr
    x = torch.zeros_like(t)
    for k in range(1, n_harm + 1):
        x += torch.where(k * f < sr / 2 - 200, torch.sin(k * phase) / k, torch.zeros_like(t))
    return x.float() * 0.3, f


def test_sine_440_has_no_octave_error():
    sr = 16000
    t = torch.arange(sr) / sr
    x = 0.5 * torch.sin(2 * math.pi * 440 * t)
    p = track_pitch(x, sr)
    core = slice(5, -5)
    assert p.voiced[core].all()
    assert ((p.f0[core] - 440).abs() / 440).max() < 0.01


@pytest.mark.parametrize("f0", [80.0, 150.0, 250.0, 400.0])
@pytest.mark.slow
def test_constant_harmonic_f0(f0):
    x, _ = _pulses(lambda t: torch.full_like(t, f0), 16000, 0.5)
    p = track_pitch(x, 16000)
    assert p.voiced[5:-5].all()
    assert ((p.f0[5:-5] - f0).abs() / f0).max() < 0.01


def test_glide_with_silence_and_noise_against_truth():
    sr = 16000
    v, f = _pulses(lambda t: 110 + 150 * t, sr, 1.0)
    g = torch.Generator().manual_seed(0)
    noise = 0.05 * torch.randn(int(0.4 * sr), generator=g)
    x = torch.cat([torch.zeros(int(0.3 * sr)), v, noise, torch.zeros(int(0.2 * sr))])
    p = track_pitch(x, sr)
    T = p.f0.shape[0]
    times = torch.arange(T) * 0.01
    ref_voiced = (times >= 0.3) & (times < 1.3)
    idx = ((times - 0.3) * sr).long().clamp(0, len(f) - 1)
    ref_f0 = torch.where(ref_voiced, f[idx].float(), torch.zeros(T))
    # allow the 3 frames at each voicing boundary to go either way
    edge = torch.zeros(T, dtype=torch.bool)
    for b in (0.3, 1.3):
        edge |= (times - b).abs() < 0.035
    keep = ~edge
    assert voicing_decision_error(p.voiced[keep], ref_voiced[keep]) < 0.02
    assert gross_pitch_error(p.f0[keep], p.voiced[keep], ref_f0[keep], ref_voiced[keep]) < 0.01
    both = p.voiced & ref_voiced & keep
    assert ((p.f0[both] - ref_f0[both]).abs() / ref_f0[both]).median() < 0.01


@pytest.mark.parametrize("rate", [16000, 22050, 44100, 48000])
def test_any_input_rate(rate):
    x, _ = _pulses(lambda t: torch.full_like(t, 200.0), rate, 0.4)
    p = PitchTracker(rate)(x)
    assert p.f0.shape == (1 + int(0.4 * 16000) // 160,)
    assert ((p.f0[5:-5] - 200).abs() / 200).max() < 0.01


def test_batched_equals_single_and_no_nan():
    a, _ = _pulses(lambda t: torch.full_like(t, 130.0), 16000, 0.3)
    b, _ = _pulses(lambda t: 300 - 200 * t, 16000, 0.3)
    x = torch.stack([a, b, torch.zeros_like(a)])
    p = track_pitch(x, 16000)
    for i in range(3):
        q = track_pitch(x[i], 16000)
        assert torch.equal(p.voiced[i], q.voiced)
        assert torch.allclose(p.f0[i], q.f0)
    assert not p.voiced[2].any() and (p.f0[2] == 0).all()
    assert torch.isfinite(p.f0).all() and torch.isfinite(p.aperiodicity).all()


def test_white_noise_is_unvoiced():
    x = 0.3 * torch.randn(16000, generator=torch.Generator().manual_seed(1))
    assert track_pitch(x, 16000).voiced.float().mean() < 0.05


def test_msd_streams_follow_the_window_support():
    T = 12
    f0 = torch.linspace(100, 200, T)
    voiced = torch.tensor([0, 1, 1, 1, 1, 0, 1, 1, 0, 1, 1, 1], dtype=torch.bool)
    s = f0_msd_streams(f0, voiced)
    assert s.values.shape == (T, 3) and s.voiced.shape == (T, 3)
    assert torch.equal(s.voiced[:, 0], voiced)
    v = voiced
    vp = torch.cat([v[:1], v, v[-1:]])
    both = vp[:-2] & vp[1:-1] & vp[2:]
    # delta (-0.5, 0, 0.5) touches t-1 and t+1 only; delta-delta touches t-1, t, t+1
    assert torch.equal(s.voiced[:, 1], vp[:-2] & vp[2:])
    assert torch.equal(s.voiced[:, 2], both)
    lf0 = torch.log(f0)
    ref = apply_windows(lf0[:, None], DELTA_WINDOWS)
    m = s.voiced
    assert torch.allclose(s.values[m], ref[m])
    assert (s.values[~m] == 0).all()
    assert torch.isfinite(f0_msd_streams(torch.zeros(T), torch.zeros(T, dtype=torch.bool)).values).all()


def test_errors_on_bad_configuration():
    with pytest.raises(ValueError, match="f_min"):
        track_pitch(torch.randn(1000), 16000, f_min=500, f_max=400)
    with pytest.raises(ValueError, match="empty"):
        track_pitch(torch.zeros(0), 16000)


def _praat_reference(wav, sr, n_frames, parselmouth):
    # Praat gets the same hum-free input as the tracker: some recordings (Haskins) carry 60 Hz mains hum,
    # which Praat's autocorrelation method with a 60 Hz floor reports as voicing
    wav = wav.double()
    for _ in range(2):
        wav = torchaudio.functional.highpass_biquad(wav, sr, 70.0)
    snd = parselmouth.Sound(wav.numpy(), sampling_frequency=sr)
    pitch = snd.to_pitch_ac(time_step=0.01, pitch_floor=60.0, pitch_ceiling=600.0)
    xs = np.asarray(pitch.xs())
    f = pitch.selected_array["frequency"]
    t = np.arange(n_frames) * 0.01
    idx = np.clip(np.round((t - xs[0]) / 0.01).astype(int), 0, len(xs) - 1)
    f = np.where(np.abs(xs[idx] - t) < 0.006, f[idx], 0.0)
    return torch.from_numpy(f), torch.from_numpy(f > 0)


@pytest.mark.parametrize(
    "files",
    [
        ["stem-e2va/wavfiles/CXYFNE01.wav", "stem-e2va/wavfiles/CXYFIA06.wav", "stem-e2va/wavfiles/CXYFIJ09.wav",
         "stem-e2va/wavfiles/CXYFMS13.wav"],
        ["mocha-timit/fsew0_001.wav"],
        ["xrmb/jw11_tp005.wav"],
        ["haskins-ieee/F01_B01_S01_R01_N.mat", "haskins-ieee/M01_B01_S01_R01_N.mat"],
    ],
    ids=["stem", "mocha", "xrmb", "haskins"],
)
@pytest.mark.slow
def test_against_praat_on_real_speech(shared_data, files):
    parselmouth = pytest.importorskip("parselmouth", reason="praat-parselmouth (dev dependency) not installed")
    gpe, vde, n, nb = 0.0, 0.0, 0, 0
    for f in files:
        path = shared_data / f
        if not path.exists():
            pytest.skip(f"{path} not found")
        if path.suffix == ".mat":
            from torchlip.corpus import open_corpus
            from torchlip.features import resample

            pytest.importorskip("scipy.io")
            a = open_corpus(path.parent, "haskins")[path.stem].load_audio()
            w = resample(a.waveform[0], a.sample_rate, 16000)
        else:
            w = load_audio(path, 16000).waveform[0]
        p = track_pitch(w, 16000)
        rf, rv = _praat_reference(w, 16000, p.f0.shape[0], parselmouth)
        both = int((p.voiced & rv).sum())
        gpe += gross_pitch_error(p.f0.double(), p.voiced, rf, rv) * both
        vde += voicing_decision_error(p.voiced, rv) * p.f0.shape[0]
        n += p.f0.shape[0]
        nb += both
        assert both > 20
    # pooled over frames (VDE) and over frames voiced in both tracks (GPE); targets: GPE <= 5 %, VDE <= 10 %
    assert vde / n <= 0.10
    assert gpe / nb <= 0.05


@pytest.mark.parametrize("scale", [0.3, 3.0])  # 3.0: the sections' outputs clip at +-1, as lfilter clamps them
def test_compiled_highpass_equals_torchaudio_biquads(scale):
    from torchlip.features.f0 import highpass_filter

    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 20000, generator=g, dtype=torch.float64) * scale
    x[1] += 0.2  # DC, which the filter removes
    ref = x
    for _ in range(2):
        ref = torchaudio.functional.highpass_biquad(ref, 16000, 70.0)
    y = highpass_filter(x, 16000, 70.0, order=4)
    assert y.dtype == x.dtype and y.shape == x.shape
    assert torch.allclose(y, ref, rtol=0, atol=1e-10)
    assert float(y[1, 10000:].mean().abs()) < 1e-2
    one = highpass_filter(x, 16000, 70.0, order=2)  # one section
    assert torch.allclose(one, torchaudio.functional.highpass_biquad(x, 16000, 70.0), rtol=0, atol=1e-10)
