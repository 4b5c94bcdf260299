"""Weights for engines (torchlip.animation.engine_formats, torchlip animate --format ...): each file parsed the
way its consumer reads it, against the consumer's documented layout committed here as the oracle."""

import csv
import errno
import json
import os
import re
import tempfile

import pytest
import torch

from torchlip.animation.blendshapes import ARKIT_NAMES
from torchlip.animation.engine_formats import engine_text, livelink_timecode
from torchlip.cli import main
from torchlip.corpus.labels import Segment

# The header of a Live Link Face take exported by the app (the CSV of a recorded take, e.g. anim/S07-001.csv of
# alexdjulin/LiveLinkFace-CSV-Retarget-For-Motionbuilder, the same header other importers hard-code); its rows
# start "12:27:47:47.169,61,...": HH:MM:SS:FF.subframe, BlendShapeCount 61.
LIVELINK_HEADER = (
    "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,EyeLookUpLeft,EyeSquintLeft,"
    "EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,EyeLookOutRight,EyeLookUpRight,EyeSquintRight,"
    "EyeWideRight,JawForward,JawRight,JawLeft,JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthRight,MouthLeft,"
    "MouthSmileLeft,MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,MouthDimpleRight,MouthStretchLeft,"
    "MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,MouthShrugUpper,MouthPressLeft,MouthPressRight,"
    "MouthLowerDownLeft,MouthLowerDownRight,MouthUpperUpLeft,MouthUpperUpRight,BrowDownLeft,BrowDownRight,BrowInnerUp,"
    "BrowOuterUpLeft,BrowOuterUpRight,CheekPuff,CheekSquintLeft,CheekSquintRight,NoseSneerLeft,NoseSneerRight,"
    "TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll"
).split(",")
# Azure's "facial positions" table (how-to-speech-synthesis-viseme): the order of a BlendShapes frame's 55 values.
AZURE_55 = list(ARKIT_NAMES) + ["headRoll", "leftEyeRoll", "rightEyeRoll"]
# Audio2Face's blendshape JSON export, as its importers read it (weightMat[frame][pose] of facsNames[pose]).
A2F_KEYS = {"exportFps", "trackPath", "numPoses", "numFrames", "facsNames", "weightMat"}

NAMES = ("opening", "protrusion")
CAL = {"opening": {"closed": 0.4, "rest": 7.0, "open": 9.9}, "protrusion": {"closed": -0.8, "rest": 0.9, "open": 8.1}}


def trajectory(T=100):
    """At 100 frames/s: open, a closure at 0.40-0.50 s, open again, rounded at the end."""
    op = torch.full((T,), 8.0, dtype=torch.float64)
    op[40:50] = 0.4
    pr = torch.full((T,), 0.9, dtype=torch.float64)
    pr[80:] = 8.0
    return torch.stack([op, pr], 1)


PHONES = [Segment(0.0, 0.4, "AA1"), Segment(0.4, 0.5, "M"), Segment(0.5, 0.8, "IY1"), Segment(0.8, 1.0, "UW1")]


def text(fmt, fps=30.0, **kw):
    return engine_text(fmt, trajectory(), NAMES, 100.0, fps, CAL, PHONES, **kw)[0]


@pytest.mark.parametrize("fps", [30.0, 60.0])
def test_livelink_csv_reads_like_a_live_link_face_take(fps):
    rows = list(csv.reader(text("livelink-csv", fps).splitlines()))
    assert rows[0] == LIVELINK_HEADER and len(rows[0]) == 63
    body = rows[1:]
    assert len(body) == int(0.99 * fps) + 1
    rate = round(fps)
    for k, row in enumerate(body):
        m = re.fullmatch(r"(\d\d):(\d\d):(\d\d):(\d\d)\.(\d\d\d)", row[0])
        assert m, row[0]
        h, mi, s, ff, sub = (int(g) for g in m.groups())
        assert ff < rate and (h * 3600 + mi * 60 + s) * rate + ff + sub / 1000 == pytest.approx(k * rate / fps)
        assert row[1] == "61" and len(row) == 63 and all(0.0 <= float(v) <= 1.0 for v in row[2:54])
        assert all(float(v) == 0.0 for v in row[54:])  # head and eyes still
    col = {n: i for i, n in enumerate(LIVELINK_HEADER)}
    closed, open_ = body[int(0.45 * fps)], body[int(0.2 * fps)]
    assert float(closed[col["MouthClose"]]) > 0 and float(closed[col["MouthPressLeft"]]) > 0.3
    assert float(open_[col["JawOpen"]]) > float(closed[col["JawOpen"]]) and float(open_[col["MouthClose"]]) == 0
    assert float(body[-1][col["MouthPucker"]]) > 0  # rounded at the end
    assert livelink_timecode(3723 * 60 + 7, 60.0) == "01:02:03:07.000" and livelink_timecode(1, 29.97)[:8] == "00:00:00"


def test_azure_json_reads_like_speech_sdk_viseme_events():
    events = json.loads(text("azure-json", 30.0))  # 60 fps whatever fps is asked for: Azure's frames
    assert all(set(e) == {"AudioOffset", "VisemeId", "Animation"} for e in events)
    frames, last = [], -1
    for e in events:
        anim = json.loads(e["Animation"])  # the SDK hands Animation over as JSON text
        assert set(anim) == {"FrameIndex", "BlendShapes"} and anim["FrameIndex"] == len(frames)
        assert isinstance(e["AudioOffset"], int) and e["AudioOffset"] > last and 0 <= e["VisemeId"] <= 21
        assert e["AudioOffset"] == round(anim["FrameIndex"] / 60 * 1e7)  # ticks of 100 ns
        last = e["AudioOffset"]
        frames += anim["BlendShapes"]
    assert len(frames) == 60  # 0.99 s at 60 fps
    assert all(len(f) == 55 and all(0.0 <= v <= 1.0 for v in f) for f in frames)
    jaw, close = AZURE_55.index("jawOpen"), AZURE_55.index("mouthClose")
    assert frames[27][close] > 0 and frames[27][close] == pytest.approx(frames[27][jaw]) and frames[12][close] == 0
    assert all(f[52:] == [0.0, 0.0, 0.0] for f in frames)
    # the viseme ids at their offsets: aa (2) then the closed M (21), IY (6), UW (7)
    ids = [(round(e["AudioOffset"] / 1e7, 2), e["VisemeId"]) for e in events]
    assert [i for _, i in ids] == [2, 21, 6, 7] and ids[1][0] == pytest.approx(0.4, abs=0.02)


def test_arkit_json_reads_like_an_audio2face_export():
    d = json.loads(text("arkit-json", 60.0, sound_file="a.wav"))
    assert set(d) == A2F_KEYS and d["exportFps"] == 60 and d["trackPath"] == "a.wav"
    assert d["facsNames"] == list(ARKIT_NAMES) and d["numPoses"] == 52
    assert d["numFrames"] == len(d["weightMat"]) == 60 and all(len(r) == d["numPoses"] for r in d["weightMat"])
    jaw = d["facsNames"].index("jawOpen")
    assert d["weightMat"][10][jaw] > d["weightMat"][27][jaw]


def test_arkit_and_viseme_csvs_and_jsons():
    rows = list(csv.DictReader(text("arkit-csv").splitlines()))
    assert list(rows[0]) == ["frame", "time", *ARKIT_NAMES] and float(rows[3]["time"]) == pytest.approx(0.1)
    vis = list(csv.DictReader(text("visemes-csv").splitlines()))
    assert list(vis[0])[2:] == "sil PP FF TH DD kk CH SS nn RR aa E ih oh ou".split()
    top = lambda r: max(list(r)[2:], key=lambda k: float(r[k]))  # noqa: E731
    assert top(vis[13]) == "PP" and top(vis[5]) == "aa" and top(vis[20]) == "ih" and top(vis[28]) == "ou"
    d = json.loads(text("visemes-json", duration=1.0, sound_file="a.wav"))
    assert d["metadata"] == {"soundFile": "a.wav", "duration": 1.0, "fps": 30}
    assert d["morphTargets"][1] == "viseme_PP" and len(d["weights"]) == 30 and len(d["weights"][0]) == 15
    v = json.loads(text("vrm-json", duration=1.0))
    assert v["expressions"] == ["aa", "ih", "ou", "ee", "oh"] and v["metadata"]["vrm"] == "1.0"
    assert max(range(5), key=lambda i: v["weights"][5][i]) == 0 and sum(v["weights"][13]) < 0.05  # aa; closed
    assert json.loads(text("vrm-json", vrm="0.x"))["expressions"] == ["A", "I", "U", "E", "O"]


def test_cli_writes_engine_formats_from_a_trajectory(tmp_path, capsys, monkeypatch):
    traj = tmp_path / "t.csv"
    x = trajectory()
    traj.write_text("time,opening,protrusion\n" + "".join(f"{i / 100},{a},{b}\n" for i, (a, b) in enumerate(x.tolist())))
    out = tmp_path / "take.csv"
    assert main(["animate", "--trajectory", str(traj), "--out", str(out), "--format", "livelink-csv", "--fps", "60"]) == 0
    assert "60 fps" in capsys.readouterr().out
    assert out.read_text().splitlines()[0].split(",") == LIVELINK_HEADER
    assert main(["animate", "--trajectory", str(traj), "--out", str(tmp_path / "a.json"), "--format", "azure-json",
                 "--fps", "30"]) == 2
    assert "60 fps" in capsys.readouterr().err and not (tmp_path / "a.json").exists()
    assert main(["animate", "--trajectory", str(traj), "--out", str(tmp_path / "v.json"), "--format", "vrm-json",
                 "--fps", "0"]) == 2
    ro = tmp_path / "ro"  # a folder that refuses new files as a read-only file system does (EROFS)
    ro.mkdir()
    real = tempfile.mkstemp

    def refuse(*args, dir=None, **kwargs):
        if dir is not None and os.path.abspath(dir) == os.path.abspath(ro):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.path.join(str(dir), "tmp"))
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    assert main(["animate", "--trajectory", str(traj), "--out", str(ro / "v.json"), "--format", "vrm-json"]) == 2
    assert "cannot write (read-only file system)" in capsys.readouterr().err and not list(ro.iterdir())
    with pytest.raises(SystemExit):
        main(["animate", "--trajectory", str(traj), "--out", str(tmp_path / "x.json"), "--format", "arkit-yaml"])
