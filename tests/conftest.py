"""Fixtures shared by several test modules: the demo corpus's reference features and tiny trained models
(each trained once per session). Helper modules beside the tests (oracles, fixture models, the browser)
are plain modules on the path."""

import os
import subprocess
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

from fixture_models import REPO, TEST_IDS, TINY_HMM  # noqa: E402


@pytest.fixture(scope="session")
def feature_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("evaluate-cache")


@pytest.fixture(scope="session")
def references(feature_cache):
    from torchlip.corpus import FeatureCache, FeatureConfig, open_corpus

    corpus = open_corpus("demo")
    cache = FeatureCache(feature_cache, FeatureConfig())
    return {u: cache.get(corpus[u]) for u in TEST_IDS}


# --- end to end: a real (tiny) HMM system trained by train.py, evaluated by evaluate.py ---------------------

@pytest.fixture(scope="session")
def hmm_model(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hmm")
    toml = tmp / "tiny.toml"
    toml.write_text(TINY_HMM.format(cache=tmp / "cache"))
    r = subprocess.run([sys.executable, str(REPO / "train.py"), "--config", str(toml), "--out", str(tmp / "tiny-hmm"),
                        "--quiet", "--no-eval"], capture_output=True, text=True, cwd=tmp, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    return tmp / "tiny-hmm"


# --- end to end: a tiny neural model trained by torchlip.nn, evaluated by evaluate.py -----------------------


@pytest.fixture(scope="session")
def neural_model(tmp_path_factory, hmm_model):
    from torchlip.config import load_config
    from torchlip.nn.train import train_neural

    tmp = tmp_path_factory.mktemp("neural")
    cfg = load_config(REPO / "configs" / "neural.toml")
    cfg.corpus.test_glob = ["vtl014[01]"]
    cfg.corpus.max_utterances = 8
    cfg.features.cache = str(hmm_model.parent / "cache")  # the HMM fixture's features: same front end
    cfg.neural.hidden, cfg.neural.layers, cfg.neural.epochs, cfg.neural.progress = 8, 1, 2, False
    out = tmp / "tiny-neural"
    train_neural(cfg, out, log=lambda msg: None)
    return out




# --- a tiny HMM system of a real speaker (STEM-E2VA CXY, texts 01-04 train, 14 test; skipped without shared/) --

STEM = REPO.parent / "shared" / "data" / "stem-e2va"


@pytest.fixture(scope="session")
def stem_model(tmp_path_factory):
    import shutil

    if not (STEM / "wavfiles").is_dir():
        pytest.skip("../shared/data/stem-e2va is not here")
    tmp = tmp_path_factory.mktemp("stem-model")
    root = tmp / "stem"
    (root / "wavfiles").mkdir(parents=True)
    (root / "matfiles").mkdir()
    for wav in sorted((STEM / "wavfiles").glob("*.wav")):
        if wav.stem[-2:] in ("01", "02", "03", "04", "14"):
            shutil.copy(wav, root / "wavfiles")
            shutil.copy(STEM / "matfiles" / f"{wav.stem}.mat", root / "matfiles")
    sets = ["training.init_iterations=1", "training.embedded_iterations=2", "training.tied_iterations=1",
            "training.mixup_iterations=0", "model.mixtures={speech = 1, lf0 = 1, lips = 1}",
            "model.recognition_mixtures={speech = 1, lf0 = 1}", f'features.cache="{tmp / "cache"}"']
    cmd = [sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs" / "stem-e2va-units.toml"), "--data",
           str(root), "--out", str(tmp / "model"), "--quiet", "--no-eval"]
    for s in sets:
        cmd += ["--set", s]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=900,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-2000:]
    return tmp / "model", root


# --- the slow marker: a test that trains a model through one of these fixtures is marked slow ----------------

@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    from slow_marker import message, unmarked_model_fixtures

    names = unmarked_model_fixtures(item)
    if names:
        pytest.fail(message(item, names), pytrace=False)
