"""evaluate.py: reports from (reference, synthesis) pairs, the --model path with a model that replays the
recorded motion (exact scores known), --data, errors, --compare."""

import csv
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from torchlip.corpus import open_corpus
from torchlip.corpus.labels import Segment
from torchlip.evaluation import EvaluationError, UtterancePair, align_pair, compare_reports, evaluate_pairs, write_report
from torchlip.evaluation.cli import main
from torchlip.metrics import closure_events, closure_thresholds

from fixture_models import REPO, TEST_IDS, make_model, pair, square  # the replaying model kind; the trained fixtures: conftest
REPORT_KEYS = {"closure_score", "closure_precision", "closure_recall", "closure_f1", "rmse", "correlation",
               "dynamic_range_ratio", "n_utterances", "closure_by_tolerance", "recognition", "model"}


# --- pure report computation -----------------------------------------------------------------------------


def test_closure_counts_are_pooled_over_utterances():
    a = pair("a", [10, 40, 70], [11, 43, 90])  # ±2: 1 of 3 matched; 3 synthesised
    b = pair("b", [20], [21, 60], seed=1)  # ±2: 1 of 1; 2 synthesised
    ev = evaluate_pairs([a, b], tolerance=2)
    s = ev["summary"]
    assert s["closure_counts"] == {"reference_closings": 4, "synthesised_closings": 5, "matched": 2}
    assert s["closure_score"] == 50.0  # 100 * 2 / 4, not the mean of 33.3 and 100
    assert s["closure_recall"] == 0.5 and s["closure_precision"] == pytest.approx(0.4)
    assert s["closure_f1"] == pytest.approx(2 * 2 / 9)
    by = s["closure_by_tolerance"]
    assert sorted(map(int, by)) == list(range(9))
    assert [by[str(t)]["matched"] for t in range(9)] == [0, 2, 2, 3, 3, 3, 3, 3, 3]
    assert by["3"]["score"] == 75.0
    rows = {r["utterance"]: r for r in ev["utterances"]}
    assert (rows["a"]["matched"], rows["a"]["closure_score"]) == (1, pytest.approx(100 / 3))
    assert (rows["b"]["matched"], rows["b"]["closure_score"]) == (1, 100.0)
    # another tolerance: the main keys follow it
    assert evaluate_pairs([a, b], tolerance=3)["summary"]["closure_score"] == 75.0


def test_trajectory_measures_pool_all_valid_frames():
    a = pair("a", [10, 40], [12, 40], seed=2)
    valid = torch.ones(100, dtype=torch.bool)
    valid[80:] = False
    b = pair("b", [30], [31], seed=3, valid=valid)
    s = evaluate_pairs([a, b])["summary"]
    R = np.concatenate([a.reference.numpy(), b.reference[:80].numpy()])
    S = np.concatenate([a.synthesised.numpy(), b.synthesised[:80].numpy()])
    for k, n in enumerate(("opening", "protrusion")):
        assert s["rmse"][n] == pytest.approx(np.sqrt(((R[:, k] - S[:, k]) ** 2).mean()))
        assert s["correlation"][n] == pytest.approx(np.corrcoef(R[:, k], S[:, k])[0, 1])
        assert s["dynamic_range_ratio"][n] == pytest.approx(S[:, k].std(ddof=1) / R[:, k].std(ddof=1))
        per = [np.sqrt(((x.reference[: m, k] - x.synthesised[: m, k]) ** 2).mean().item()) for x, m in ((a, 100), (b, 80))]
        assert s["per_utterance_mean"]["rmse"][n] == pytest.approx(np.mean(per))
    assert (s["n_frames"], s["n_valid_frames"]) == (200, 180)


def test_recognition_is_pooled_and_absent_without_units():
    u = lambda *labels: [Segment(i * 0.1, (i + 1) * 0.1, l) for i, l in enumerate(labels)]
    a = pair("a", [10], [10], reference_units=u("sil", "closed", "open"), recognized_units=u("sil", "open"))
    b = pair("b", [10], [10], reference_units=u("open"), recognized_units=u("open", "closed"))
    rec = evaluate_pairs([a, b])["summary"]["recognition"]
    # a: H=2, D=1; b: H=1, I=1 -> N=4, %Corr = 75, %Acc = 50
    assert (rec["hits"], rec["deletions"], rec["substitutions"], rec["insertions"], rec["n"]) == (3, 1, 0, 1, 4)
    assert (rec["correct"], rec["accuracy"]) == (75.0, 50.0)
    s = evaluate_pairs([pair("c", [10], [10])])["summary"]
    assert s["recognition"] is None and s["recognition_unavailable"] == "the reference has no unit labels"


def test_align_pair_truncates_one_frame_and_refuses_more():
    ref = torch.arange(30.0).reshape(10, 3)
    names = ("opening", "width", "protrusion")
    p = align_pair("u", ref, names, torch.zeros(9, 2), ("protrusion", "opening"), 100.0)
    assert p.names == ("protrusion", "opening") and p.n_frames == 9
    assert torch.equal(p.reference, ref[:9, [2, 0]].double())
    with pytest.raises(EvaluationError, match="u: the synthesis has 8 frames, the reference 10"):
        align_pair("u", ref, names, torch.zeros(8, 2), ("protrusion", "opening"), 100.0)
    with pytest.raises(EvaluationError, match="lip features"):
        align_pair("u", ref, names, torch.zeros(10, 1), ("rounding",), 100.0)


def test_write_report_files_and_keys(tmp_path):
    pairs = [pair("a", [10, 40, 70], [11, 43, 90],
                  reference_units=[Segment(0, 0.5, "closed"), Segment(0.5, 1.0, "open")],
                  recognized_units=[Segment(0, 1.0, "open")]),
             pair("b", [20], [21, 60], seed=1)]
    ev = evaluate_pairs(pairs)
    out = write_report(tmp_path / "rep", ev, pairs, {"name": "m", "kind": "hmm"}, "hand-made", n_figures=1)
    files = sorted(p.name for p in out.iterdir())
    assert files == ["closure_vs_tolerance.png", "report.json", "report.md", "utterance_a.png", "utterances.csv"]
    report = json.loads((out / "report.json").read_text())
    assert REPORT_KEYS <= set(report)
    assert report["n_utterances"] == 2 and report["closure_score"] == 50.0
    assert set(report["rmse"]) == {"opening", "protrusion"}
    assert report["figures"] == ["closure_vs_tolerance.png", "utterance_a.png"]
    rows = list(csv.DictReader((out / "utterances.csv").open()))
    assert [r["utterance"] for r in rows] == ["a", "b"] and rows[1]["matched"] == "1"
    assert rows[1]["units_corr"] == ""  # no units for b: an empty cell, not 'nan'
    md = (out / "report.md").read_text()
    assert "| 50.0 | 0.400 | 0.500 |" in md and "![utterance_a](utterance_a.png)" in md and "| ±8 |" in md
    from PIL import Image

    for f in ("closure_vs_tolerance.png", "utterance_a.png"):
        with Image.open(out / f) as im:
            assert im.format == "PNG" and im.size[0] >= 400
            assert np.asarray(im.convert("L")).std() > 5  # something is drawn


def test_a_failed_report_leaves_the_old_one(tmp_path, monkeypatch):
    pairs = [pair("a", [10], [10])]
    ev = evaluate_pairs(pairs)
    out = write_report(tmp_path / "rep", ev, pairs)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    import torchlip.evaluation.figures as figures

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(figures, "plot_utterance", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_report(tmp_path / "rep", ev, pairs)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]  # no temporary folder left behind


# --- the --model path ------------------------------------------------------------------------------------


@pytest.mark.slow
def test_replayed_motion_scores_perfectly(tmp_path, feature_cache, references):
    model = make_model(tmp_path / "replay", feature_cache)
    out = tmp_path / "report"
    assert main(["--model", str(model), "--out", str(out), "--no-progress"]) == 0
    r = json.loads((out / "report.json").read_text())
    assert r["n_utterances"] == 3 and r["model"]["name"] == "replay" and r["model"]["kind"] == "test-replay"
    n_closings = 0
    for f in references.values():
        op = f.lips[:, 0].double()
        n_closings += len(closure_events(op, closure_thresholds(op, valid=f.lips_valid)))
    assert n_closings > 0
    assert r["closure_counts"] == {"reference_closings": n_closings, "synthesised_closings": n_closings,
                                   "matched": n_closings}
    assert r["closure_score"] == 100.0 and r["closure_f1"] == 1.0
    assert r["rmse"] == {"opening": 0.0, "protrusion": 0.0}
    assert r["correlation"]["opening"] == pytest.approx(1.0) and r["dynamic_range_ratio"]["opening"] == pytest.approx(1.0)
    # the replayed units: '_' -> sil, every other phone -> open; the 2vis reference maps bilabials to closed
    rec = r["recognition"]
    assert rec["n_utterances"] == 3 and 0 < rec["correct"] < 100
    assert len(list(csv.DictReader((out / "utterances.csv").open()))) == 3
    assert len([f for f in r["figures"] if f.startswith("utterance_")]) == 3


def test_delayed_motion_scores_by_tolerance(tmp_path, feature_cache, references):
    model = make_model(tmp_path / "late", feature_cache, shift=3)
    out = tmp_path / "report"
    assert main(["--model", str(model), "--out", str(out), "--tolerance", "4", "--figures", "0", "--no-progress"]) == 0
    r = json.loads((out / "report.json").read_text())
    R = M = 0
    for f in references.values():
        op = f.lips[:, 0].double()
        ev = closure_events(op, closure_thresholds(op, valid=f.lips_valid)).tolist()
        R += len(ev)
        M += sum(e + 3 < len(op) for e in ev)
    by = r["closure_by_tolerance"]
    assert [by[str(t)]["matched"] for t in (0, 1, 2)] == [0, 0, 0]
    assert [by[str(t)]["matched"] for t in (3, 4, 8)] == [M, M, M]
    assert r["tolerance"] == 4 and r["closure_score"] == pytest.approx(100 * M / R)
    assert r["rmse"]["opening"] > 0 and r["figures"] == ["closure_vs_tolerance.png"]


def test_data_folder_and_default_report_dir(tmp_path, feature_cache, monkeypatch):
    demo = open_corpus("demo").root
    data = tmp_path / "mydata"
    for sub, ext in (("audio", "wav"), ("motion", "npy"), ("labels", "lab")):
        (data / sub).mkdir(parents=True)
        for u in ("vtl0042", "vtl0043"):
            shutil.copy(demo / sub / f"{u}.{ext}", data / sub)
    shutil.copy(demo / "corpus.json", data)
    model = make_model(tmp_path / "models" / "replay", feature_cache, test_ids=TEST_IDS)
    meta = json.loads((model / "model.json").read_text())
    meta["extra_ids"] = ["vtl0042", "vtl0043"]
    (model / "model.json").write_text(json.dumps(meta))
    monkeypatch.chdir(tmp_path)
    assert main(["--model", str(model), "--data", str(data), "--no-progress", "--figures", "1"]) == 0
    r = json.loads((tmp_path / "out/reports/replay/report.json").read_text())
    assert r["n_utterances"] == 2 and r["closure_score"] == 100.0
    assert r["data"] == f"{data} (2 utterances not used in training)"


def test_data_folder_with_training_utterances_scores_them_apart(tmp_path, feature_cache, capsys):
    demo = open_corpus("demo").root
    data = tmp_path / "mydata"
    ids = ("vtl0042", "vtl0043", "vtl0044")
    for sub, ext in (("audio", "wav"), ("motion", "npy"), ("labels", "lab")):
        (data / sub).mkdir(parents=True)
        for u in ids:
            shutil.copy(demo / sub / f"{u}.{ext}", data / sub)
    shutil.copy(demo / "corpus.json", data)
    model = make_model(tmp_path / "models" / "replay", feature_cache, test_ids=TEST_IDS)
    meta = json.loads((model / "model.json").read_text())
    meta["extra_ids"] = list(ids)
    meta["corpus"]["train_ids"] = ["vtl0042", "vtl0043"]  # the folder holds two of the training utterances
    (model / "model.json").write_text(json.dumps(meta))
    out = tmp_path / "rep"
    assert main(["--model", str(model), "--data", str(data), "--out", str(out), "--no-progress", "--figures", "0"]) == 0
    err = capsys.readouterr().err
    assert f"NOTE: 2 of the 3 utterances in {data} were used to train {model}; scoring only the other 1" in err
    r = json.loads((out / "report.json").read_text())
    assert r["n_utterances"] == 1 and "training_utterances" not in r
    assert r["data"] == f"{data} (1 utterances not used in training; 2 training utterances left out)"
    assert main(["--model", str(model), "--data", str(data), "--out", str(out), "--no-progress", "--figures", "0",
                 "--include-training"]) == 0
    r = json.loads((out / "report.json").read_text())
    assert r["n_utterances"] == 1 and r["training_utterances"]["n_utterances"] == 2
    assert "## Training utterances (scored apart)" in (out / "report.md").read_text()
    meta["corpus"]["train_ids"] = list(ids)
    (model / "model.json").write_text(json.dumps(meta))
    assert main(["--model", str(model), "--data", str(data), "--out", str(out), "--no-progress"]) == 2
    assert "every utterance was used to train" in capsys.readouterr().err


def test_errors_exit_2_and_write_nothing(tmp_path, feature_cache, capsys):
    out = tmp_path / "report"
    assert main(["--model", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "nope: no such model directory" in capsys.readouterr().err
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "model.json").write_text(json.dumps({"format": "something-else"}))
    assert main(["--model", str(foreign), "--out", str(out)]) == 2
    assert "not a torchlip model" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["--model", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "no model.json" in capsys.readouterr().err
    # a corpus folder without motion
    model = make_model(tmp_path / "replay", feature_cache)
    silent = tmp_path / "silent"
    (silent / "audio").mkdir(parents=True)
    shutil.copy(open_corpus("demo").root / "audio" / "vtl0130.wav", silent / "audio")
    assert main(["--model", str(model), "--data", str(silent), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{silent}: none of its 1 utterances has lip motion" in err
    assert main(["--model", str(model), "--data", str(tmp_path / "nodata"), "--out", str(out)]) == 2
    assert "nodata: no such data folder" in capsys.readouterr().err
    # an unknown test utterance
    bad = make_model(tmp_path / "bad", feature_cache, test_ids=["vtl9999"])
    assert main(["--model", str(bad), "--out", str(out), "--no-progress"]) == 2
    assert "vtl9999" in capsys.readouterr().err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad", "empty", "foreign", "replay", "silent"]


@pytest.mark.slow
def test_subprocess_refuses_a_missing_model(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--model", str(tmp_path / "none"),
                        "--out", str(tmp_path / "rep")], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and "evaluate.py: " in r.stderr and "no such model directory" in r.stderr
    assert not (tmp_path / "rep").exists()


# --- --compare -------------------------------------------------------------------------------------------


def test_compare_side_by_side(tmp_path, capsys):
    p1 = [pair("a", [10, 40], [10, 40])]
    p2 = [pair("a", [10, 40], [11, 60])]
    write_report(tmp_path / "good", evaluate_pairs(p1), p1, {"name": "good", "kind": "hmm", "inventory": "eVis"})
    write_report(tmp_path / "bad", evaluate_pairs(p2), p2, {"name": "bad", "kind": "neural"})
    assert main(["--compare", str(tmp_path / "good"), str(tmp_path / "bad"), "--out", str(tmp_path / "cmp.md")]) == 0
    table = capsys.readouterr().out
    assert (tmp_path / "cmp.md").read_text() == table
    lines = table.splitlines()
    assert lines[0] == "| measure | good | bad |"
    rows = {l.split(" | ")[0].lstrip("| "): l for l in lines[2:]}
    assert rows["closure score (%)"] == "| closure score (%) | 100.0 | 50.0 |"
    assert rows["kind"] == "| kind | hmm | neural |"
    assert rows["score at ±8 (%)"].endswith("| 100.0 | 50.0 |")
    assert rows["%Corr"] == "| %Corr | – | – |"
    assert "RMSE opening" in rows and "r protrusion" in rows
    assert main(["--compare", str(tmp_path / "good"), str(tmp_path / "missing")]) == 2
    assert "missing: no report.json" in capsys.readouterr().err
    write_report(tmp_path / "again", evaluate_pairs(p2), p2, {"name": "good"})
    head = compare_reports([str(tmp_path / "good"), str(tmp_path / "again")]).splitlines()[0]
    assert head == f"| measure | good ({tmp_path / 'good'}) | good ({tmp_path / 'again'}) |"


@pytest.mark.slow
def test_end_to_end_hmm_model(hmm_model, tmp_path):
    out = tmp_path / "report"
    r = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--model", str(hmm_model), "--out", str(out),
                        "--figures", "2"], capture_output=True, text=True, cwd=tmp_path, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "evaluate: 2/2 utt (100 %) in " in r.stderr and "\r" not in r.stderr  # stderr a pipe: plain progress
    assert f"wrote {out}: 2 utterances" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == ["closure_vs_tolerance.png", "report.json", "report.md",
                                                     "utterance_vtl0140.png", "utterance_vtl0141.png",
                                                     "utterances.csv"]
    rep = json.loads((out / "report.json").read_text())
    assert REPORT_KEYS <= set(rep)
    assert rep["n_utterances"] == 2 and rep["model"]["kind"] == "hmm" and rep["model"]["name"] == "tiny-hmm"
    assert set(rep["rmse"]) == set(rep["correlation"]) == set(rep["dynamic_range_ratio"]) == {"opening", "protrusion"}
    assert all(v > 0 for v in rep["rmse"].values())
    assert rep["closure_counts"]["reference_closings"] > 0
    assert 0 <= rep["closure_score"] <= 100 and {"1", "2", "4", "8"} <= set(rep["closure_by_tolerance"])
    scores = [rep["closure_by_tolerance"][str(t)]["score"] for t in range(9)]
    assert scores == sorted(scores)  # a wider window never matches fewer closings
    rec = rep["recognition"]  # the HMM system recognises units; the demo has phone labels
    assert rec["n_utterances"] == 2 and rec["n"] > 0 and rec["correct"] >= rec["accuracy"]
    rows = list(csv.DictReader((out / "utterances.csv").open()))
    assert [r["utterance"] for r in rows] == ["vtl0140", "vtl0141"]
    assert sum(int(r["reference_closings"]) for r in rows) == rep["closure_counts"]["reference_closings"]
    cmp = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--compare", str(out)], capture_output=True,
                         text=True, cwd=tmp_path, timeout=300)
    assert cmp.returncode == 0 and "| kind | hmm |" in cmp.stdout


def test_reference_units_follow_the_system_mapping():
    from torchlip.corpus.labels import phone_units
    from torchlip.evaluation.data import recognized_units
    from torchlip.units import get_phone_set, to_units

    labels = open_corpus("demo")["vtl0131"].load_labels()
    ps = get_phone_set("sampa-de")
    for inv in ("eVis", "2vis", "phone"):
        ours = phone_units(labels, inv, "sampa-de", "sil")
        assert all(a.label != b.label and a.end == b.start for a, b in zip(ours, ours[1:]))  # merged, contiguous
        units = to_units([s.label for s in labels], inv, "sampa-de")  # the inventory's map, phone by phone
        at = lambda t: next(u.label for u in ours if u.start <= t < u.end)  # noqa: E731
        for s, u in zip(labels, units):
            if s.end > s.start:
                assert at((s.start + s.end) / 2) == ("sil" if ps.lookup(s.label).is_silence else u), s
    assert phone_units(labels, "2vis", "sampa-de", "sil")[0].label == "sil"
    assert phone_units(labels, "2vis", "sampa-de", "")[0].label == "closed"  # the inventory's own silence
    segs = [Segment(0, 0.1, "sil"), Segment(0.1, 0.2, "sil-C_bilabial+V_open"), Segment(0.2, 0.3, "C_bilabial"),
            Segment(0.3, 0.4, "V_open")]
    assert recognized_units(segs) == [Segment(0, 0.1, "sil"), Segment(0.1, 0.3, "C_bilabial"), Segment(0.3, 0.4, "V_open")]


@pytest.mark.slow
def test_a_damaged_model_directory_exits_2(hmm_model, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(hmm_model, broken)
    for f in broken.glob("*.safetensors"):
        f.unlink()
    out = tmp_path / "report"
    assert main(["--model", str(broken), "--out", str(out), "--no-progress"]) == 2
    assert f"{broken}: cannot load the model" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_end_to_end_neural_model_and_comparison(neural_model, hmm_model, tmp_path):
    out = tmp_path / "neural-report"
    r = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--model", str(neural_model), "--out", str(out),
                        "--figures", "1", "--no-progress"], capture_output=True, text=True, cwd=tmp_path, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert REPORT_KEYS <= set(rep) and rep["n_utterances"] == 2 and rep["model"]["kind"] == "neural"
    assert rep["recognition"] is None and rep["recognition_unavailable"] == "the model returns no units"
    assert all(v > 0 for v in rep["rmse"].values()) and rep["closure_counts"]["reference_closings"] > 0
    assert sorted(p.name for p in out.iterdir()) == ["closure_vs_tolerance.png", "report.json", "report.md",
                                                     "utterance_vtl0140.png", "utterances.csv"]
    hmm_out = tmp_path / "hmm-report"
    assert main(["--model", str(hmm_model), "--out", str(hmm_out), "--figures", "0", "--no-progress"]) == 0
    cmp = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--compare", str(hmm_out), str(out),
                          "--out", str(tmp_path / "cmp.md")], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert cmp.returncode == 0, cmp.stderr
    assert cmp.stdout.splitlines()[0] == "| measure | tiny-hmm | tiny-neural |"
    assert "| kind | hmm | neural |" in cmp.stdout and (tmp_path / "cmp.md").read_text() == cmp.stdout


def test_set_thresholds_ignore_rest_narrowings():
    """With thresholds from the whole set, a narrowing to the rest opening is not a closing; per utterance it is."""
    import torch

    from torchlip.evaluation.report import UtterancePair, evaluate_pairs

    t = torch.arange(200, dtype=torch.float64)
    closing = 8 + 8 * torch.cos(2 * torch.pi * t / 100)  # two real closures to 0 mm
    rest = 6 + 3 * torch.cos(2 * torch.pi * t / 100)    # narrows to 3 mm only
    pairs = [UtterancePair(n, x[:, None], x[:, None], ("opening",), 100.0, torch.ones(200, dtype=torch.bool))
             for n, x in (("a", closing), ("b", rest))]
    per_utt = evaluate_pairs(pairs, thresholds="utterance")["summary"]
    per_set = evaluate_pairs(pairs, thresholds="set")["summary"]
    assert per_utt["closure_counts"]["reference_closings"] == 4
    assert per_set["closure_counts"]["reference_closings"] == 2
    assert per_set["closure_thresholds"] == "set" and per_set["closure_score"] == 100.0
    with pytest.raises(Exception, match="thresholds"):
        evaluate_pairs(pairs, thresholds="speaker")
