"""experiments/study.py: every question's study.toml and frozen configs, a smoke run of each question's smallest
variant on the demo corpus, and the results table's mean [min, max] on hand-written results."""

import importlib.util
import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import torchlip

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "experiments"
STUDIES = sorted(EXPERIMENTS.glob("*/study.toml"))


def _study_module():
    spec = importlib.util.spec_from_file_location("study", EXPERIMENTS / "study.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_there_is_a_study():
    assert STUDIES, "no experiments/*/study.toml"


@pytest.mark.parametrize("path", STUDIES, ids=[p.parent.name for p in STUDIES])
def test_study_configs_are_frozen(path):
    with open(path, "rb") as f:
        st = tomllib.load(f)
    for key in ("question", "corpus", "seeds", "splits", "variants", "smoke"):
        assert key in st, f"{path}: missing {key!r}"
    assert st["question"].strip().endswith("?")
    assert st.get("smallest", next(iter(st["variants"]))) in st["variants"]
    for key in ("baseline", "shipped"):
        assert st.get(key, next(iter(st["variants"]))) in st["variants"]
    for name, v in st["variants"].items():
        cfg_path = path.parent / v["config"]
        with open(cfg_path, "rb") as f:
            raw = tomllib.load(f)
        assert "include" not in raw, f"{cfg_path}: a frozen config includes {raw['include']!r}"
        cfg = torchlip.load_config(cfg_path)
        # complete: every key of the sections written out is in the file, none left to a default
        for sec in raw:
            assert set(raw[sec]) == set(cfg.to_dict()[sec]), f"{cfg_path}: [{sec}] is not complete"
        assert cfg.model.kind in raw, f"{cfg_path}: the model kind's own section [{cfg.model.kind}] is missing"


def _get(d, dotted):
    for k in dotted.split("."):
        d = d[k]
    return d


def _set(d, dotted, value):
    *head, last = dotted.split(".")
    for k in head:
        d = d[k]
    d[last] = value


@pytest.mark.parametrize("path", STUDIES, ids=[p.parent.name for p in STUDIES])
def test_variants_differ_only_in_the_keys_study_toml_names(path):
    """``differ_in`` (optional) lists the dotted keys the question is about: the variants' frozen configs differ in
    those keys, each key in at least two variants, and in nothing else."""
    with open(path, "rb") as f:
        st = tomllib.load(f)
    if "differ_in" not in st:
        pytest.skip(f"{path}: no differ_in")
    keys = list(st["differ_in"])
    assert keys, f"{path}: differ_in is empty"
    d = {v: torchlip.load_config(path.parent / spec["config"]).to_dict() for v, spec in st["variants"].items()}
    for key in keys:
        assert len({repr(_get(c, key)) for c in d.values()}) > 1, f"{path}: no two variants differ in {key}"
    first = next(iter(d.values()))
    for key in keys:
        for c in d.values():
            _set(c, key, _get(first, key))
    for v, c in d.items():
        assert c == first, f"{path}: variant {v!r} differs in more than {keys}"


def test_neural_head_variants():
    d = {v: torchlip.load_config(EXPERIMENTS / "neural-head" / "configs" / f"{v}.toml").to_dict()
         for v in ("regression", "mlpg")}
    assert d["regression"]["neural"]["head"] == "regression" and d["mlpg"]["neural"]["head"] == "mlpg"
    for c in d.values():
        assert c["model"]["kind"] == "neural" and c["features"]["motion"] == ["opening", "width"]
        n = c["neural"]
        assert (n["encoder"], n["hidden"], n["layers"], n["threads"], n["loss"]) == ("bilstm", 64, 2, 1, "mge")


def test_joint_transitions_variants_differ_only_in_transitions():
    d = {}
    for v in ("gmm", "ergodic"):
        d[v] = torchlip.load_config(EXPERIMENTS / "joint-transitions" / "configs" / f"{v}.toml").to_dict()
    assert d["gmm"]["joint"]["transitions"] == "none" and d["ergodic"]["joint"]["transitions"] == "ergodic"
    d["gmm"]["joint"]["transitions"] = "ergodic"
    assert d["gmm"] == d["ergodic"]
    assert d["gmm"]["model"]["kind"] == "joint" and d["gmm"]["features"]["motion"] == ["opening", "width"]


@pytest.mark.slow
@pytest.mark.parametrize("path", STUDIES, ids=[p.parent.name for p in STUDIES])
def test_smoke_run(path, tmp_path):
    before = sorted(p for p in path.parent.rglob("*"))
    proc = subprocess.run([sys.executable, str(EXPERIMENTS / "study.py"), "run", path.parent.name, "--smoke",
                           "--results-dir", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    files = list(tmp_path.glob("*.json"))
    assert len(files) == 1, files
    r = json.loads(files[0].read_text())
    with open(path, "rb") as f:
        st = tomllib.load(f)
    assert r["variant"] == st.get("smallest", next(iter(st["variants"]))) and r["smoke"] is True
    f = r["figures"]
    assert f["n_utterances"] > 0 and f["closure_thresholds"] == "set"
    if math.isnan(f["closure_precision"]):  # a tiny smoke model that marks no closure: precision undefined (0/0)
        assert f["closure_recall"] == 0.0 and f["closure_f1"] == 0.0, f
    else:
        assert 0.0 <= f["closure_precision"] <= 1.0
    for k in ("closure_f1", "closure_recall"):
        assert 0.0 <= f[k] <= 1.0
    assert -1.0 <= f["r_utterance"] <= 1.0 and -1.0 <= f["r_pooled"] <= 1.0 and f["range_ratio"] > 0
    assert r["config_hash"].startswith("sha256:") and r["train_seconds"] >= 0 and r["torchlip_version"]
    assert sorted(p for p in path.parent.rglob("*")) == before, "a smoke run wrote under experiments/"


def _result(variant, split, seed, f1, r):
    return {"question": "q", "variant": variant, "split": split, "seed": seed, "train_seconds": 10.0 + seed,
            "torchlip_version": "0.1.0", "git_commit": "abc", "config_hash": "sha256:0",
            "figures": {"closure_f1": f1, "closure_recall": f1, "closure_precision": f1, "r_utterance": r,
                        "r_pooled": r, "range_ratio": 1.0, "n_utterances": 20, "closure_thresholds": "set"}}


def test_table_mean_min_max(tmp_path):
    study = _study_module()
    q = tmp_path / "q"
    (q / "results").mkdir(parents=True)
    (q / "study.toml").write_text('question = "Does b beat a?"\ncorpus = "x"\nseeds = [0, 1, 2]\n'
                                  'baseline = "a"\nshipped = "b"\n'
                                  '[splits.val]\ntrain_texts = [1, 11]\nscore_texts = [12, 13]\n'
                                  '[variants.a]\nconfig = "configs/a.toml"\n[variants.b]\nconfig = "configs/b.toml"\n')
    for seed, f1 in enumerate((0.40, 0.46, 0.43)):
        (q / "results" / f"a-val-seed{seed}.json").write_text(json.dumps(_result("a", "val", seed, f1, 0.7)))
    (q / "results" / "b-val-seed0.json").write_text(json.dumps(_result("b", "val", 0, 0.10, 0.5)))
    md = study.table(tmp_path)
    assert "Does b beat a?" in md
    row_a = next(line for line in md.splitlines() if line.startswith("| a (baseline) | val |"))
    assert "| 0,1,2 | 20 | 43.0 [40.0, 46.0] |" in row_a
    assert "0.700 [0.700, 0.700]" in row_a and row_a.endswith("| 11 |")
    row_b = next(line for line in md.splitlines() if line.startswith("| b (shipped) | val |"))
    assert "| 0 | 20 | 10.0 |" in row_b  # the losing variant stays, one seed: no range


def test_summarise():
    study = _study_module()
    assert study.summarise([1.0, 4.0, 2.5]) == (2.5, 1.0, 4.0)


def test_results_table_is_up_to_date():
    study = _study_module()
    assert (EXPERIMENTS / "RESULTS.md").read_text() == study.table(EXPERIMENTS), (
        "experiments/RESULTS.md differs from the results JSON: run python experiments/study.py table")
