"""[units] labels = "pocketsphinx": unlabelled corpora trained with the labelled-data recipe on recognised phones."""

import dataclasses
import importlib.util
import json

import pytest
import torch

from torchlip.config import ConfigError, load_config
from torchlip.corpus import open_corpus
from torchlip.corpus.base import Corpus
from torchlip.corpus.labels import Segment
from torchlip.recognition.labelling import recognized_labels

needs_ps = pytest.mark.skipif(importlib.util.find_spec("pocketsphinx") is None, reason="pocketsphinx not installed")


class CountingRecognizer:
    name, phone_set = "counting", "arpabet"

    def __init__(self):
        self.calls = 0
        self.decoder_options = {"lw": 0.8}

    def recognize(self, speech):
        self.calls += 1
        d = speech.duration
        return [Segment(0.0, d / 3, "sil"), Segment(d / 3, d / 2, "B"), Segment(d / 2, d, "AA")]


def test_labels_are_recognised_once_and_cached(tmp_path):
    utt = open_corpus("demo")[0]
    rec = CountingRecognizer()
    a = recognized_labels(utt, "pocketsphinx", tmp_path, recognizer=rec)
    b = recognized_labels(utt, "pocketsphinx", tmp_path, recognizer=rec)
    assert rec.calls == 1 and a == b and [s.label for s in a] == ["sil", "B", "AA"]
    (path,) = (tmp_path / "labels-pocketsphinx").glob("*.json")
    assert json.loads(path.read_text())[1][2] == "B" and not list(path.parent.glob("*.tmp"))
    rec.decoder_options = {"lw": 6.5}  # other settings: another cache entry
    recognized_labels(utt, "pocketsphinx", tmp_path, recognizer=rec)
    assert rec.calls == 2 and len(list(path.parent.glob("*.json"))) == 2
    with pytest.raises(ValueError, match="known labellers"):
        recognized_labels(utt, "nonsense", tmp_path)


def test_cache_is_keyed_by_the_settings_recognition_runs_with(tmp_path, monkeypatch):
    """A changed default of this version (phone-LM weight, frame step) must not return labels cached under the
    old one."""
    from torchlip.recognition import pocketsphinx as P

    class Counting(P.PocketSphinxRecognizer):
        calls = 0

        def recognize(self, speech):
            Counting.calls += 1
            return [Segment(0.0, speech.duration, "AA")]

    rec = Counting()
    assert rec.phone_options == {"lw": P.PHONE_LM_WEIGHT, "ds": P.PHONE_FRAME_STEP, "phone_lm": True}
    assert Counting(lw=6.5, ds=1).phone_options["lw"] == 6.5
    utt = open_corpus("demo")[0]
    recognized_labels(utt, "pocketsphinx", tmp_path, recognizer=rec)
    recognized_labels(utt, "pocketsphinx", tmp_path, recognizer=rec)
    assert Counting.calls == 1
    monkeypatch.setattr(P, "PHONE_FRAME_STEP", 1)
    recognized_labels(utt, "pocketsphinx", tmp_path, recognizer=rec)
    assert Counting.calls == 2 and len(list((tmp_path / "labels-pocketsphinx").glob("*.json"))) == 2


def test_config_checks():
    cfg = load_config("configs/stem-e2va-phones.toml")
    assert cfg.units.labels == "pocketsphinx" and cfg.units.inventory == "phone"
    with pytest.raises(ConfigError, match="labels"):
        load_config("configs/stem-e2va-units.toml", overrides=['units.labels="pocketsphinx"'])
    with pytest.raises(ConfigError, match="labels"):
        load_config("configs/default.toml", overrides=['units.labels="whisper"'])


@needs_ps
@pytest.mark.slow
def test_unlabelled_corpus_trains_on_recognised_phones(tmp_path):
    from torchlip import LipSynthesizer
    from torchlip.system import Trainer

    demo = open_corpus("demo")
    ids = [i for i in demo.ids if not i.startswith("vtl014")][:8] + ["vtl0140"]
    utts = [dataclasses.replace(demo[i], _labels=None) for i in ids]  # the same recordings, labels removed
    corpus = Corpus("unlabelled", demo.root, utts, demo.layout)
    cfg = load_config("configs/default.toml", overrides=[
        'units.labels="pocketsphinx"', 'corpus.test_glob=["vtl0140"]', f'features.cache="{tmp_path / "cache"}"',
        "training.init_iterations=1", "training.embedded_iterations=1", "training.tied_iterations=1",
        "training.mixup_iterations=1", "model.mixtures={ speech = 1, lf0 = 1, lips = 1 }",
        "model.recognition_mixtures={ speech = 1, lf0 = 1 }"])
    out = Trainer(cfg, tmp_path / "model", corpus=corpus, log=lambda m: None, progress=False).run()
    cached = list((tmp_path / "cache" / "labels-pocketsphinx").glob("*.json"))
    assert len(cached) == 8  # every training utterance labelled, the held-out one not
    synth = LipSynthesizer.load(out, recognizer="hmm")
    a = demo["vtl0140"].load_audio()
    res = synth.synth(a.waveform[0], a.sample_rate)
    assert torch.isfinite(res.trajectory).all() and len(res.units) >= 2
    assert set(synth.system.units) >= {"sil", "C_bilabial"}
