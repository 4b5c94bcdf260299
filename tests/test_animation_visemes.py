"""Visemes per frame (torchlip.animation.visemes): the sets and phone tables against their documented sources,
the blend with the trajectory (a closure is PP, an open mouth in a PP phone is not), frame locality (blocks of
a stream give the whole's weights), Azure ids and VRM weights; PP at real bilabials (Haskins, slow)."""

import importlib.util
from pathlib import Path

import pytest
import torch

from torchlip.animation.visemes import (ARPABET_AZURE, ARPABET_VISEMES, RPM_MORPHS, VISEMES, VRM0_NAMES, VRM_NAMES,
                                        azure_viseme_ids, inventory_visemes, synthesis_phones, viseme_weights,
                                        vrm_weights)
from torchlip.corpus.labels import Segment

# Oculus/Meta LipSync "Viseme Reference" (developers.meta.com .../audio-ovrlipsync-viseme-reference): the 15
# visemes in order with their example phonemes; Ready Player Me names its morph targets viseme_sil ... viseme_U.
OVR_REFERENCE = [("sil", []), ("PP", ["P", "B", "M"]), ("FF", ["F", "V"]), ("TH", ["TH"]), ("DD", ["T", "D"]),
                 ("kk", ["K", "G"]), ("CH", ["CH", "JH", "SH"]), ("SS", ["S", "Z"]), ("nn", ["N", "L"]),
                 ("RR", ["R"]), ("aa", ["AA"]), ("E", ["EH"]), ("ih", ["IH"]), ("oh", ["OW"]), ("ou", ["UH"])]
RPM = ("viseme_sil viseme_PP viseme_FF viseme_TH viseme_DD viseme_kk viseme_CH viseme_SS viseme_nn viseme_RR "
       "viseme_aa viseme_E viseme_I viseme_O viseme_U").split()
# Azure's en-US phone set (speech-ssml-phonetic-sets, includes/phonetic-sets/text-to-speech/en-us.md): sapi
# phone -> VisemeID, as printed there.
AZURE_EN_US = """iy 6; ih 6; ey 4,6; eh 4; ae 1; aa 2; ao 3; uh 4; ow 8,4; uw 7; ah 1; ay 11; aw 9; oy 10; er 5;
w 7; y 6; p 21; b 21; t 19; d 19; k 20; g 20; m 21; n 19; ng 20; f 18; v 18; th 19; dh 17; s 15; z 15; sh 16;
zh 16; h 12; ch 19,16; jh 19,16; l 14; r 13"""

NAMES = ("opening", "protrusion")
CAL = {"opening": {"closed": 0.4, "rest": 7.0, "open": 9.9}, "protrusion": {"closed": -0.8, "rest": 0.9, "open": 8.1}}


def top(w):
    return [VISEMES[i] for i in w.argmax(-1).tolist()]


def test_sets_are_the_documented_ones():
    assert VISEMES == tuple(v for v, _ in OVR_REFERENCE) and RPM_MORPHS == tuple(RPM)
    assert VRM_NAMES == ("aa", "ih", "ou", "ee", "oh") and VRM0_NAMES == ("A", "I", "U", "E", "O")
    for viseme, phones in OVR_REFERENCE:
        for p in phones:
            assert ARPABET_VISEMES[p][0] == viseme, p
    doc = {}
    for item in AZURE_EN_US.replace("\n", " ").split(";"):
        phone, ids = item.split()
        doc["HH" if phone == "h" else phone.upper()] = tuple(int(i) for i in ids.split(","))
    assert {k: v for k, v in ARPABET_AZURE.items() if k != "sil"} == doc and ARPABET_AZURE["sil"] == (0,)
    assert set(ARPABET_VISEMES) == set(ARPABET_AZURE)


def _traj(openings, protrusion=0.9):
    op = torch.tensor(openings, dtype=torch.float64)
    return torch.stack([op, torch.full_like(op, protrusion)], 1)


def test_a_closure_is_pp_an_open_pp_phone_is_not():
    # 10 frames of a closure inside an AA phone, then an open mouth inside an M phone
    traj = _traj([0.4] * 10 + [9.0] * 10)
    phones = [Segment(0.0, 0.1, "AA1"), Segment(0.1, 0.2, "M")]
    w = viseme_weights(traj, NAMES, 100.0, CAL, phones)
    assert w.shape == (20, 15) and torch.allclose(w.sum(1), torch.ones(20, dtype=torch.float64))
    assert top(w)[:10] == ["PP"] * 10 and top(w)[10:] == ["aa"] * 10
    assert float(w[10:, VISEMES.index("PP")].max()) == 0.0
    # nearly closed in a bilabial phone still reads as PP; from the opening threshold up it does not
    lo, hi = CAL["opening"]["closed"], CAL["opening"]["open"]
    w = viseme_weights(_traj([lo + f * (hi - lo) for f in (0.0, 0.15, 0.2, 0.3)]), NAMES, 100.0, CAL,
                       [Segment(0.0, 0.04, "B")])
    assert top(w)[:3] == ["PP"] * 3 and top(w)[3] != "PP" and w[3, 1] < 0.2
    # closed lips in silence are the rest pose, in a labiodental FF; without phones a closure is PP
    w = viseme_weights(_traj([0.4] * 4), NAMES, 100.0, CAL, [Segment(0.0, 0.02, "sil"), Segment(0.02, 0.04, "F")])
    assert top(w) == ["sil", "sil", "FF", "FF"]
    assert top(viseme_weights(_traj([0.4, 9.9]), NAMES, 100.0, CAL)) == ["PP", "aa"]


def test_phones_shape_open_frames_and_diphthongs_split():
    # open, unrounded lips: each phone's viseme wins; frames outside every phone are silence
    traj = _traj([8.0] * 12)
    phones = [Segment(0.01, 0.03, "S"), Segment(0.03, 0.05, "IY"), Segment(0.05, 0.07, "CH"),
              Segment(0.07, 0.11, "OW0")]
    assert top(viseme_weights(traj, NAMES, 100.0, CAL, phones)) == \
        ["sil", "SS", "SS", "ih", "ih", "CH", "CH", "oh", "oh", "ou", "ou", "sil"]
    # the trajectory alone: rounded open lips are oh, rounded nearly closed ou, wide open unrounded aa
    w = viseme_weights(_traj([9.9, 3.2], protrusion=8.1), NAMES, 100.0, CAL)
    assert top(w) == ["oh", "ou"]
    with pytest.raises(ValueError, match="not an ARPAbet phone"):
        viseme_weights(traj, NAMES, 100.0, CAL, [Segment(0.0, 0.1, "Q!")])


def test_blocks_of_a_stream_give_the_weights_of_the_whole():
    g = torch.Generator().manual_seed(1)
    T, rate = 90, 100.0
    traj = torch.stack([torch.rand(T, generator=g, dtype=torch.float64) * 10,
                        torch.rand(T, generator=g, dtype=torch.float64) * 9 - 1], 1)
    labels = ["sil", "B", "AY1", "R", "CH", "K", "AH0", "N", "UW1", "sil"]
    phones = [Segment(i * 0.09, (i + 1) * 0.09, p) for i, p in enumerate(labels)]
    whole = viseme_weights(traj, NAMES, rate, CAL, phones)
    ids = azure_viseme_ids(traj, NAMES, rate, CAL, phones)
    blocks, id_blocks = [], []
    for a in range(0, T, 20):  # a streaming synthesizer: each block with the phones shifted to its start
        b = min(a + 20, T)
        local = [Segment(s.start - a / rate, s.end - a / rate, s.label) for s in phones]
        blocks.append(viseme_weights(traj[a:b], NAMES, rate, CAL, local))
        id_blocks.append(azure_viseme_ids(traj[a:b], NAMES, rate, CAL, local))
    assert torch.allclose(torch.cat(blocks), whole, atol=1e-12) and torch.equal(torch.cat(id_blocks), ids)
    x = traj.clone().requires_grad_(True)
    viseme_weights(x, NAMES, rate, CAL, phones)[:, VISEMES.index("PP")].sum().backward()
    assert bool(torch.isfinite(x.grad).all()) and float(x.grad.abs().sum()) > 0


def test_azure_ids_follow_the_phones_and_the_lips():
    traj = _traj([8.0] * 6 + [0.4] * 2 + [8.0] * 2)
    phones = [Segment(0.0, 0.02, "EY1"), Segment(0.02, 0.04, "JH"), Segment(0.04, 0.06, "M"), Segment(0.06, 0.08, "T"),
              Segment(0.08, 0.1, "P")]
    ids = azure_viseme_ids(traj, NAMES, 100.0, CAL, phones).tolist()
    # ey 4 then 6; jh 19 then 16; an open M takes its top viseme's id (aa: 2); a closed T is 21; an open P not 21
    assert ids[:4] == [4, 6, 19, 16] and ids[4:6] == [2, 2] and ids[6:8] == [21, 21] and 21 not in ids[8:]
    assert azure_viseme_ids(_traj([0.4, 9.9]), NAMES, 100.0, CAL).tolist() == [21, 2]


def test_vrm_weights():
    eye = torch.eye(15, dtype=torch.float64)
    v = vrm_weights(eye)
    for viseme, vrm in (("aa", "aa"), ("ih", "ih"), ("ou", "ou"), ("E", "ee"), ("oh", "oh")):
        assert v[VISEMES.index(viseme)].tolist() == [1.0 if n == vrm else 0.0 for n in VRM_NAMES]
    assert v[VISEMES.index("PP")].sum() == 0 and v[VISEMES.index("sil")].sum() == 0  # a closed mouth
    assert torch.equal(vrm_weights(eye, "0.x"), v)
    with pytest.raises(ValueError, match="VRM version"):
        vrm_weights(eye, "2")


def test_a_models_units_through_their_inventory():
    table = inventory_visemes("eVis", "arpabet")
    assert table["C_bilabial"] == ("PP",) and table["C_labiodental"] == ("FF",) and table["C_sibilant"] == ("SS",)
    assert table["D_aI"] == ("aa", "ih") and table["V_spread"] == ("ih",) and table["sil"] == ("sil",)
    assert inventory_visemes("eVis", "sampa-de")["C_bilabial"] == ("PP",)
    units = [Segment(0.0, 0.04, "C_sibilant"), Segment(0.04, 0.08, "C_bilabial"), Segment(0.08, 0.12, "V_open")]
    traj = _traj([8.0] * 4 + [0.4] * 2 + [8.0] * 2 + [0.4] * 2 + [8.0] * 2)
    w = viseme_weights(traj, NAMES, 100.0, CAL, units, table=table)
    # open sibilant; closed then open bilabial unit (open: not PP); a closure inside an open-vowel unit is PP
    assert top(w) == ["SS"] * 4 + ["PP"] * 2 + ["aa"] * 2 + ["PP"] * 2 + ["aa"] * 2
    with pytest.raises(ValueError, match="viseme table"):
        viseme_weights(traj, NAMES, 100.0, CAL, [Segment(0.0, 0.1, "AA")], table=table)
    # a Synthesis: ARPAbet phones first, else units with the model's table, else the trajectory alone
    from torchlip.synthesis import Synthesis

    res = Synthesis(traj, NAMES, 100.0, units=units, lip_calibration=CAL, unit_visemes=table)
    assert synthesis_phones(res) == (units, table)
    assert top(res.visemes().values) == top(w) and res.visemes("vrm").names == VRM_NAMES
    res.phones, res.phone_set = [Segment(0.0, 0.12, "IY")], "arpabet"
    assert synthesis_phones(res) == (res.phones, None)
    assert synthesis_phones(Synthesis(traj, NAMES, 100.0, units=units)) == (None, None)


# --- goal: PP at the real bilabials of the Haskins sentences --------------------------------------------------

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
HASKINS = SHARED / "data" / "haskins-ieee"
needs_haskins = pytest.mark.skipif(not HASKINS.is_dir(), reason="../shared/data/haskins-ieee not present")
needs_ps = pytest.mark.skipif(importlib.util.find_spec("pocketsphinx") is None, reason="pocketsphinx not installed")


def pp_at_bilabials(synth, with_text: bool, tol: float = 0.04):
    """(hits, bilabials): labelled B/M/P phones of the Haskins clips with PP the top viseme of some frame within
    ``tol`` s of the phone (the transcript aligned when ``with_text``)."""
    from torchlip.corpus import open_corpus
    from torchlip.synthesis import Synthesis

    hits = total = 0
    for utt in open_corpus(HASKINS):
        a = utt.load_audio()
        out: Synthesis = synth.synth(a.waveform, a.sample_rate, text=utt.load_text() if with_text else None)
        w, _, fps = out.visemes()
        t = torch.arange(w.shape[0], dtype=torch.float64) / fps
        for s in utt.load_labels():
            if s.label.rstrip("012").upper() in ("B", "M", "P"):
                total += 1
                near = (t >= s.start - tol) & (t <= s.end + tol)
                hits += int(bool((w[near].argmax(-1) == VISEMES.index("PP")).any()))
    return hits, total


@pytest.fixture(scope="module")
def default_model(tmp_path_factory):
    """The default recipe (the model ``python train.py`` ships) trained on the demo corpus: about 30 s."""
    import subprocess
    import sys

    tmp = tmp_path_factory.mktemp("default-model")
    repo = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, str(repo / "train.py"), "--out", str(tmp / "default"), "--quiet", "--no-eval"],
                       capture_output=True, text=True, cwd=tmp, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    return tmp / "default"


@needs_haskins
@needs_ps
@pytest.mark.slow
@pytest.mark.parametrize("with_text", [False, True])
def test_pp_is_the_top_viseme_at_real_bilabials(default_model, with_text):
    """Goal: PP is the top viseme within 40 ms of at least 5 of the 6 bilabials (6 of 6 measured, both ways)."""
    from torchlip.synthesis import LipSynthesizer

    synth = LipSynthesizer.load(default_model, recognizer="pocketsphinx")
    hits, total = pp_at_bilabials(synth, with_text)
    assert total == 6 and hits >= 5, (hits, total)
