"""Property: the whole recipe, on any small corpus with any of the defects of real data, finishes with finite
parameters or fails with a clear message that names the cause.

Each example is a corpus of 2-6 utterances drawn by hypothesis: random phone sequences and durations
(segments of zero or one frame included), speech and lip features that follow the phones, and defects
injected at random — lip sensors lost for a stretch or a whole utterance, a constant lip feature, no voiced
frame, an unknown phone, no labels, an utterance of a few frames. The features are handed to the
:class:`~torchlip.system.Trainer` in memory (the front end's own defects are tested in test_corpus_screen),
and the model is tiny, so an example takes about a second.
"""

import math

import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from torchlip.config import config_from_dict  # noqa: E402
from torchlip.corpus import Corpus, Segment, UtteranceFeatures, Utterance  # noqa: E402
from torchlip.system import HMMSystem, Trainer, TrainingError  # noqa: E402
from torchlip.features.streams import make_streams  # noqa: E402
from torchlip.corpus.labels import phone_units  # noqa: E402
from torchlip.system.data import Item, make_batches  # noqa: E402
from torchlip.windows import DELTA_WINDOWS, apply_windows  # noqa: E402

# trains the whole recipe on many generated corpora
pytestmark = pytest.mark.slow

PHONES = ["sil", "p", "m", "aa", "iy", "uw", "s", "f", "t"]
LIP_NAMES = ("opening", "protrusion", "d_opening", "d_protrusion", "dd_opening", "dd_protrusion")
DEFECTS = ("lips_gap", "lips_lost", "constant_lip", "unvoiced", "unknown_phone", "no_labels", "tiny", "none")


def _utterance(uid: str, phones, durations, defects, rng: torch.Generator) -> UtteranceFeatures:
    T = int(sum(durations))
    seq = torch.cat([torch.full((d,), PHONES.index(p)) for p, d in zip(phones, durations)]) if T else torch.zeros(0)
    seq = seq.long()
    centre = torch.linspace(-2, 2, len(PHONES))[:, None] * torch.linspace(1, -1, 13)[None, :]
    ceps = centre[seq] + 0.3 * torch.randn(T, 13, generator=rng)
    speech = apply_windows(ceps.double(), DELTA_WINDOWS).float()
    voiced = torch.tensor([p not in ("sil", "p", "s", "f", "t") for p in PHONES])[seq]
    lf0 = torch.log(torch.full((T,), 120.0)) + 0.05 * torch.randn(T, generator=rng)
    lf0_3 = apply_windows(lf0[:, None].double(), DELTA_WINDOWS).float()
    if "unvoiced" in defects:
        voiced = torch.zeros_like(voiced)
    v3 = torch.stack([voiced, voiced, voiced], 1)
    lf0_3 = torch.where(v3, lf0_3, torch.zeros(()))
    opening = torch.tensor([2.0, 0.0, 0.0, 14.0, 6.0, 5.0, 4.0, 1.0, 3.0])[seq] + 0.3 * torch.randn(T, generator=rng)
    protrusion = torch.tensor([0.0, 1.0, 1.0, 0.0, -1.0, 4.0, 0.0, 0.0, 0.0])[seq] + 0.2 * torch.randn(T, generator=rng)
    if "constant_lip" in defects:
        protrusion = torch.full((T,), 3.0)
    lips = apply_windows(torch.stack([opening, protrusion], 1).double(), DELTA_WINDOWS).float()
    valid = torch.ones(T, dtype=torch.bool)
    if "lips_gap" in defects and T > 4:
        a = int(torch.randint(0, T - 2, (1,), generator=rng))
        valid[a : a + max(2, T // 2)] = False  # the sensors drop out for half the utterance
    if "lips_lost" in defects:
        valid[:] = False
    names = list(phones)
    if "unknown_phone" in defects:
        names[len(names) // 2] = "QQ"
    t, labels = 0.0, []
    for p, d in zip(names, durations):
        labels.append(Segment(round(t, 6), round(t + d / 100, 6), p))
        t += d / 100
    if "no_labels" in defects:
        labels = None
    quality = {"audio_s": T / 100, "clipped": 0.0, "motion_s": T / 100, "lip_valid": float(valid.float().mean()) if T else 0.0}
    return UtteranceFeatures(uid, speech, lf0_3, v3, lips, valid, LIP_NAMES, labels, 0.01, quality)


@st.composite
def corpora(draw):
    n = draw(st.integers(2, 6))
    utts = []
    for i in range(n):
        k = draw(st.integers(1, 7))
        phones = ["sil"] + [draw(st.sampled_from(PHONES[1:])) for _ in range(k)] + ["sil"]
        durations = [draw(st.integers(0, 12)) for _ in phones]
        defects = set(draw(st.lists(st.sampled_from(DEFECTS), max_size=2)))
        if "tiny" in defects:
            durations = [1 for _ in phones]
        durations[0] = max(durations[0], 2)  # the front end gives at least a few frames (min_duration)
        utts.append((f"u{i}", phones, durations, defects))
    return utts, draw(st.integers(0, 2**16))


def _tiny(tmp) -> dict:
    return {
        "corpus": {"root": str(tmp), "test_glob": [], "min_utterances": 1, "min_duration": 0.0},
        "features": {"cache": str(tmp / "cache")},
        "units": {"inventory": "sVis", "phone_set": "arpabet"},
        "model": {"states": 3, "max_skip": 1, "mixtures": {"speech": 2, "lf0": 1, "lips": 2},
                  "recognition_mixtures": {"speech": 2, "lf0": 1}},
        "training": {"init_iterations": 1, "embedded_iterations": 1, "tied_iterations": 1, "mixup_iterations": 1},
        "clustering": {"min_occupancy": 2.0},
        "generation": {"gv_iterations": 2},
        "recognition": {"engine": "hmm"},
    }


CLEAR = ("utterance", "usable", "units", "stream", "observed", "frames", "labels", "occupancy", "data")


@settings(max_examples=10, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(corpora())
def test_recipe_finishes_finite_or_names_the_cause(tmp_path_factory, example):
    spec, seed = example
    tmp = tmp_path_factory.mktemp("prop")
    rng = torch.Generator().manual_seed(seed)
    feats = {uid: _utterance(uid, p, d, defects, rng) for uid, p, d, defects in spec}
    corpus = Corpus("random", tmp, [Utterance(uid, "s", (), lambda: None) for uid in feats])
    cfg = config_from_dict(_tiny(tmp))
    trainer = Trainer(cfg, tmp / "model", progress=False, log=lambda m: None, corpus=corpus,
                      features=lambda u: feats[u.id])
    try:
        out = trainer.run()
    except (TrainingError, ValueError) as e:
        msg = str(e)
        assert msg and any(w in msg for w in CLEAR), msg
        assert "nan" not in msg.lower() or "QQ" in msg, msg
        return
    from safetensors.torch import load_file

    for f in ("recognizer.safetensors", "tied.safetensors"):
        for key, t in load_file(str(out / f)).items():
            if not t.is_floating_point():
                continue
            assert not torch.isnan(t).any() and not (t == math.inf).any(), (f, key)
            if "log" not in key:
                assert torch.isfinite(t).all(), (f, key)
    # the recogniser gives every training utterance it kept a finite likelihood
    system = HMMSystem.load(out)
    kept = system.meta["corpus"]["train_ids"]
    assert kept and set(kept) <= set(feats)
    items, ids = [], []
    for uid in kept:
        f = feats[uid]
        segs = phone_units(f.labels, "sVis", "arpabet", "sil", source=uid)
        items.append(Item(uid, make_streams(f.speech, f.lf0, f.lf0_voiced, f.lips[:, [0, 1, 2, 3, 4, 5]], f.lips_valid)))
        ids.append([system.unit_index(s.label) for s in segs])
    for b in make_batches(items, ids, 10**6):
        with torch.no_grad():
            fb = system.recognizer.forward_backward(b["features"], b["units"], b["lengths"], b["unit_lengths"])
        assert torch.isfinite(fb.log_likelihood).all(), [kept[i] for i in b["index"]]
