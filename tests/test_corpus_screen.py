"""Screening real corpora: an imperfect utterance is masked, warned about or excluded, never fatal.

The rules (:func:`torchlip.corpus.judge`) on hand-made facts; :func:`screen_features` on copies of the
built-in corpus with one defect each; and, as a new user would meet them, ``train.py`` / ``evaluate.py``
on a STEM-E2VA folder of real recordings with a corrupt wav, a truncated .mat, two clipped files and a
length mismatch beside good files (skipped when ``../shared/data`` is absent).
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from torchlip.corpus import (DEMO_CORPUS, FeatureCache, FeatureConfig, ScreenError, ScreenPolicy, ScreenReport, judge,
                             open_corpus, screen_features)

ROOT = Path(__file__).resolve().parents[1]
STEM = ROOT.parent / "shared" / "data" / "stem-e2va"


# ------------------------------------------------------------------------------------------------ the rules


def test_judge_each_rule_at_its_threshold():
    p = ScreenPolicy(min_duration=0.5, warn_clipped=0.01, max_clipped=0.2, min_valid_motion=0.6, tolerance=0.1)
    good = {"audio_s": 2.0, "clipped": 0.0, "motion_s": 2.05, "lip_valid": 0.99}
    assert judge(good, p) == []
    assert judge({**good, "audio_s": 0.4, "motion_s": 0.4}, p)[0][0] == "exclude"
    assert judge({**good, "clipped": 0.01}, p) == []  # at the threshold: fine
    (a, why), = judge({**good, "clipped": 0.017}, p)
    assert a == "warn" and "1.7 % of samples clipped" in why
    (a, why), = judge({**good, "clipped": 0.3}, p)
    assert a == "exclude" and "30.0 %" in why
    (a, why), = judge({**good, "motion_s": 1.89}, p)  # motion ends 110 ms early: masked
    assert a == "mask" and "110 ms before the audio" in why
    (a, why), = judge({**good, "motion_s": 2.5}, p)
    assert a == "mask" and "500 ms past the audio" in why
    assert judge({**good, "motion_s": 1.9}, p) == []  # within the tolerance
    (a, why), = judge({**good, "lip_valid": 0.55}, p)
    assert a == "exclude" and "55.0 %" in why
    # several findings are all reported
    assert [a for a, _ in judge({"audio_s": 0.1, "clipped": 0.5, "motion_s": 3.0, "lip_valid": 0.0}, p)] == \
        ["exclude", "exclude", "mask", "exclude"]


def test_report_summary_require_and_round_trip():
    r = ScreenReport("train", 5)
    r.add("a", "exclude", "unreadable audio file", ["audio/a.wav"])
    r.add("b", "mask", "motion ends 110 ms before the audio")
    r.add("c", "warn", "1.7 % of samples clipped")
    assert r.excluded == ["a"] and r.used == 4
    s = r.summary()
    assert s.startswith("train: excluded 1 of 5 utterances: a (unreadable audio file)")
    assert "masked motion in 1: b (motion ends 110 ms" in s and "warnings for 1: c (1.7 %" in s
    assert ScreenReport.from_dict(json.loads(json.dumps(r.to_dict()))).to_dict() == r.to_dict()
    r.require(ScreenPolicy(min_utterances=4))
    with pytest.raises(ScreenError, match=r"only 4 of 5 train utterances are usable.*\n  a: unreadable"):
        r.require(ScreenPolicy(min_utterances=5))
    with pytest.raises(ScreenError) as e:
        r.require(ScreenPolicy(on_error="fail"))
    msg = str(e.value)
    assert "3 of 5" in msg and "a: excluded: unreadable" in msg and "b: masked" in msg and "c: warning" in msg
    assert ScreenReport("test", 3).summary() == "test: all 3 utterances used as recorded"
    with pytest.raises(ValueError, match="on_error"):
        ScreenPolicy(on_error="skip")


# ------------------------------------------------------------------------------------------------ a copied corpus


def _demo_copy(tmp: Path, ids) -> Path:
    root = tmp / "corpus"
    for sub in ("audio", "motion", "labels"):
        (root / sub).mkdir(parents=True)
    for i in ids:
        for sub, ext in (("audio", "wav"), ("motion", "npy"), ("labels", "lab")):
            shutil.copy(DEMO_CORPUS / sub / f"{i}.{ext}", root / sub)
    shutil.copy(DEMO_CORPUS / "corpus.json", root)
    return root


def _clip(path: Path, fraction: float) -> None:
    """Amplify so that about ``fraction`` of the samples saturate, as a hot recording does."""
    x, sr = sf.read(path, dtype="float64")
    gain = 1.0 / np.quantile(np.abs(x), 1.0 - fraction)
    sf.write(path, np.clip(x * gain, -1.0, 1.0), sr, subtype="PCM_16")


@pytest.mark.slow
def test_screen_features_decides_per_utterance(tmp_path):
    ids = [f"vtl000{k}" for k in range(8)]
    root = _demo_copy(tmp_path, ids)
    rate = json.loads((root / "corpus.json").read_text())["motion_rate"]
    (root / "audio" / "vtl0001.wav").write_bytes(b"RIFF\x00\x00garbage" * 10)  # corrupt
    _clip(root / "audio" / "vtl0002.wav", 0.04)  # clipped: used, with a warning
    m = np.load(root / "motion" / "vtl0003.npy")
    np.save(root / "motion" / "vtl0003.npy", m[: len(m) - int(0.3 * rate)])  # motion ends 300 ms early: masked
    (root / "motion" / "vtl0004.npy").unlink()  # no motion
    m = np.load(root / "motion" / "vtl0005.npy")
    m[: int(0.8 * len(m))] = np.nan  # the lip sensors lost for most of the utterance
    np.save(root / "motion" / "vtl0005.npy", m)
    sf.write(root / "audio" / "vtl0006.wav", np.zeros(16000), 16000)  # silent
    corpus = open_corpus(root)
    cache = FeatureCache(tmp_path / "cache", FeatureConfig())
    feats, report = screen_features(corpus, cache.get, ScreenPolicy())
    assert [f.id for f in feats] == ["vtl0000", "vtl0002", "vtl0003", "vtl0007"]
    found = {(f.id, f.action) for f in report.findings}
    assert found == {("vtl0001", "exclude"), ("vtl0002", "warn"), ("vtl0003", "mask"), ("vtl0004", "exclude"),
                     ("vtl0005", "exclude"), ("vtl0006", "exclude")}
    why = {f.id: f.reason for f in report.findings}
    assert "unreadable audio file" in why["vtl0001"] and "audio/vtl0001.wav" in why["vtl0001"]
    assert "no lip motion" == why["vtl0004"] and "silent" in why["vtl0006"]
    assert "valid lip features in" in why["vtl0005"]
    assert "ms before the audio" in why["vtl0003"]
    clipped = [f for f in report.findings if f.id == "vtl0002"][0]
    assert clipped.files == ("audio/vtl0002.wav", "motion/vtl0002.npy", "labels/vtl0002.lab", "corpus.json")
    # the masked utterance: frames after the motion ends are missing lip frames, the rest as recorded
    f3 = feats[2]
    n_motion = int(round(f3.quality["motion_s"] * 100))
    assert not f3.lips_valid[n_motion + 1:].any() and f3.lips_valid[5: n_motion - 5].all()
    # a second pass reads the facts back from the cache and decides the same
    again = screen_features(corpus, cache.get, ScreenPolicy())[1]
    assert again.to_dict() == report.to_dict() and cache.hits >= 4
    # thresholds are the policy's: a stricter clipping limit excludes the clipped file
    _, strict = screen_features(corpus, cache.get, ScreenPolicy(max_clipped=0.01))
    assert ("vtl0002", "exclude") in {(f.id, f.action) for f in strict.findings}


# ------------------------------------------------------------------------------------------------ as a user would


def _run(args, **kw):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT, env=env, timeout=900, **kw)


TINY = ["--set", "units.motion_units=3", "--set", "model.states=3", "--set", "training.init_iterations=1",
        "--set", "training.embedded_iterations=1", "--set", "training.tied_iterations=1",
        "--set", "training.mixup_iterations=0", "--set", "model.mixtures={speech = 1, lf0 = 1, lips = 1}",
        "--set", "model.recognition_mixtures={speech = 1, lf0 = 1}", "--set", "generation.gv_iterations=2"]


@pytest.fixture(scope="module")
def defective_stem(tmp_path_factory):
    """12 STEM-E2VA utterances of speaker CXY (texts 01, 02 and 14) with the defects of a real collection."""
    if not (STEM / "wavfiles").is_dir():
        pytest.skip("../shared/data/stem-e2va is not here")
    scipy_io = pytest.importorskip("scipy.io")
    tmp = tmp_path_factory.mktemp("stem")
    root = tmp / "stem"
    (root / "wavfiles").mkdir(parents=True)
    (root / "matfiles").mkdir()
    ids = sorted(p.stem for p in (STEM / "wavfiles").glob("CXYF*.wav") if p.stem[-2:] in ("01", "02", "14"))[:14]
    for i in ids:
        shutil.copy(STEM / "wavfiles" / f"{i}.wav", root / "wavfiles")
        shutil.copy(STEM / "matfiles" / f"{i}.mat", root / "matfiles")
    train = [i for i in ids if not i.endswith("14")]
    test = [i for i in ids if i.endswith("14")]
    assert len(train) >= 8 and len(test) >= 2
    defects = {"corrupt": train[0], "truncated": train[1], "clipped": train[2:4], "mismatch": train[4],
               "test_truncated": test[0], "n_train": len(train), "n_test": len(test)}
    (root / "wavfiles" / f"{train[0]}.wav").write_bytes(os.urandom(4096))
    for uid in (train[1], test[0]):
        mat = root / "matfiles" / f"{uid}.mat"
        mat.write_bytes(mat.read_bytes()[: mat.stat().st_size // 3])
    _clip(root / "wavfiles" / f"{train[2]}.wav", 0.017)
    _clip(root / "wavfiles" / f"{train[3]}.wav", 0.061)
    mat = root / "matfiles" / f"{train[4]}.mat"
    a = scipy_io.loadmat(str(mat))[train[4]]
    scipy_io.savemat(str(mat), {train[4]: a[: len(a) - int(0.11 * 250)]})  # motion ends 110 ms early
    return tmp, root, defects


@pytest.mark.slow
def test_train_py_trains_on_the_rest_and_records_what_it_left_out(defective_stem):
    tmp, root, d = defective_stem
    out = tmp / "model"
    res = _run(["train.py", "--config", "configs/stem-e2va-units.toml", "--data", str(root), "--out", str(out), "--quiet",
                "--set", f"features.cache=\"{tmp / 'cache'}\"", *TINY])
    assert res.returncode == 0, res.stderr[-3000:] + res.stdout[-3000:]
    log = res.stdout
    line = next(l for l in log.splitlines() if l.startswith("train: excluded"))
    assert line.startswith(f"train: excluded 2 of {d['n_train']} utterances: ")
    for uid in (d["corrupt"], d["truncated"], *d["clipped"], d["mismatch"]):
        assert uid in line, uid
    assert "masked motion in 1" in line and "warnings for 2" in line
    assert "1.7 % of samples clipped" in line and "6.1 % of samples clipped" in line
    meta = json.loads((out / "model.json").read_text())
    scr = meta["screening"]["train"]
    assert {f["id"] for f in scr["excluded"]} == {d["corrupt"], d["truncated"]}
    assert [f["id"] for f in scr["masked"]] == [d["mismatch"]]
    assert {f["id"] for f in scr["warnings"]} == set(d["clipped"])
    assert any("wavfiles/" in p for f in scr["excluded"] for p in f["files"])
    assert d["corrupt"] not in meta["corpus"]["train_ids"] and d["mismatch"] in meta["corpus"]["train_ids"]
    # the held-out line of train.py: the truncated test file is named, the rest scored
    assert f"test: excluded 1 of {d['n_test']} utterances: {d['test_truncated']}" in log
    assert f"held-out ({d['n_test'] - 1} utterances)" in log
    # evaluate.py lists in its report what it could not score
    rep = tmp / "report"
    res = _run(["evaluate.py", "--model", str(out), "--out", str(rep), "--no-progress", "--figures", "0"])
    assert res.returncode == 0, res.stderr[-3000:]
    assert d["test_truncated"] in res.stderr
    report = json.loads((rep / "report.json").read_text())
    assert [f["id"] for f in report["screening"]["excluded"]] == [d["test_truncated"]]
    assert report["n_utterances"] == d["n_test"] - 1
    md = (rep / "report.md").read_text()
    assert "## Data screening" in md and f"| {d['test_truncated']} | not scored |" in md


@pytest.mark.slow
def test_train_py_strict_names_every_defect_at_once(defective_stem):
    tmp, root, d = defective_stem
    out = tmp / "strict"
    res = _run(["train.py", "--config", "configs/stem-e2va-units.toml", "--data", str(root), "--out", str(out), "--quiet",
                "--strict", "--set", f"features.cache=\"{tmp / 'cache'}\"", *TINY])
    assert res.returncode == 2 and not out.exists()
    assert "Traceback" not in res.stderr
    for uid in (d["corrupt"], d["truncated"], *d["clipped"], d["mismatch"]):
        assert uid in res.stderr, uid
    assert "--strict" in res.stderr and "5 of" in res.stderr


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.slow
def test_an_ensemble_reports_its_screening_once(defective_stem, workers):
    """The ensemble screens the corpus once; its members (in this process or in worker processes) do not log
    the same findings again."""
    tmp, root, d = defective_stem
    out = tmp / f"ensemble-{workers}"
    small = ["ensemble.seeds=1", f"ensemble.workers={workers}", "joint.components=4", "joint.context=2", "joint.pca=8",
             "joint.iterations=10", "joint.hmm_iterations=1", "neural.hidden=8", "neural.layers=1", "neural.epochs=1",
             "neural.patience=0"]
    res = _run(["train.py", "--config", "stem-e2va", "--data", str(root), "--out", str(out), "--quiet", "--no-eval",
                "--set", 'corpus.test_glob=["*14"]', "--set", f"features.cache=\"{tmp / 'cache'}\"",
                *[a for s in small for a in ("--set", s)]])
    assert res.returncode == 0, res.stderr[-3000:] + res.stdout[-3000:]
    lines = [l for l in res.stdout.splitlines() if "excluded" in l and "utterances:" in l]
    assert [l.split(":")[0] for l in lines] == ["train", "test"], lines  # once per split, by the ensemble
    assert "1.7 % of samples clipped" in lines[0] and res.stdout.count("samples clipped") == 2
