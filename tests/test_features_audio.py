import math

import numpy as np
import pytest
import soundfile as sf
import torch

from torchlip.features import AudioError, Resample, check_audio, load_audio, resample, save_audio


def _tone(sr, seconds=0.5, f=220.0, amp=0.5, channels=1):
    t = np.arange(int(sr * seconds)) / sr
    x = amp * np.sin(2 * np.pi * f * t)
    return np.stack([x * (1.0 - 0.5 * c) for c in range(channels)], 1).astype(np.float32)


@pytest.mark.parametrize("sr", [16000, 22050, 44100, 48000])
def test_round_trip_and_resample_on_load(tmp_path, sr):
    x = _tone(sr)
    p = tmp_path / "a.wav"
    sf.write(p, x, sr, subtype="FLOAT")
    a = load_audio(p)
    assert a.sample_rate == sr and a.waveform.shape == (1, len(x))
    assert torch.allclose(a.waveform[0], torch.from_numpy(x[:, 0]))
    b = load_audio(p, 16000)
    assert b.sample_rate == 16000
    assert abs(b.waveform.shape[-1] - len(x) * 16000 / sr) <= 1
    # a 220 Hz tone survives resampling: compare with the analytic tone at 16 kHz (interior)
    t = torch.arange(b.waveform.shape[-1]) / 16000
    ref = 0.5 * torch.sin(2 * math.pi * 220 * t)
    assert (b.waveform[0, 200:-200] - ref[200:-200]).abs().max() < 1e-2


def test_save_audio_atomic_and_pcm16(tmp_path):
    x = torch.from_numpy(_tone(16000)[:, 0])
    p = tmp_path / "b.wav"
    save_audio(p, x, 16000)
    assert [f.name for f in tmp_path.iterdir()] == ["b.wav"]
    y = load_audio(p).waveform[0]
    assert (y - x).abs().max() < 2 / 32768


def test_stereo_to_mono(tmp_path):
    x = _tone(16000, channels=2)
    p = tmp_path / "s.wav"
    sf.write(p, x, 16000, subtype="FLOAT")
    assert load_audio(p, mono=False).waveform.shape[0] == 2
    m = load_audio(p).waveform
    assert m.shape[0] == 1 and torch.allclose(m[0], torch.from_numpy(x.mean(1)))


def test_errors_name_file_and_problem(tmp_path):
    with pytest.raises(AudioError, match="no such audio file"):
        load_audio(tmp_path / "missing.wav")
    bad = tmp_path / "bad.wav"
    bad.write_bytes(b"RIFF not really a wave file" * 10)
    with pytest.raises(AudioError, match=r"bad\.wav: unreadable"):
        load_audio(bad)
    empty = tmp_path / "empty.wav"
    sf.write(empty, np.zeros((0, 1), np.float32), 16000)
    with pytest.raises(AudioError, match=r"empty\.wav: empty"):
        load_audio(empty)
    silent = tmp_path / "silent.wav"
    sf.write(silent, np.zeros((8000, 1), np.float32), 16000)
    with pytest.raises(AudioError, match=r"silent\.wav: silent"):
        load_audio(silent)
    clipped = tmp_path / "clip.wav"
    sf.write(clipped, np.clip(4 * _tone(16000), -1, 1), 16000, subtype="PCM_16")
    with pytest.raises(AudioError, match=r"clip\.wav: clipped beyond repair"):
        load_audio(clipped)
    with pytest.raises(AudioError, match="NaN"):
        check_audio(torch.tensor([0.1, float("nan")]), 16000)


def test_mildly_clipped_is_accepted():
    x = torch.from_numpy(_tone(16000, amp=0.5)[:, 0]).clone()
    x[100:103] = 1.0  # one short run of full-scale samples
    check_audio(x, 16000)


def test_resample_module_matches_function():
    x = torch.randn(2, 4410)
    assert torch.allclose(Resample(44100, 16000)(x), resample(x, 44100, 16000), atol=1e-4)
    assert Resample(16000, 16000)(x) is x
