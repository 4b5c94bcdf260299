"""Stream sizes follow the front-end configuration: a model trained with ``[features] n_ceps = 8`` (27 speech
columns instead of 39) trains, saves, loads and synthesises, for the HMM system and the neural model alike."""

import json

import pytest
import torch

from torchlip.config import config_from_dict
from torchlip.corpus import open_demo_corpus
from torchlip.synthesis import LipSynthesizer

N_CEPS = 8
SPEECH_DIM = 3 * (N_CEPS + 1)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("dims_cache")


def _synthesise(model_dir):
    synth = LipSynthesizer.load(model_dir)
    audio = open_demo_corpus()["vtl0140"].load_audio()
    out = synth.synth(audio.waveform, audio.sample_rate)
    T = audio.waveform.shape[-1] // 160 + 1
    assert out.trajectory.shape == (T, 2) and torch.isfinite(out.trajectory).all()
    meta = json.loads((model_dir / "model.json").read_text())
    assert meta["features"]["n_ceps"] == N_CEPS
    return synth, out


@pytest.mark.slow
def test_hmm_system_with_other_cepstral_order(tmp_path, cache):
    from torchlip.system import Trainer

    cfg = config_from_dict({
        "corpus": {"root": "demo", "test_glob": ["vtl014?"], "max_utterances": 12},
        "features": {"cache": str(cache), "n_ceps": N_CEPS},
        "model": {"states": 3, "max_skip": 0, "mixtures": {"speech": 1, "lf0": 1, "lips": 1},
                  "recognition_mixtures": {"speech": 1, "lf0": 1}},
        "recognition": {"engine": "hmm"},
        "training": {"init_iterations": 1, "embedded_iterations": 1, "tied_iterations": 1, "mixup_iterations": 0},
    })
    out = Trainer(cfg, tmp_path / "hmm", progress=False, log=lambda m: None).run()
    synth, res = _synthesise(out)
    assert synth.system.recognizer.streams["speech"].dim == SPEECH_DIM
    assert res.units  # recognised from 27-dimensional speech features


@pytest.mark.slow
def test_neural_model_with_other_cepstral_order(tmp_path, cache):
    from torchlip.nn.train import train_neural

    cfg = config_from_dict({
        "model": {"kind": "neural"},
        "corpus": {"root": "demo", "test_glob": ["vtl014?"], "max_utterances": 8},
        "features": {"cache": str(cache), "n_ceps": N_CEPS},
        "neural": {"hidden": 8, "layers": 1, "epochs": 1, "batch_size": 4, "validation_fraction": 0.25,
                   "patience": 0, "progress": False},
    })
    out = train_neural(cfg, tmp_path / "neural", log=lambda m: None)
    synth, _ = _synthesise(out)
    assert synth.model.in_mean.shape == (SPEECH_DIM + 3,)
    assert json.loads((out / "model.json").read_text())["input_dim"] == SPEECH_DIM + 6


def test_front_end_module_is_what_the_system_computes():
    from torchlip.features import FeatureConfig, FrontEnd, waveform_features

    audio = open_demo_corpus()["vtl0140"].load_audio()
    w = audio.waveform[0]
    fc = FeatureConfig(n_ceps=N_CEPS)
    fe = FrontEnd(fc)
    got, want = fe(w, audio.sample_rate), waveform_features(w, audio.sample_rate, fc)
    assert all(torch.equal(a, b) for a, b in zip(got, want)) and got.speech.shape[1] == SPEECH_DIM
    # the building-block Module gives the same speech stream
    sp = fe.speech_module(audio.sample_rate)(w)
    torch.testing.assert_close(sp.float(), want.speech, atol=1e-4, rtol=1e-4)
