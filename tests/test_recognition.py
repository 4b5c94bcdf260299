"""The recogniser interface of synthesis: phone-set maps, phones → units → frame spans, the two engines, and a
recogniser plugged into a trained model (``LipSynthesizer.load(dir, recognizer=...)``)."""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from torchlip.corpus.labels import Segment
from torchlip.recognition import (HMMRecognizer, PocketSphinxRecognizer, Recognizer, RecognizerError, Speech,
                                  make_recognizer, phones_to_units, unit_spans)
from torchlip.recognition.pocketsphinx import load_pocketsphinx, words_of
from torchlip.units import ARPABET, SAMPA_DE, UnknownPhoneError, get_inventory
from torchlip.units.crossmap import PHONE_MAPS, map_phone
from torchlip.units.maps import inventory_shapes

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
HASKINS = DATA / "haskins-ieee"
needs_ps = pytest.mark.skipif(importlib.util.find_spec("pocketsphinx") is None,
                              reason="pocketsphinx not installed (pip install 'torchlip[english]')")
needs_haskins = pytest.mark.skipif(not HASKINS.is_dir(), reason="../shared/data/haskins-ieee not present")
SENTENCE = "The birch canoe slid on the smooth planks."


# --- phone-set maps ---------------------------------------------------------------------------------------


def test_every_english_phone_has_a_german_phone_that_keeps_the_lips():
    for p in ARPABET:
        q = SAMPA_DE[map_phone(p.name, "arpabet", "sampa-de")]
        assert q.kind == p.kind or p.name in PHONE_MAPS[("arpabet", "sampa-de")], p.name
        if p.place in ("bilabial", "labiodental"):
            assert q.place == p.place, p.name  # closed lips stay closed, teeth on lip stay
        if p.is_vowel:
            assert q.rounded == p.rounded, p.name  # protrusion kept
    assert [map_phone(x, "arpabet", "sampa-de") for x in ("P", "B", "M", "F", "V")] == ["p", "b", "m", "f", "v"]
    assert map_phone("W", "arpabet", "sampa-de") == "U"  # the table: no German w, its rounding kept
    assert map_phone("sil", "arpabet", "sampa-de") == "_"
    assert map_phone("uw1", "arpabet", "sampa-de") == "u:"  # stress and case normalised
    assert map_phone("AA", "arpabet", "arpabet") == "AA"
    with pytest.raises(UnknownPhoneError):
        map_phone("QQ", "arpabet", "sampa-de")


# --- phones -> units -> spans ----------------------------------------------------------------------------


def test_phones_map_to_the_models_units_with_gaps_as_silence():
    inv = get_inventory("eVis", "sampa-de")
    units = sorted({inv.unit(p) for p in SAMPA_DE if not p.is_silence}) + ["sil"]
    segs = [Segment(0.10, 0.20, "B"), Segment(0.20, 0.25, "M"), Segment(0.25, 0.40, "AA1"), Segment(0.50, 0.60, "SIL")]
    out = phones_to_units(segs, "arpabet", model_phone_set="sampa-de", inventory="eVis", silence="sil", units=units)
    assert out == [Segment(0.0, 0.10, "sil"), Segment(0.10, 0.25, "C_bilabial"), Segment(0.25, 0.40, "V_open"),
                   Segment(0.40, 0.60, "sil")]  # the gap 0.40-0.50 and the silence phone merge
    with pytest.raises(RecognizerError, match="motion units"):
        phones_to_units(segs, "arpabet", model_phone_set="sampa-de", inventory="motion", silence="sil", units=units)
    with pytest.raises(RecognizerError, match="'XX'"):
        phones_to_units([Segment(0, 1, "XX")], "arpabet", model_phone_set="sampa-de", inventory="eVis",
                        silence="sil", units=units)
    with pytest.raises(RecognizerError, match="does not have"):
        phones_to_units(segs, "arpabet", model_phone_set="sampa-de", inventory="eVis", silence="sil", units=["sil"])


def test_unit_spans_cover_every_frame_once():
    index = {"a": 0, "b": 1, "c": 2}.__getitem__
    segs = [Segment(0.0, 0.104, "a"), Segment(0.104, 0.1049, "b"), Segment(0.1049, 0.3, "c"), Segment(0.3, 0.5, "a")]
    spans = unit_spans(segs, 48, 100.0, index)
    assert spans == [(0, 0, 10), (2, 10, 30), (0, 30, 48)]  # b rounds to no frame; the last span ends at T
    assert unit_spans([], 10, 100.0, index) == []


def test_unit_shapes_of_a_phone_based_inventory():
    shapes = inventory_shapes("eVis", "sampa-de")
    assert shapes["C_bilabial"] == "A" and shapes["C_labiodental"] == "G" and shapes["V_open"] == "D"
    assert shapes["C_lateral"] == "H" and shapes["sil"] == "X"
    assert inventory_shapes("2vis", "arpabet") == {"closed": "A", "open": "B", "sil": "X"}


# --- the engines --------------------------------------------------------------------------------------------


def test_words_of_a_transcript():
    assert words_of("The birch-canoe slid, on 'the' smooth planks!\n") == \
        ["the", "birch", "canoe", "slid", "on", "the", "smooth", "planks"]
    assert words_of("don't") == ["don't"]


def test_missing_pocketsphinx_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pocketsphinx", None)  # import fails as if it were not installed
    with pytest.raises(RecognizerError, match=r"torchlip\[english\]"):
        load_pocketsphinx()
    with pytest.raises(RecognizerError, match=r"torchlip\[english\]"):
        PocketSphinxRecognizer().recognize(Speech(torch.zeros(1600), 16000))


def test_engines_by_name():
    assert isinstance(make_recognizer("pocketsphinx"), PocketSphinxRecognizer)
    with pytest.raises(RecognizerError, match="unknown recognition engine"):
        make_recognizer("kaldi")
    assert isinstance(PocketSphinxRecognizer(), Recognizer)


@needs_ps
@needs_haskins
@pytest.mark.slow
def test_pocketsphinx_aligns_a_transcript_and_recognises_phones():
    from torchlip.corpus import open_corpus

    r = PocketSphinxRecognizer()
    corpus = open_corpus(HASKINS)
    first = None
    for utt in list(corpus) + [corpus[0]]:
        a = utt.load_audio()
        labels = [s for s in utt.load_labels() if s.label.rstrip("012") not in ("sp", "sil")]
        aligned = r.recognize(Speech(a.waveform[0], a.sample_rate, SENTENCE))
        phones = [s for s in aligned if s.label != "sil"]
        # the CMU dictionary's pronunciations, which the Haskins PHONES tables follow
        assert [s.label for s in phones] == [s.label.rstrip("012") for s in labels]
        err = sorted(abs(p.start - l.start) for p, l in zip(phones, labels))
        assert err[len(err) // 2] < 0.03, err  # median boundary error under 30 ms
        bil = [(p, l) for p, l in zip(phones, labels) if p.label in ("B", "M", "P")]
        assert len(bil) == 3 and all(abs(p.start - l.start) < 0.05 for p, l in bil)
        assert all(a.end <= b.start + 1e-9 for a, b in zip(aligned, aligned[1:]))
        free = r.recognize(Speech(a.waveform[0], a.sample_rate))
        assert len(free) > 10 and {s.label for s in free} <= set(ARPABET.names()) | {"sil"}
        if first is None:
            first = (aligned, free)
    # the same clip gives the same result whatever was decoded before it
    assert (aligned, free) == first


@needs_ps
@pytest.mark.slow
def test_decoder_options_reach_pocketsphinx():
    from torchlip.recognition.pocketsphinx import RHUBARB_PHONETIC

    quiet = Speech(torch.randn(16000) * 1e-3, 16000)
    assert PocketSphinxRecognizer(**RHUBARB_PHONETIC).recognize(quiet)[0].label == "sil"
    with pytest.raises(RecognizerError, match="nonsense_option"):
        PocketSphinxRecognizer(nonsense_option=1).recognize(quiet)
    # phone recognition weights the phone bigram by PHONE_LM_WEIGHT unless the caller sets lw
    from torchlip.recognition.pocketsphinx import PHONE_LM_WEIGHT, POCKETSPHINX_DEFAULTS

    assert PocketSphinxRecognizer().decoder.config["lw"] == pytest.approx(PHONE_LM_WEIGHT)
    assert PocketSphinxRecognizer(**POCKETSPHINX_DEFAULTS).decoder.config["lw"] == pytest.approx(6.5)


@needs_ps
def test_words_outside_the_dictionary_are_named():
    r = PocketSphinxRecognizer()
    with pytest.raises(RecognizerError, match="zzyzxq"):
        r.recognize(Speech(torch.zeros(16000), 16000, "hello zzyzxq"))
    r = PocketSphinxRecognizer(pronunciations={"zzyzxq": "Z IH Z IH K S"})
    assert r.check_words("hello zzyzxq") == ["hello", "zzyzxq"]


# --- a recogniser plugged into a trained model ---------------------------------------------------------------


class FixedPhones:
    """A recogniser that always hears the same English phones (the Protocol needs nothing else)."""

    name = "fixed"
    phone_set = "arpabet"

    def __init__(self, segments):
        self.segments = segments
        self.calls = []

    def recognize(self, speech):
        self.calls.append(speech)
        return list(self.segments)


def synth_streams(synth, audio):
    from torchlip.corpus.cache import waveform_features
    from torchlip.features.streams import make_streams

    sp = waveform_features(synth.resample(audio.waveform[0], audio.sample_rate), synth.feature_config.model_rate,
                           synth.feature_config)
    return make_streams(sp.speech, sp.lf0, sp.lf0_voiced)


@pytest.mark.slow
def test_a_recogniser_drives_the_models_lip_gaussians(hmm_model):
    from torchlip import LipSynthesizer
    from torchlip.corpus import open_corpus
    from torchlip.system.data import contexts

    a = open_corpus("demo")["vtl0141"].load_audio()  # 2.08 s
    T_s = a.waveform.shape[-1] / a.sample_rate
    fixed = FixedPhones([Segment(0.0, 0.2, "sil"), Segment(0.2, 0.6, "AA"), Segment(0.6, 0.9, "B"),
                         Segment(0.9, T_s - 0.2, "AA"), Segment(T_s - 0.2, T_s, "sil")])
    synth = LipSynthesizer.load(hmm_model, recognizer=fixed)
    assert isinstance(synth.own_recognizer, HMMRecognizer) and isinstance(synth.own_recognizer, Recognizer)
    out = synth.synth(a.waveform, a.sample_rate)
    assert fixed.calls[0].sample_rate == 16000 and fixed.calls[0].features is not None  # one front end
    assert [s.label for s in out.units] == ["sil", "V_open", "C_bilabial", "V_open", "sil"]
    assert out.phones == fixed.segments and out.phone_set == "arpabet"
    assert abs(out.units[2].start - 0.6) <= 0.01 and abs(out.units[2].end - 0.9) <= 0.01
    # the lip Gaussians are the tied states of these units in context on the recogniser's spans (no transcript:
    # realign = "transcript" keeps them), each unit's states spread evenly: every unit is traversed
    names = [s.label for s in out.units]
    leaves = synth.system.tree_leaves(contexts(names, synth.system.silence))["lips"]
    assert set(out.states.tolist()) <= set(leaves.flatten().tolist()) and len(out.states) == out.n_frames
    assert all(set(leaves[k].tolist()) & set(out.states.tolist()) for k in range(len(names)))
    op = out.trajectory[:, 0]
    assert float(op[62:88].min()) < float(op[25:55].mean()) - 1.0  # the lips close for B between the vowels
    rec = [(synth.system.unit_index(u.label), round(u.start * synth.frame_rate), round(u.end * synth.frame_rate))
           for u in out.units]
    assert torch.equal(out.states, synth.span_states(rec))
    # "always": the model's speech streams realign them (forced alignment in blocks between the boundaries)
    synth.recognition.realign = "always"
    realigned = synth.synth(a.waveform, a.sample_rate)
    assert torch.equal(realigned.states, synth.align(synth_streams(synth, a), rec))
    assert not torch.equal(realigned.states, out.states)
    synth.recognition.realign = "transcript"
    with pytest.raises(RecognizerError, match="takes no transcript"):
        LipSynthesizer.load(hmm_model).synth(a.waveform, a.sample_rate, text="hello")
    with pytest.raises(TypeError, match="recognizer"):
        LipSynthesizer.load(hmm_model, recognizer=42)


@pytest.mark.slow
def test_the_hmm_engine_is_todays_synthesis(hmm_model):
    from torchlip import LipSynthesizer
    from torchlip.corpus import open_corpus

    a = open_corpus("demo")["vtl0140"].load_audio()
    default = LipSynthesizer.load(hmm_model)
    named = LipSynthesizer.load(hmm_model, recognizer="hmm")
    assert default.recognizer is default.own_recognizer
    x, y = default.synth(a.waveform, a.sample_rate), named.synth(a.waveform, a.sample_rate)
    assert torch.equal(x.trajectory, y.trajectory) and x.units == y.units and x.phones == [] and x.phone_set is None
    segs = named.own_recognizer.recognize(Speech(a.waveform[0], a.sample_rate))
    assert [s.label for s in segs] == [s.label for s in x.units]


@needs_ps
@needs_haskins
@pytest.mark.slow
def test_pocketsphinx_engine_closes_the_models_lips_at_real_bilabials(hmm_model):
    from torchlip import LipSynthesizer
    from torchlip.corpus import open_corpus

    synth = LipSynthesizer.load(hmm_model, recognizer="pocketsphinx")
    utt = open_corpus(HASKINS)[0]
    a = utt.load_audio()
    out = synth.synth(a.waveform, a.sample_rate, text=SENTENCE)
    bil = [s for s in utt.load_labels() if s.label in ("B", "M", "P")]
    units = [s for s in out.units if s.label == "C_bilabial"]
    assert len(units) == 3 and all(any(abs(u.start - b.start) < 0.05 for u in units) for b in bil)
    assert [s.label for s in out.phones if s.label in ("B", "M", "P")] == ["B", "M", "P"]


@pytest.mark.slow
def test_auto_keeps_the_own_recogniser_for_the_training_voice(hmm_model, monkeypatch):
    from torchlip import LipSynthesizer
    from torchlip.corpus import open_corpus

    a = open_corpus("demo")["vtl0140"].load_audio()
    auto = LipSynthesizer.load(hmm_model, recognizer="auto")
    own = auto.own_recognizer
    if importlib.util.find_spec("pocketsphinx") is not None:
        assert auto.auto and isinstance(auto.recognizer, PocketSphinxRecognizer)
    streams = own.features(Speech(auto.resample(a.waveform[0], a.sample_rate), own.feature_config.model_rate))
    fit = own.speaker_fit(streams)
    assert own.training_fit is not None and fit > own.training_fit - 15.0
    assert own.fits(streams)
    out = auto.synth(a.waveform, a.sample_rate)
    assert out.recognizer == "hmm" and out.phones == []
    # the same speech judged against a training voice it is far from
    monkeypatch.setattr(own.recognition, "fit_margin", -(fit - own.training_fit) - 1.0)
    assert not own.fits(streams)
    monkeypatch.setitem(sys.modules, "pocketsphinx", None)  # not installed: auto is the own recogniser
    plain = LipSynthesizer.load(hmm_model, recognizer="auto")
    assert not plain.auto and plain.recognizer is plain.own_recognizer


@needs_ps
@needs_haskins
@pytest.mark.slow
def test_auto_takes_pocketsphinx_for_an_unheard_speaker(hmm_model):
    from torchlip import LipSynthesizer
    from torchlip.corpus import open_corpus

    auto = LipSynthesizer.load(hmm_model, recognizer="auto")
    a = open_corpus(HASKINS)[1].load_audio()
    out = auto.synth(a.waveform, a.sample_rate)
    assert out.recognizer == "pocketsphinx" and out.phone_set == "arpabet" and out.phones


def test_the_engine_is_a_checked_config_key():
    from torchlip.config import ConfigError, load_config

    root = Path(__file__).resolve().parents[1]
    cfg = load_config(root / "configs" / "default.toml")
    assert cfg.recognition.engine == "auto" and cfg.recognition.fit_margin == 15.0
    assert load_config(None).recognition.engine == "auto"  # no config: the default recipe's
    assert load_config(root / "configs" / "default.toml", ["recognition.engine=pocketsphinx"]).recognition.engine == "pocketsphinx"
    with pytest.raises(ConfigError, match="engine"):
        load_config(root / "configs" / "default.toml", ["recognition.engine=kaldi"])
