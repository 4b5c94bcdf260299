"""Speech chunks (torchlip.functional.chunks) against a brute-force definition, stitching by the formula, and
frame-level synthesis that a long silence around the speech leaves unchanged."""

import numpy as np
import pytest
import torch

from torchlip.functional.chunks import speech_chunks, stitch_chunks


def _brute_chunks(v: np.ndarray, margin: int, pause: int) -> list:
    """Fill every unvoiced gap between two voiced frames that is at most ``pause`` long, widen what is voiced by
    ``margin`` frames on each side, and return the runs of the result."""
    T = len(v)
    idx = np.flatnonzero(v)
    if not len(idx):
        return [(0, T)]
    filled = v.astype(bool).copy()
    for a, b in zip(idx[:-1], idx[1:]):
        if b - a - 1 <= pause:
            filled[a:b] = True
    wide = np.zeros(T, dtype=bool)
    for t in np.flatnonzero(filled):
        wide[max(0, t - margin): min(T, t + margin + 1)] = True
    runs, t = [], 0
    while t < T:
        if wide[t]:
            s = t
            while t < T and wide[t]:
                t += 1
            runs.append((s, t))
        t += 1
    return runs


def test_chunks_match_the_brute_force_definition():
    rng = np.random.default_rng(0)
    for trial in range(400):
        T = int(rng.integers(1, 120))
        # runs of voiced and unvoiced frames of random lengths, as speech has
        v = np.zeros(T, dtype=bool)
        t, on = 0, bool(rng.integers(2))
        while t < T:
            n = int(rng.integers(1, 25))
            v[t: t + n] = on
            t, on = t + n, not on
        margin, pause = int(rng.integers(0, 12)), int(rng.integers(0, 30))
        got = speech_chunks(torch.from_numpy(v), margin, pause)
        assert got == _brute_chunks(v, margin, pause), (v.astype(int).tolist(), margin, pause)
        assert all(0 <= s < e <= T for s, e in got) and all(e1 < s2 for (_, e1), (s2, _) in zip(got, got[1:]))


def test_chunks_of_simple_inputs():
    v = torch.zeros(300, dtype=torch.bool)
    assert speech_chunks(v, 100, 200) == [(0, 300)]  # no speech: the whole input
    v[120:180] = True
    assert speech_chunks(v, 100, 200) == [(20, 280)]
    assert speech_chunks(v, 10, 200) == [(110, 190)]
    v[250:260] = True  # 70 unvoiced frames later
    assert speech_chunks(v, 10, 70) == [(110, 270)]  # a pause of 70 frames is kept
    assert speech_chunks(v, 10, 69) == [(110, 190), (240, 270)]  # a longer one splits
    assert speech_chunks(v, 40, 0) == [(80, 300)]  # widened chunks that meet are merged
    with pytest.raises(ValueError, match="margin"):
        speech_chunks(v, -1, 10)


def test_stitching_holds_and_interpolates_outside_the_chunks():
    a = torch.tensor([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]])
    b = torch.tensor([[7.0, 70.0], [8.0, 80.0]])
    out = stitch_chunks([a, b], [(2, 5), (8, 10)], 12)
    want = torch.tensor([[1.0, 10.0], [1.0, 10.0],  # held before the first chunk
                         [1.0, 10.0], [2.0, 20.0], [3.0, 30.0],  # the first chunk
                         [4.0, 40.0], [5.0, 50.0], [6.0, 60.0],  # from 3 to 7 in the pause
                         [7.0, 70.0], [8.0, 80.0],  # the second chunk
                         [8.0, 80.0], [8.0, 80.0]])  # held after the last one
    torch.testing.assert_close(out, want)
    torch.testing.assert_close(stitch_chunks([a], [(0, 3)], 3), a)
    with pytest.raises(ValueError, match="one part per chunk"):
        stitch_chunks([a], [(0, 3), (4, 5)], 6)
    with pytest.raises(ValueError, match="expected 2 frames"):
        stitch_chunks([a], [(0, 2)], 3)


@pytest.mark.slow
def test_frame_synthesis_is_unchanged_by_a_long_silence_around_the_speech(neural_model):
    from torchlip.corpus import open_demo_corpus
    from torchlip.corpus.cache import waveform_features
    from torchlip.synthesis import LipSynthesizer

    synth = LipSynthesizer.load(neural_model)
    audio = next(u for u in open_demo_corpus() if u.id == "vtl0140").load_audio()
    x, sr = audio.waveform[0], audio.sample_rate
    pad = torch.zeros(int(1.5 * sr), dtype=x.dtype)
    near = torch.cat([pad, x, pad])  # speech with 1.5 s of silence on each side: more than the margin
    far = torch.cat([pad, pad, pad, near, pad, pad, pad])  # and 4.5 s more on each side
    shift = round(4.5 * synth.frame_rate)
    a = synth.synth(near, sr).trajectory
    b = synth.synth(far, sr).trajectory
    voiced = waveform_features(near, sr, synth.feature_config).lf0_voiced[:, 0]
    (s, e), = speech_chunks(voiced, round(synth.speech_margin * synth.frame_rate), round(synth.max_pause * synth.frame_rate))
    assert 0 < s and e < a.shape[0]  # the margin left some silence out of the chunk
    torch.testing.assert_close(b[shift + s: shift + e], a[s:e], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b[: shift + s], a[s].expand(shift + s, -1))  # held before the speech
    torch.testing.assert_close(b[shift + e:], a[e - 1].expand(b.shape[0] - shift - e, -1))  # and after it
    # synthesised whole, the silence reaches the recurrent network's state and the output differs
    synth.speech_margin = None
    whole = synth.synth(far, sr).trajectory
    assert whole.shape == b.shape and not torch.allclose(whole[shift + s: shift + e], a[s:e], atol=1e-3)
