"""Rhubarb cues from audio with a trained model (``torchlip animate --model M --audio X --format rhubarb-*``):
the three sources of shapes (recognised phones, recognised units, the trajectory) and the files' format,
checked against Rhubarb 1.14's own files."""

import importlib.util
import re
from pathlib import Path

import pytest
import soundfile as sf
import torch

from torchlip.animation.rhubarb import (Cue, format_rhubarb, read_rhubarb, read_units, synthesis_cues,
                                        trajectory_shapes)
from torchlip.cli import main
from torchlip.corpus.labels import Segment
from torchlip.synthesis import Synthesis

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REF = SHARED / "reference" / "rhubarb-1.14"
HASKINS = SHARED / "data" / "haskins-ieee"
needs_ref = pytest.mark.skipif(not REF.is_dir(), reason="Rhubarb reference outputs (../shared/reference) not present")
needs_ps = pytest.mark.skipif(importlib.util.find_spec("pocketsphinx") is None, reason="pocketsphinx not installed")
needs_haskins = pytest.mark.skipif(not HASKINS.is_dir(), reason="../shared/data/haskins-ieee not present")


def _layout(text: str) -> str:
    """A Rhubarb file with its numbers and shapes blanked: what must match is the layout."""
    text = re.sub(r"\d+\.\d\d", "T", text)
    text = re.sub(r'(>|"value": "|\t| )[A-HX](<|"|\n)', r"\1S\2", text)
    return re.sub(r"<soundFile>.*</soundFile>|\"soundFile\": \".*\"", "SOUND", text)


# --- the three sources -------------------------------------------------------------------------------------


def test_phones_come_first_then_units_then_the_trajectory():
    T = 100
    traj = torch.full((T, 2), 8.0)
    traj[40:50, 0] = 0.0  # a closure
    res = Synthesis(traj, ("opening", "protrusion"), 100.0,
                    units=[Segment(0, 0.4, "V_open"), Segment(0.4, 0.5, "C_bilabial"), Segment(0.5, 1.0, "V_open")],
                    phones=[Segment(0.1, 0.4, "AA"), Segment(0.4, 0.5, "M"), Segment(0.5, 0.9, "UW")], phone_set="arpabet")
    cues, dur = synthesis_cues(res, 1.0, {"V_open": "D", "C_bilabial": "A"})
    assert dur == 100 and cues == [Cue(0, 10, "X"), Cue(10, 40, "D"), Cue(40, 50, "A"), Cue(50, 90, "F"), Cue(90, 100, "X")]
    res.phones, res.phone_set = [], None
    cues, _ = synthesis_cues(res, 1.0, {"V_open": "D", "C_bilabial": "A"})
    assert cues == [Cue(0, 40, "D"), Cue(40, 50, "A"), Cue(50, 100, "D")]
    cues, _ = synthesis_cues(res, 1.0, None)  # motion units: no shape per unit, read off the trajectory
    assert [c.shape for c in cues] == ["D", "A", "D"] and (cues[1].start, cues[1].end) == (40, 50)


def test_shapes_read_off_a_trajectory():
    # opening ramps through every band; protrusion marks rounding in the second half
    op = torch.cat([torch.zeros(10), torch.linspace(0, 10, 50), torch.full((30,), 10.0), torch.linspace(10, 0, 30),
                    torch.zeros(10)])
    pr = torch.zeros_like(op)
    pr[90:] = 5.0
    shapes = trajectory_shapes(torch.stack([op, pr], 1), ("opening", "protrusion"))
    assert len(shapes) == len(op)
    runs = [s for i, s in enumerate(shapes) if i == 0 or shapes[i - 1] != s]
    assert runs == ["X", "B", "C", "D", "E", "F", "X"]  # rest at the ends, closed-open-wide, rounded closing
    assert "G" not in shapes and "H" not in shapes  # teeth and tongue are not lip features
    assert trajectory_shapes(torch.stack([op, op], 1), ("opening", "width"))[60] == "D"  # wide and open
    assert trajectory_shapes(torch.stack([op, -op], 1), ("opening", "width"))[60] == "E"  # narrow: rounded
    with pytest.raises(ValueError, match="opening"):
        trajectory_shapes(torch.zeros(5, 1), ("protrusion",))


# --- the command line with a model ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo_wav(tmp_path_factory):
    from torchlip.corpus import open_corpus

    a = open_corpus("demo")["vtl0141"].load_audio()
    path = tmp_path_factory.mktemp("audio") / "vtl0141.wav"
    sf.write(path, a.waveform[0].numpy(), a.sample_rate)
    return path


@needs_ref
@pytest.mark.parametrize("fmt, ext, golden", [("rhubarb-tsv", "tsv", "out.tsv"), ("rhubarb-json", "json", "out.json"),
                                              ("rhubarb-xml", "xml", "out.xml"), ("moho-dat", "dat", "out.dat")])
@pytest.mark.slow
def test_model_cues_have_rhubarbs_format(hmm_model, demo_wav, tmp_path, capsys, fmt, ext, golden):
    out = tmp_path / f"cues.{ext}"
    assert main(["animate", "--model", str(hmm_model), "--audio", str(demo_wav), "--out", str(out), "--format", fmt]) == 0
    assert "from the recognised units" in capsys.readouterr().out
    text, ref = out.read_text(), (REF / golden).read_text()
    if fmt == "rhubarb-tsv":
        lines = text.splitlines()
        assert all(re.fullmatch(r"\d+\.\d\d\t[A-HX]", l) for l in lines) and lines[-1].endswith("\tX")
    if fmt == "moho-dat":
        assert text.splitlines()[0] == "MohoSwitch1" and all(re.fullmatch(r"\d+ [A-HX]", l) for l in text.splitlines()[1:])
        frames = [int(l.split()[0]) for l in text.splitlines()[1:]]
        assert frames[0] == 1 and frames == sorted(set(frames))
        return
    # the same layout as Rhubarb's own file, line for line apart from the cue count
    body = lambda s: [l for l in _layout(s).splitlines()]
    t, r = body(text), body(ref)
    cue_line = {"tsv": "T\tS", "json": '    { "start": T, "end": T, "value": "S" },',
                "xml": '    <mouthCue start="T" end="T">S</mouthCue>'}[ext]
    strip = lambda ls: [l for l in ls if l != cue_line]
    assert strip(t) == strip(r)
    duration = sf.info(str(demo_wav)).duration
    if ext != "tsv":
        cues, meta = read_rhubarb(out)
        assert meta["duration"] == int(duration * 100) / 100 and meta["soundFile"] == str(demo_wav.resolve())
        assert cues[0].start == 0 and cues[-1].end == int(duration * 100)
        assert all(a.end == b.start and a.shape != b.shape for a, b in zip(cues, cues[1:]))
        assert format_rhubarb(cues, int(duration * 100), ext, sound_file=str(demo_wav.resolve())) == text


@pytest.mark.slow
def test_model_cues_without_extended_shapes(hmm_model, demo_wav, tmp_path):
    out = tmp_path / "cues.tsv"
    assert main(["animate", "--model", str(hmm_model), "--audio", str(demo_wav), "--out", str(out),
                 "--extended-shapes", ""]) == 0
    units, _ = read_units(out)
    assert {u[2] for u in units} <= set("ABCDEF") and out.read_text().splitlines()[-1].endswith("\tA")


@pytest.mark.slow
def test_model_cues_need_audio_and_a_model(hmm_model, tmp_path, capsys):
    assert main(["animate", "--model", str(hmm_model), "--out", str(tmp_path / "c.tsv")]) == 2
    assert "--audio is required" in capsys.readouterr().err
    assert main(["animate", "--model", str(tmp_path / "none"), "--audio", "x.wav", "--out", str(tmp_path / "c.tsv")]) == 2
    assert "no trained model" in capsys.readouterr().err


@pytest.mark.slow
def test_a_transcript_needs_a_recogniser_that_aligns(hmm_model, demo_wav, tmp_path, capsys):
    text = tmp_path / "dialog.txt"
    text.write_text("hello")
    assert main(["animate", "--model", str(hmm_model), "--audio", str(demo_wav), "--out", str(tmp_path / "c.json"),
                 "--recognizer", "hmm", "--text", str(text)]) == 2
    assert "takes no transcript" in capsys.readouterr().err


@needs_ps
@pytest.mark.parametrize("fmt", ["rhubarb-json", "csv"])
@pytest.mark.slow
def test_a_transcript_that_cannot_be_aligned_is_one_line(hmm_model, demo_wav, tmp_path, capsys, fmt):
    """96 words for 1.5 s of speech: pocketsphinx finds no alignment and recognises the phones instead; the
    command says so in one line naming the transcript (no UserWarning with its source line) and still writes."""
    import warnings

    from torchlip.recognition import TranscriptNotAligned

    text = tmp_path / "dialog.txt"
    text.write_text(" ".join(["the birch canoe slid on the smooth planks"] * 12) + "\n")
    out = tmp_path / ("c.json" if fmt == "rhubarb-json" else "c.csv")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["animate", "--model", str(hmm_model), "--audio", str(demo_wav), "--out", str(out),
                     "--recognizer", "pocketsphinx", "--text", str(text)]) == 0
    assert not [w for w in caught if issubclass(w.category, TranscriptNotAligned) or "align" in str(w.message)]
    err = capsys.readouterr().err
    duration = sf.info(str(demo_wav)).duration
    assert err.strip().splitlines() == [
        f"torchlip animate: {text}: the transcript could not be aligned (pocketsphinx found no alignment of its 96 "
        f"words to the {duration:.2f} s of speech); recognised the phones of {demo_wav} without it"]
    assert out.is_file()


@needs_ps
@needs_haskins
@pytest.mark.parametrize("with_text", [False, True])
@pytest.mark.slow
def test_pocketsphinx_cues_close_over_real_bilabials(hmm_model, tmp_path, capsys, with_text):
    from torchlip.corpus import open_corpus

    utt = open_corpus(HASKINS)[1]
    a = utt.load_audio()
    wav = tmp_path / "m01.wav"
    sf.write(wav, a.waveform[0].numpy(), a.sample_rate)
    args = ["animate", "--model", str(hmm_model), "--audio", str(wav), "--out", str(tmp_path / "m01.json"),
            "--recognizer", "pocketsphinx"]
    if with_text:
        (tmp_path / "dialog.txt").write_text("The birch canoe slid on the smooth planks.\n")
        args += ["--text", str(tmp_path / "dialog.txt")]
    assert main(args) == 0
    assert "from the recognised phones" in capsys.readouterr().out
    cues, _ = read_rhubarb(tmp_path / "m01.json")
    bil = [s for s in utt.load_labels() if s.label in ("B", "M", "P")]
    over = [b for b in bil if any(c.shape == "A" and c.start / 100 < b.end + 0.05 and c.end / 100 > b.start - 0.05
                                  for c in cues)]
    assert len(over) == 3 if with_text else len(over) >= 1
    assert cues[0].shape == "X" and cues[-1].shape == "X"  # silence at both ends
