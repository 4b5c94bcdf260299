"""Experiments as studies: one folder per question, frozen configs, one small results JSON per run.

    python experiments/study.py run QUESTION [--variants a,b] [--splits val,test] [--seeds 0,1,2] [--force]
    python experiments/study.py run QUESTION --smoke [--results-dir DIR]   # smallest variant, demo corpus
    python experiments/study.py table [--experiments DIR] [--out FILE]     # experiments/RESULTS.md

A question lives in ``experiments/QUESTION/``: ``study.toml`` (the question as a sentence, the corpus folder
relative to the repository root, the splits as text ranges, the seeds, the variants, the smoke settings),
``configs/<variant>.toml`` (a frozen, complete config: no ``include`` of a shipped recipe) and
``results/<variant>-<split>-seed<k>.json``. A run trains the variant's config with ``torchlip.train`` into
``models/studies/QUESTION/<variant>-<split>-seed<k>`` and scores it on its split's held-out texts with
``torchlip.evaluation.heldout.held_out`` (closure thresholds from the whole set, tolerance +-2 frames). Only
three keys are set from outside the frozen file: ``[corpus] root`` and ``test_glob`` (from the split) and the
seed key that ``study.toml`` names.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Dict, List, Optional, Sequence

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "experiments"
MODELS = ROOT / "models" / "studies"

FIGURES = [  # (results key, table header, scale, decimals)
    ("closure_f1", "closure F1", 100.0, 1),
    ("closure_recall", "recall", 100.0, 1),
    ("closure_precision", "precision", 100.0, 1),
    ("r_utterance", "r per utt.", 1.0, 3),
    ("r_pooled", "r pooled", 1.0, 3),
    ("range_ratio", "range ratio", 1.0, 3),
]


class StudyError(ValueError):
    pass


# ------------------------------------------------------------------------------------------------ the study


def load_study(question: str, experiments: Path = EXPERIMENTS) -> dict:
    """``study.toml`` of ``experiments/QUESTION``, checked: every variant's config exists."""
    folder = experiments / question
    path = folder / "study.toml"
    if not path.is_file():
        raise StudyError(f"{path}: no such study (a question is a folder experiments/QUESTION with a study.toml)")
    with open(path, "rb") as f:
        st = tomllib.load(f)
    for key in ("question", "corpus", "seeds", "splits", "variants"):
        if key not in st:
            raise StudyError(f"{path}: missing key {key!r}")
    for name, v in st["variants"].items():
        if not (folder / v["config"]).is_file():
            raise StudyError(f"{path}: variant {name!r}: config {v['config']} not found")
    for name, sp in st["splits"].items():
        if len(sp.get("train_texts", ())) != 2 or len(sp.get("score_texts", ())) != 2:
            raise StudyError(f"{path}: split {name!r}: expected train_texts and score_texts as [first, last]")
    st["name"], st["folder"] = question, folder
    return st


def config_path(st: dict, variant: str) -> Path:
    return st["folder"] / st["variants"][variant]["config"]


def config_hash(path: Path) -> str:
    return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _text(name: str) -> int:
    return int(Path(name).stem[-2:])


def split_corpus(st: dict, split: str) -> tuple[Path, List[str]]:
    """(corpus folder, test_glob) of a split: the corpus itself when it holds exactly the split's texts,
    else ``models/studies/QUESTION/data-<split>`` with symlinks to the texts of the split only (wavfiles/,
    matfiles/, as the STEM-E2VA layout has them)."""
    sp = st["splits"][split]
    (t0, t1), (s0, s1) = sp["train_texts"], sp["score_texts"]
    keep = set(range(t0, t1 + 1)) | set(range(s0, s1 + 1))
    corpus = (ROOT / st["corpus"]).resolve()
    if not corpus.is_dir():
        raise StudyError(f"{st['folder'] / 'study.toml'}: corpus {st['corpus']} not found ({corpus})")
    globs = [f"*{t:02d}" for t in range(s0, s1 + 1)]
    files = {sub: sorted((corpus / sub).glob(f"*.{ext}")) for sub, ext in (("wavfiles", "wav"), ("matfiles", "mat"))}
    if all(_text(p.name) in keep for ps in files.values() for p in ps):
        return corpus, globs
    data = MODELS / st["name"] / f"data-{split}"
    for sub, ps in files.items():
        d = data / sub
        d.mkdir(parents=True, exist_ok=True)
        for p in ps:
            if _text(p.name) in keep and not (d / p.name).exists():
                (d / p.name).symlink_to(p)
    return data, globs


_COMMIT: list = []


def _git_commit() -> str:
    """HEAD when this process first asked (+dirty when torchlip/ or this file differ from it): the code the runs
    loaded."""
    if not _COMMIT:
        _COMMIT.append(_read_commit())
    return _COMMIT[0]


def _read_commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "torchlip", "experiments/study.py"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def figures(summary: dict) -> dict:
    """The figures a results JSON keeps, from a ``held_out`` summary (opening, else the first lip feature)."""
    key = "opening" if "opening" in summary["lip_names"] else summary["lip_names"][0]
    return {"closure_f1": summary["closure_f1"], "closure_recall": summary["closure_recall"],
            "closure_precision": summary["closure_precision"], "closure_thresholds": summary["closure_thresholds"],
            "r_utterance": summary["per_utterance_mean"]["correlation"][key],
            "r_pooled": summary["correlation"][key], "range_ratio": summary["dynamic_range_ratio"][key],
            "feature": key, "n_utterances": summary["n_utterances"]}


def run_one(st: dict, variant: str, split: str, seed: int, *, results: Path, models: Path, force: bool = False,
            smoke: bool = False, log=print) -> Path:
    """Train and score one (variant, split, seed); returns its results JSON (skipped when it exists with the
    same config hash, unless ``force``)."""
    import torchlip
    from torchlip.config import apply_overrides, config_from_dict
    from torchlip.evaluation.heldout import held_out

    cpath = config_path(st, variant)
    chash = config_hash(cpath)
    tag = f"{variant}-{split}-seed{seed}"
    out_json = results / f"{tag}.json"
    if out_json.exists() and not force:
        old = json.loads(out_json.read_text())
        if old.get("config_hash") == chash:
            log(f"{st['name']}/{tag}: done ({out_json}, same config hash; --force reruns it)")
            return out_json
    cfg = torchlip.load_config(cpath)
    overrides = [f"{st.get('seed_key', 'joint.seed')}={int(seed)}"]
    if smoke:
        sm = st["smoke"]
        data, globs = sm["root"], list(sm["test_glob"])
        overrides += list(sm.get("overrides", ())) + [f'features.cache="{models / "cache"}"']
    else:
        data, globs = split_corpus(st, split)
    overrides.append(f"corpus.test_glob={json.dumps(globs)}")
    cfg = config_from_dict(apply_overrides(cfg.to_dict(), overrides), f"{cpath} ({tag})")
    cfg.source = str(cpath)
    model_dir = models / tag
    shutil.rmtree(model_dir, ignore_errors=True)
    model_dir.parent.mkdir(parents=True, exist_ok=True)
    log(f"{st['name']}/{tag}: training {cpath.name} on {data} (scored: {', '.join(globs)})")
    t0 = time.perf_counter()
    torchlip.train(cfg, data=str(data), out=model_dir, log=lambda s: None, progress=False)
    train_s = time.perf_counter() - t0
    res = held_out(model_dir, thresholds="set")
    if res is None:
        raise StudyError(f"{model_dir}: no held-out utterances to score")
    record = {"question": st["name"], "variant": variant, "split": split, "seed": int(seed),
              "figures": figures(res["summary"]), "train_seconds": round(train_s, 1),
              "score_seconds": round(time.perf_counter() - t0 - train_s, 1),
              "config": str(cpath.relative_to(ROOT)) if cpath.is_relative_to(ROOT) else str(cpath),
              "config_hash": chash, "torchlip_version": torchlip.__version__, "git_commit": _git_commit(),
              "corpus": "demo" if smoke else st["corpus"], "scored": globs, "smoke": bool(smoke)}
    results.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    f = record["figures"]
    log(f"{st['name']}/{tag}: F1 {100 * f['closure_f1']:.1f}, r {f['r_utterance']:.3f} per utterance, "
        f"train {train_s:.0f} s -> {out_json}")
    return out_json


def cmd_run(args) -> int:
    st = load_study(args.question)
    _git_commit()
    if args.smoke:
        variant = args.variants.split(",")[0] if args.variants else st.get("smallest", next(iter(st["variants"])))
        seed = int(args.seeds.split(",")[0]) if args.seeds else int(st["seeds"][0])
        with tempfile.TemporaryDirectory(prefix="study-smoke-") as tmp:
            results = Path(args.results_dir) if args.results_dir else Path(tmp) / "results"
            run_one(st, variant, "smoke", seed, results=results, models=Path(tmp) / "models", force=True, smoke=True)
        return 0
    variants = args.variants.split(",") if args.variants else list(st["variants"])
    splits = args.splits.split(",") if args.splits else list(st["splits"])
    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else [int(s) for s in st["seeds"]]
    for name, known in (("variant", st["variants"]), ("split", st["splits"])):
        bad = [x for x in (variants if name == "variant" else splits) if x not in known]
        if bad:
            raise StudyError(f"{args.question}: unknown {name}(s) {bad}; known: {list(known)}")
    for split in splits:
        for variant in variants:
            for seed in seeds:
                run_one(st, variant, split, seed, results=st["folder"] / "results",
                        models=MODELS / args.question, force=args.force)
    return 0


# ------------------------------------------------------------------------------------------------ the table


def summarise(values: Sequence[float]) -> tuple[float, float, float]:
    return sum(values) / len(values), min(values), max(values)


def _cell(values: Sequence[float], scale: float, dec: int) -> str:
    mean, lo, hi = summarise([v * scale for v in values])
    if len(values) == 1:
        return f"{mean:.{dec}f}"
    return f"{mean:.{dec}f} [{lo:.{dec}f}, {hi:.{dec}f}]"


def table(experiments: Path = EXPERIMENTS) -> str:
    """The markdown of every question's results: per variant and split, mean [min, max] over seeds."""
    lines = ["# Study results", "",
             "Generated by `python experiments/study.py table` from every `experiments/*/results/*.json`; do not "
             "edit by hand. Each cell is the mean [min, max] over the seeds; closure F1, recall and precision "
             "(%) at +-2 frames with thresholds from the whole scored set; r of the opening (mean per utterance, "
             "and pooled); range ratio = std(synthesis) / std(original) of the opening. Every variant stays in the "
             "table, the ones that lost included. How to run a study or add a question: `experiments/README.md`.", ""]
    for path in sorted(experiments.glob("*/study.toml")):
        with open(path, "rb") as f:
            st = tomllib.load(f)
        q = path.parent.name
        runs: Dict[tuple, List[dict]] = {}
        for rp in sorted((path.parent / "results").glob("*.json")):
            r = json.loads(rp.read_text())
            runs.setdefault((r["variant"], r["split"]), []).append(r)
        lines += [f"## {q}", "", f"**{st['question']}**", "",
                  f"Corpus `{st['corpus']}`; frozen configs in `experiments/{q}/configs/`, results in "
                  f"`experiments/{q}/results/`; "
                  f"baseline `{st.get('baseline', '-')}`, shipped `{st.get('shipped', '-')}`.", ""]
        splits = list(st.get("splits", {}))
        for split in splits:
            sp = st["splits"][split]
            lines.append(f"- split `{split}`: train texts {sp['train_texts'][0]:02d}-{sp['train_texts'][1]:02d}, "
                         f"score {sp['score_texts'][0]:02d}-{sp['score_texts'][1]:02d}")
        lines.append("")
        if not runs:
            lines += ["No results yet.", ""]
            continue
        head = ["variant", "split", "seeds", "n"] + [h for _, h, _, _ in FIGURES] + ["train s"]
        lines += ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * (len(head) - 2)) + "|"]
        order = list(st.get("variants", {}))
        keys = sorted(runs, key=lambda k: (splits.index(k[1]) if k[1] in splits else len(splits), k[1],
                                           order.index(k[0]) if k[0] in order else len(order), k[0]))
        for variant, split in keys:
            rs = sorted(runs[(variant, split)], key=lambda r: r["seed"])
            label = variant + "".join(f" ({w})" for w, k in (("baseline", "baseline"), ("shipped", "shipped"))
                                      if st.get(k) == variant)
            ns = sorted({r["figures"]["n_utterances"] for r in rs})
            row = [label, split, ",".join(str(r["seed"]) for r in rs), "/".join(map(str, ns))]
            row += [_cell([r["figures"][k] for r in rs], scale, dec) for k, _, scale, dec in FIGURES]
            row.append(f"{summarise([r['train_seconds'] for r in rs])[0]:.0f}")
            lines.append("| " + " | ".join(row) + " |")
        commits = sorted({r["git_commit"][:12] for rs in runs.values() for r in rs})
        versions = sorted({r["torchlip_version"] for rs in runs.values() for r in rs})
        lines += ["", f"torchlip {', '.join(versions)}; commit(s) {', '.join(commits)}.", ""]
    return "\n".join(lines).rstrip() + "\n"


def cmd_table(args) -> int:
    out = Path(args.out) if args.out else Path(args.experiments) / "RESULTS.md"
    out.write_text(table(Path(args.experiments)))
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="study.py", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train and score a question's variants")
    r.add_argument("question")
    r.add_argument("--variants", help="comma-separated (default: all)")
    r.add_argument("--splits", help="comma-separated (default: all of study.toml)")
    r.add_argument("--seeds", help="comma-separated (default: study.toml's)")
    r.add_argument("--force", action="store_true", help="rerun a run whose results JSON exists")
    r.add_argument("--smoke", action="store_true", help="the smallest variant on the demo corpus, tiny settings, "
                   "into a temporary folder (nothing written under experiments/)")
    r.add_argument("--results-dir", help="--smoke: keep the results JSON here")
    r.set_defaults(func=cmd_run)
    t = sub.add_parser("table", help="write experiments/RESULTS.md from every results JSON")
    t.add_argument("--experiments", default=str(EXPERIMENTS))
    t.add_argument("--out", help="default: EXPERIMENTS/RESULTS.md")
    t.set_defaults(func=cmd_table)
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    os.chdir(ROOT)  # the configs' relative paths (the feature cache) are relative to the repository root
    sys.path.insert(0, str(ROOT))
    try:
        return args.func(args)
    except StudyError as e:
        print(f"study.py: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
