"""The shipped VocalTractLab demo corpus (always) and the generator (when vocaltractlab-cython is installed)."""

import json

import numpy as np
import pytest
import soundfile as sf
import torch

from torchlip.corpus import DEMO_CORPUS, extract_features, open_demo_corpus, read_lab
from torchlip.features import load_audio, track_pitch
from torchlip.units import SAMPA_DE, UnknownPhoneError, to_units


@pytest.fixture(scope="module")
def demo():
    return open_demo_corpus()


def test_demo_corpus_layout_and_size(demo):
    assert len(demo) == 150 and demo.layout == "generic"
    total = sum(p.stat().st_size for p in DEMO_CORPUS.rglob("*") if p.is_file())
    assert total <= 15 * 2**20
    cfg = json.loads((DEMO_CORPUS / "corpus.json").read_text())
    assert cfg["generator"]["seed"] == 0 and cfg["phone_set"] == "sampa-de"
    for u in demo.utterances[::10]:
        labs = u.load_labels()
        assert all(s.label == "_" or s.label in SAMPA_DE for s in labs)
        assert labs[0].label == "_" and labs[-1].label == "_"
        info = sf.info(str(u.files[0]))
        assert info.samplerate == 16000
        assert abs(info.duration - labs[-1].end) < 0.01  # exact phone times cover the audio
        m = u.load_motion()
        assert abs(m.duration - info.duration) < 0.01


@pytest.mark.slow
def test_demo_lips_follow_the_phones(demo):
    """Exact labels as oracle: lips are closed in bilabial closures and open in open vowels."""
    closed, open_ = [], []
    for u in demo.utterances[:30]:
        f = extract_features(u)
        assert f.lip_names[:2] == ("opening", "protrusion")
        assert torch.isfinite(f.lips).all() and torch.isfinite(f.speech).all()
        for s in u.load_labels():
            a, b = int(round(s.start * 100)), int(round(s.end * 100))
            mid = (a + b) // 2
            if mid >= f.n_frames:
                continue
            if s.label in ("p", "b", "m"):
                closed.append(float(f.lips[mid, 0]))
            elif s.label in ("a", "a:"):
                open_.append(float(f.lips[mid, 0]))
    assert len(closed) > 10 and len(open_) > 10
    assert np.median(closed) < 2.0 < np.median(open_) - 5.0  # mm


@pytest.mark.slow
def test_demo_f0_tracker_against_the_imposed_contour(demo):
    errs, n = 0, 0
    for u in demo.utterances[:20]:
        w = load_audio(u.files[0]).waveform[0]
        p = track_pitch(w, 16000)
        truth = np.load(DEMO_CORPUS / "f0" / f"{u.id}.npy")
        rate = json.loads((DEMO_CORPUS / "corpus.json").read_text())["motion_rate"]
        t = np.arange(p.f0.shape[0]) * 0.01
        ref = np.interp(t, np.arange(len(truth)) / rate, truth)
        v = p.voiced.numpy()
        errs += int((np.abs(p.f0.numpy()[v] - ref[v]) > 0.2 * ref[v]).sum())
        n += int(v.sum())
    assert n > 500
    assert errs / n < 0.05


def test_unknown_phones_are_rejected():
    from torchlip.corpus.vtl import check_phones

    check_phones(["_", "a:", "pf", "OY", "_"])
    with pytest.raises(UnknownPhoneError, match="'th'"):
        check_phones(["a", "th"])
    with pytest.raises(UnknownPhoneError):
        check_phones(["sil"])


def test_generator_is_bit_for_bit_and_pauses_are_silent(tmp_path):
    pytest.importorskip("vocaltractlab_cython", reason="vocaltractlab-cython (optional dependency) not installed")
    from torchlip.corpus.vtl import synthesize, verify_corpus

    assert verify_corpus(DEMO_CORPUS, ["vtl0003"]) == []
    phrase = [("_", 0.15), ("m", 0.08), ("a:", 0.2), ("n", 0.07), ("_", 0.25), ("a", 0.12), ("_", 0.15)]
    quiet = synthesize(phrase, np.random.default_rng(0))
    loud = synthesize(phrase, np.random.default_rng(0), silent_pauses=False)
    sr = quiet.sample_rate
    pause = slice(int(0.55 * sr), int(0.7 * sr))
    speech = slice(int(0.25 * sr), int(0.45 * sr))
    rms = lambda x: float(np.sqrt(np.mean(x**2)))
    assert rms(quiet.audio[pause]) < 0.02 * rms(quiet.audio[speech])
    assert rms(loud.audio[pause]) > 0.2 * rms(loud.audio[speech])
    assert quiet.tract.shape[1] == 19 and abs(quiet.state_rate - 44100 / 110) < 1e-6
