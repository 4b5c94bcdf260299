"""Rhubarb Lip Sync exports: byte-for-byte against Rhubarb 1.14's real output, and the cue rules."""

from pathlib import Path

import pytest

from torchlip.animation.rhubarb import Cue, format_rhubarb, read_rhubarb, read_units, units_to_cues
from torchlip.cli import main

REF = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "rhubarb-1.14"
needs_ref = pytest.mark.skipif(not REF.is_dir(), reason="Rhubarb reference outputs (../shared/reference) not present")
SOUND = "/data/jw11_tp005.wav"  # as recorded in the reference files


def cues_of(name, extended="GHX"):
    units, duration = read_units(REF / name)
    return units_to_cues(units, duration, extended_shapes=extended, phone_set=None)


@needs_ref
@pytest.mark.parametrize(
    "source, fmt, golden, kw",
    [
        ("out.json", "json", "out.json", {}),
        ("out.json", "xml", "out.xml", {}),
        ("out.json", "tsv", "out.tsv", {}),
        ("out.json", "tsv", "out_extGHX.tsv", {}),
        ("out.json", "dat", "out.dat", {}),
        ("out.json", "dat", "out_prestonblair.dat", {"preston_blair": True}),
        ("out.json", "json", "out_machineReadable.json", {}),
        ("out_extNone.json", "json", "out_extNone.json", {"extended_shapes": ""}),
        ("out_extNone.json", "tsv", "out_extNone.tsv", {"extended_shapes": ""}),
        ("out_phonetic.json", "json", "out_phonetic.json", {}),
        ("out_phonetic.json", "tsv", "out_phonetic.tsv", {}),
    ],
)
def test_same_cues_give_rhubarbs_bytes(source, fmt, golden, kw):
    cues, dur = cues_of(source, kw.get("extended_shapes", "GHX"))
    text = format_rhubarb(cues, dur, fmt, sound_file=SOUND, **kw)
    assert text == (REF / golden).read_text()


@needs_ref
def test_readers_agree_across_rhubarb_formats():
    j, meta = read_rhubarb(REF / "out.json")
    x, xmeta = read_rhubarb(REF / "out.xml")
    units, duration = read_units(REF / "out.tsv")
    assert j == x and meta == xmeta == {"soundFile": SOUND, "duration": 5.02}
    assert [(c.start, c.end, c.shape) for c in j] == [(round(s * 100), round(e * 100), v) for s, e, v in units]
    assert duration == 5.02
    # contiguous cues from 0 to the duration, as Rhubarb writes them
    assert j[0].start == 0 and j[-1].end == 502 and all(a.end == b.start for a, b in zip(j, j[1:]))


@needs_ref
@pytest.mark.parametrize("fmt, golden, extra", [("rhubarb-tsv", "out.tsv", []), ("moho-dat", "out.dat", []),
                                                ("moho-dat", "out_prestonblair.dat", ["--dat-use-preston-blair"])])
def test_cli_reproduces_rhubarb_files(tmp_path, fmt, golden, extra):
    out = tmp_path / "cues.txt"
    assert main(["animate", "--units", str(REF / "out.json"), "--out", str(out), "--format", fmt, *extra]) == 0
    assert out.read_text() == (REF / golden).read_text()


def test_units_to_cues_rules():
    units = [(0.104, 0.30, "A"), (0.30, 0.52, "D"), (0.52, 0.61, "wide"), (0.80, 0.9049, "G"), (0.9049, 1.0, "H")]
    cues, dur = units_to_cues(units, duration=1.2349, mapping={"wide": "D"}, phone_set=None)
    assert dur == 123  # rounded down
    assert cues == [
        Cue(0, 10, "X"),  # before the first unit
        Cue(10, 30, "A"),
        Cue(30, 61, "D"),  # D and "wide" (mapped to D) merge
        Cue(61, 80, "X"),  # gap
        Cue(80, 90, "G"),
        Cue(90, 100, "H"),
        Cue(100, 123, "X"),  # until the audio ends
    ]
    basic, _ = units_to_cues(units, duration=1.2349, mapping={"wide": "D"}, extended_shapes="", phone_set=None)
    assert [c.shape for c in basic] == ["A", "D", "A", "C", "A"]  # X, G -> A; H -> C; A neighbours merge
    assert basic[0] == Cue(0, 30, "A")
    with pytest.raises(ValueError, match=r"no mouth shape.*'zz'"):
        units_to_cues([(0, 1, "zz")], where="x.lab", phone_set=None)
    with pytest.raises(ValueError, match="GHX"):
        units_to_cues([(0, 1, "A")], extended_shapes="Q")


def test_phone_labels_map_through_the_phone_set():
    pytest.importorskip("torchlip.units")
    units = [(0.0, 0.1, "sil"), (0.1, 0.2, "M"), (0.2, 0.4, "AA1"), (0.4, 0.5, "F"), (0.5, 0.6, "UW1")]
    cues, _ = units_to_cues(units)
    assert [c.shape for c in cues] == ["X", "A", "D", "G", "F"]
    with pytest.raises(ValueError, match=r"'qq'"):
        units_to_cues([(0, 1, "qq")])


def test_dat_drops_cues_on_the_same_frame_and_bumps_the_end():
    cues = [Cue(0, 2, "X"), Cue(2, 10, "B"), Cue(10, 12, "C")]
    # 24 fps: frames 1, 1 (dropped), 3; end 1 + floor(2.88) = 3 == last -> 4
    assert format_rhubarb(cues, 12, "dat") == "MohoSwitch1\n1 X\n3 C\n4 X\n"
    assert format_rhubarb(cues, 12, "dat", dat_fps=100).splitlines()[1:] == ["1 X", "3 B", "11 C", "13 X"]
    with pytest.raises(ValueError, match="24..100"):
        format_rhubarb(cues, 12, "dat", dat_fps=10)
    assert format_rhubarb([], 0, "json").endswith('"mouthCues": [\n  ]\n}\n')


def test_read_units_seconds_htk_and_errors(tmp_path):
    sec = tmp_path / "a.lab"
    sec.write_text("0 0.752 sil\n0.752 0.920 s\n")
    assert read_units(sec) == ([(0.0, 0.752, "sil"), (0.752, 0.92, "s")], None)
    htk = tmp_path / "b.lab"
    htk.write_text("0 7520000 sil\n7520000 9200000 m -12.5\n")
    units, _ = read_units(htk)
    assert [u[2] for u in units] == ["sil", "m"]
    assert [u[:2] for u in units] == [pytest.approx((0.0, 0.752)), pytest.approx((0.752, 0.92))]
    bad = tmp_path / "c.lab"
    bad.write_text("0\n")
    with pytest.raises(ValueError, match=r"c.lab:1"):
        read_units(bad)
    bad.write_text("1.0 0.5 m\n")
    with pytest.raises(ValueError, match="ends before"):
        read_units(bad)
    with pytest.raises(FileNotFoundError, match="nope.lab"):
        read_units(tmp_path / "nope.lab")


@needs_ref
def test_cli_json_takes_duration_and_sound_file_from_the_audio(tmp_path):
    wav = REF.parents[1] / "data" / "xrmb" / "jw11_tp005.wav"
    if not wav.is_file():
        pytest.skip("the XRMB recording is not in ../shared/data")
    out = tmp_path / "cues.json"
    assert main(["animate", "--units", str(REF / "out.json"), "--audio", str(wav), "--out", str(out)]) == 0
    got = out.read_text().replace(json_string(str(wav.resolve())), json_string(SOUND))
    assert got == (REF / "out.json").read_text()  # 5.024 s of audio -> "duration": 5.02
    out_xml = tmp_path / "cues.xml"
    assert main(["animate", "--units", str(REF / "out.tsv"), "--audio", str(wav), "--out", str(out_xml)]) == 0
    assert out_xml.read_text().replace(str(wav.resolve()), SOUND) == (REF / "out.xml").read_text()


def json_string(s):
    import json

    return json.dumps(s)
