"""The experiments of the README, one command each (models under models/experiments, reports under
reports/experiments; finished models are reused, interrupted trainings resume):

    python experiments/run.py table1       # the seed's Table 1: 5 inventories on the demo corpus, K = 2, 6, 9, 19 on STEM-E2VA
    python experiments/run.py ablations    # GV on/off, mixtures 1/2/4 (eVis, demo corpus)
    python experiments/run.py refine       # ML vs MGE vs trajectory-likelihood refinement (demo and STEM-E2VA)
    python experiments/run.py baselines    # neural model with an MLPG head vs plain BiLSTM regression vs the HMM system
    python experiments/run.py real         # real speech (STEM-E2VA CXY): every direction tried, validation choices,
                                           # 3 seeds on the test texts (experiments/real.py study; reports/study/real.md)
    python experiments/run.py all

Each writes a markdown table (``reports/experiments/<name>.md``) from the evaluation reports.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models" / "experiments"
REPORTS = ROOT / "reports" / "experiments"
STEM = ROOT.parent / "shared" / "data" / "stem-e2va"


def train(name: str, config: str, *sets: str) -> Path:
    out = MODELS / name
    if (out / "model.json").exists():
        return out
    cmd = [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs" / config), "--out", str(out),
           "--quiet", "--no-eval", "--resume"]
    for s in sets:
        cmd += ["--set", s]
    print("+", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    return out


def variant(base: Path, name: str, **generation) -> Path:
    """A copy of a trained model with other synthesis settings (``[generation]`` only; no retraining)."""
    out = MODELS / name
    if not (out / "model.json").exists():
        tmp = MODELS / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(base, tmp)
        meta = json.loads((tmp / "model.json").read_text())
        meta["config"]["generation"].update(generation)
        (tmp / "model.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
        tmp.rename(out)
    return out


def evaluate(model: Path) -> dict:
    rep = REPORTS / model.name
    if not (rep / "report.json").exists():
        cmd = [sys.executable, str(ROOT / "evaluate.py"), "--model", str(model), "--out", str(rep), "--no-progress"]
        print("+", " ".join(cmd[1:]), flush=True)
        subprocess.run(cmd, check=True, cwd=ROOT)
    return json.loads((rep / "report.json").read_text())


def _row(label: str, r: dict) -> str:
    feat = next(iter(r["correlation"]))
    rec = r.get("recognition") or {}
    corr = rec.get("correct")
    acc = rec.get("accuracy")
    units = "" if corr is None else f"{corr:.1f} / {acc:.1f}"
    return (f"| {label} | {r['closure_score']:.1f} | {100 * r['closure_precision']:.1f} | {100 * r['closure_f1']:.1f} | "
            f"{r['correlation'][feat]:.3f} | {r['rmse'][feat]:.2f} | {r['dynamic_range_ratio'][feat]:.2f} | {units} | "
            f"{r['n_utterances']} |")


HEADER = ("| model | closure score | precision | F1 | r (opening) | RMSE (mm) | range ratio | units %Corr / %Acc | utts |\n"
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- |")


def write(name: str, title: str, rows: list) -> None:
    REPORTS.mkdir(parents=True, exist_ok=True)
    text = f"# {title}\n\n{HEADER}\n" + "\n".join(rows) + "\n"
    (REPORTS / f"{name}.md").write_text(text)
    print(text)


def table1() -> None:
    rows = []
    for inv in ("2vis", "svis", "pbvis", "evis", "phone"):
        rows.append(_row(f"demo corpus, {inv}", evaluate(train(inv, f"{inv}.toml"))))
    if STEM.is_dir():
        for k in (2, 6, 9, 19):
            m = train(f"stem-k{k}", "stem-e2va-units.toml", f"units.motion_units={k}")
            rows.append(_row(f"STEM-E2VA CXY, K = {k} motion units", evaluate(m)))
    write("table1", "Table 1: lip-closure scores per unit set (held-out utterances, ±2 frames)", rows)


def ablations() -> None:
    base = train("evis", "default.toml")
    rows = [_row("eVis, GV on (default)", evaluate(base)),
            _row("eVis, GV off", evaluate(variant(base, "evis-nogv", global_variance=False)))]
    for m in (1, 2, 4):
        model = train(f"evis-mix{m}", "default.toml", f"model.mixtures.speech={m}", f"model.mixtures.lips={m}",
                      f"model.recognition_mixtures.speech={max(m, 1)}")
        rows.append(_row(f"eVis, {m} mixture(s) (speech, lips, recognition)", evaluate(model)))
    write("ablations", "Ablations: global variance and mixtures (eVis, demo corpus)", rows)


def refine() -> None:
    rows = []
    for label, name, cfg, extra in (("demo eVis", "evis", "default.toml", ()),
                                    ("STEM K = 6", "stem-k6", "stem-e2va-units.toml", ("units.motion_units=6",))):
        if cfg.startswith("stem") and not STEM.is_dir():
            continue
        rows.append(_row(f"{label}, ML", evaluate(train(name, cfg, *extra))))
        for method in ("mge", "trajectory"):
            m = train(f"{name}-{method}", cfg, *extra, f'refine.method="{method}"')
            rows.append(_row(f"{label}, {method}", evaluate(m)))
    write("refine", "ML training vs refinement through the MLPG layer", rows)


def baselines() -> None:
    rows = [_row("demo: HMM system (eVis, ML)", evaluate(train("evis", "default.toml"))),
            _row("demo: neural + MLPG head", evaluate(train("neural", "neural.toml"))),
            _row("demo: BiLSTM regression (no MLPG)", evaluate(train("bilstm", "bilstm.toml")))]
    if STEM.is_dir():
        stem = (f"corpus.root={json.dumps(str(STEM))}", 'corpus.test_glob=["*1[4-6]"]',
                'features.motion=["opening", "width"]')
        rows += [_row("STEM K = 6: HMM system (ML)", evaluate(train("stem-k6", "stem-e2va-units.toml", "units.motion_units=6"))),
                 _row("STEM: neural + MLPG head", evaluate(train("neural-stem", "neural.toml", *stem))),
                 _row("STEM: BiLSTM regression (no MLPG)", evaluate(train("bilstm-stem", "bilstm.toml", *stem)))]
    write("baselines", "HMM system vs neural models (held-out utterances)", rows)


def real() -> None:
    """The real-speech ablation table (experiments/real.py study, then its table in reports/study/real.md)."""
    if not STEM.is_dir():
        print(f"{STEM}: not present; the real-speech study needs STEM-E2VA speaker CXY")
        return
    sys.path.insert(0, str(ROOT / "experiments"))
    import real as study

    study.study()
    study.table()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", choices=["table1", "ablations", "refine", "baselines", "real", "all"])
    args = ap.parse_args(argv)
    todo = ["table1", "ablations", "refine", "baselines", "real"] if args.experiment == "all" else [args.experiment]
    for name in todo:
        globals()[name]()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
