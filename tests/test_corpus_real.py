"""Readers and features on the real recordings in ../shared/data (skipped when it is absent)."""

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch

from torchlip.corpus import ScreenPolicy, extract_features, judge, open_corpus

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def shared_data():
    if not DATA.is_dir():
        pytest.skip(f"real corpora not found at {DATA}")
    pytest.importorskip("scipy.io", reason="SciPy is needed for the .mat corpora")
    return DATA


def _corpus(shared_data, name):
    p = shared_data / name
    if not p.is_dir():
        pytest.skip(f"{p} not found")
    return open_corpus(p)


def test_stem_layout_split_and_durations(shared_data):
    c = _corpus(shared_data, "stem-e2va")
    assert c.layout == "stem-e2va" and len(c) >= 100 and c.speakers == ["CXY"]
    train, test = c.split("*1[4-6]")
    assert {u.meta["text"] for u in test} == {"14", "15", "16"}
    assert not {u.meta["text"] for u in train} & {"14", "15", "16"}
    assert len(train) + len(test) == len(c)
    for u in c:
        m = u.load_motion()
        info = sf.info(str(u.files[0]))
        assert info.samplerate == 48000 and m.rate == 250.0
        assert abs(info.duration - m.duration) <= 0.1, u.id


@pytest.mark.slow
def test_stem_features_and_opening_energy_correlation(shared_data):
    c = _corpus(shared_data, "stem-e2va")
    o_all, e_all = [], []
    for u in c.utterances[::14]:
        f = extract_features(u)
        assert f.lip_names[:2] == ("opening", "width")
        assert f.speech.shape == (f.n_frames, 39) and f.lips.shape == (f.n_frames, 6)
        assert torch.isfinite(f.speech).all() and torch.isfinite(f.lips).all() and torch.isfinite(f.lf0).all()
        assert 0.2 < f.lf0_voiced[:, 0].float().mean() < 0.9
        o, e = f.lips[:, 0].numpy(), f.speech[:, 12].numpy()
        assert 5 < o.mean() < 80 and 20 < f.lips[:, 1].mean() < 100  # mm
        o_all.append(o - o.mean())
        e_all.append(e - e.mean())
    r = np.corrcoef(np.concatenate(o_all), np.concatenate(e_all))[0, 1]
    assert r > 0.05  # louder frames come with a more open mouth


def test_mocha_protrusion_labels_and_short_ema(shared_data):
    c = _corpus(shared_data, "mocha-timit")
    u = c["fsew0_001"]
    labels = u.load_labels()
    assert u.load_text() is None  # MOCHA keeps its prompts in a separate file, not beside the recording
    assert labels[0].label == "sil" and labels[-1].end == pytest.approx(2.2)
    m = u.load_motion()
    assert m.rate == 500.0 and set(m.markers) >= {"UI", "UL", "LL", "BN"}
    # this EMA file stops 0.28 s before the audio: more than the default tolerance, so the screen masks it
    f = extract_features(u)
    (finding,) = judge(f.quality, ScreenPolicy())
    assert finding[0] == "mask" and "ms before the audio" in finding[1]
    assert judge(f.quality, ScreenPolicy(tolerance=0.3)) == []
    assert f.lip_names[:2] == ("opening", "protrusion")
    end = int(m.duration * 100)
    assert f.lips_valid[5:end - 2].all() and not f.lips_valid[end + 1 :].any()
    assert 5 < f.lips[:end, 1].mean() < 20  # lips 5-20 mm in front of the upper incisor
    assert torch.isfinite(f.lips).all()


@pytest.mark.slow
def test_haskins_structs(shared_data):
    c = _corpus(shared_data, "haskins-ieee")
    assert len(c) == 2
    for u in c:
        a = u.load_audio()
        assert a.sample_rate == 44100
        m = u.load_motion()
        assert m.rate == 100.0 and {"UL", "LL", "ML", "TT"} <= set(m.markers)
        phones = u.load_labels()
        assert phones[1].label == "DH" and any(p.label[-1].isdigit() for p in phones)  # ARPAbet with stress
        assert u.load_text() == "The birch canoe slid on the smooth planks."  # the SENTENCE field
        f = extract_features(u)
        assert f.lip_names[:2] == ("opening", "protrusion") and torch.isfinite(f.lips).all()
        assert f.lips_valid.float().mean() > 0.95


@pytest.mark.slow
def test_xrmb_dropouts(shared_data):
    c = _corpus(shared_data, "xrmb")
    u = c["jw11_tp005"]
    m = u.load_motion()
    assert m.rate == pytest.approx(1e6 / 6866)
    assert torch.isnan(m.markers["UL"][:6]).all()  # the 1000000 sentinel
    f = extract_features(u)
    assert torch.isfinite(f.lips).all() and torch.isfinite(f.speech).all()
    assert f.lips_valid.float().mean() > 0.9
    assert u.load_labels()[1].label == "s"
