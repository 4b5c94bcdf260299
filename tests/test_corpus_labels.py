import pytest

from torchlip.corpus import (
    LabelError,
    Segment,
    frame_labels,
    merge_segments,
    read_lab,
    read_textgrid,
    segments_from_frames,
    write_htk_lab,
    write_textgrid,
)
from torchlip.corpus.labels import unit_frames

SEGS = [Segment(0.0, 0.25, "sil"), Segment(0.25, 0.3125, "p"), Segment(0.3125, 0.5, "aa"), Segment(0.5, 0.71, "sil")]


def test_htk_lab_round_trip_in_100ns_units(tmp_path):
    p = tmp_path / "a.lab"
    write_htk_lab(p, SEGS)
    lines = p.read_text().splitlines()
    assert lines[1] == "2500000 3125000 p"
    back = read_lab(p)
    assert [s.label for s in back] == [s.label for s in SEGS]
    for a, b in zip(back, SEGS):
        assert abs(a.start - b.start) < 1e-7 and abs(a.end - b.end) < 1e-7
    assert read_lab(p, units="htk") == back


def test_seconds_lab_and_units(tmp_path):
    p = tmp_path / "m.lab"
    p.write_text("0 0.25 sil\n0.25 0.28 breath\n\n0.28 0.35 sil\n")
    s = read_lab(p)
    assert s == [Segment(0.0, 0.25, "sil"), Segment(0.25, 0.28, "breath"), Segment(0.28, 0.35, "sil")]
    # small integer times are seconds, large ones HTK units
    q = tmp_path / "i.lab"
    q.write_text("0 1 sil\n1 2 a\n")
    assert read_lab(q)[1] == Segment(1.0, 2.0, "a")
    assert read_lab(q, units="htk")[1].end == pytest.approx(2e-7)


def test_bad_label_files_name_file_and_line(tmp_path):
    p = tmp_path / "bad.lab"
    p.write_text("0 100 a\nxx yy\n")
    with pytest.raises(LabelError, match=r"bad\.lab:2"):
        read_lab(p)
    p.write_text("0 100 a\n50 10 b\n")
    with pytest.raises(LabelError, match="ends before it starts"):
        read_lab(p)
    with pytest.raises(LabelError, match="white space"):
        write_htk_lab(tmp_path / "w.lab", [Segment(0, 1, "a b")])
    assert not (tmp_path / "w.lab").exists()


def test_textgrid_round_trip(tmp_path):
    pytest.importorskip("textgrid", reason="textgrid (optional dependency) not installed")
    p = tmp_path / "a.TextGrid"
    write_textgrid(p, SEGS)
    back = read_textgrid(p)
    assert [s.label for s in back] == [s.label for s in SEGS]
    assert all(abs(a.start - b.start) < 1e-9 and abs(a.end - b.end) < 1e-9 for a, b in zip(back, SEGS))
    with pytest.raises(LabelError, match="no interval tier named"):
        read_textgrid(p, tier="words")


def test_frame_labels_and_back():
    f = frame_labels(SEGS, 71, 0.01)
    assert f[0] == "sil" and f[24] == "sil" and f[25] == "p" and f[31] == "p" and f[32] == "aa" and f[70] == "sil"
    segs = segments_from_frames(f, 0.01)
    assert [s.label for s in segs] == ["sil", "p", "aa", "sil"]
    assert segs[1].start == pytest.approx(0.25) and segs[1].end == pytest.approx(0.32)


def test_merge_segments_joins_equal_neighbours():
    segs = [Segment(0, 0.1, "sil"), Segment(0.1, 0.2, "p"), Segment(0.2, 0.3, "p"), Segment(0.3, 0.4, "sil"),
            Segment(0.4, 0.5, "p")]
    merged = merge_segments(segs)
    assert merged == [Segment(0.0, 0.1, "sil"), Segment(0.1, 0.3, "p"), Segment(0.3, 0.4, "sil"),
                      Segment(0.4, 0.5, "p")]
    assert all(type(s.start) is float and type(s.end) is float and type(s.label) is str for s in merged)
    assert merge_segments([]) == []
    assert merge_segments(SEGS) == SEGS


def test_unit_frames_round_inner_boundaries_and_cover_the_grid():
    assert unit_frames(SEGS, 71, 0.01) == [(0, 25), (25, 31), (31, 50), (50, 71)]
    assert unit_frames(SEGS, 40, 0.01) == [(0, 25), (25, 31), (31, 40), (40, 40)]
    assert unit_frames([], 10, 0.01) == []
