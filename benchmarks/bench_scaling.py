"""How the default recipe's cost grows: training time and peak memory on 1x, 4x and 16x the built-in corpus
(its 130 training utterances replicated under new ids; the 20 held-out ones stay held out) with 1 and 2
processes (``torchrun --nproc_per_node=2``, the statistics all-reduced over gloo).

    python benchmarks/bench_scaling.py [--factors 1 4 16] [--processes 1 2] [--out DIR]

Each run is ``train.py --no-eval --quiet`` in a child process; its wall time, the training time the model
records (``model.json`` ``training.seconds``) and the peak resident memory of the largest process are
printed, with the time per training utterance relative to 1x (1.0 = linear growth). Features are computed
once, in a warm-up run (the replicas have the content of their originals, so the feature cache serves them):
the table is the recipe's cost. Run it on an otherwise idle machine.

A second table splits each run's training time by phase (``model.json`` ``training.step_seconds``: HInit,
the context-independent ``embedded``/``rec_mix`` re-estimation, the clone statistics, the tree clustering and
the tied ``tied``/``tied_mix`` re-estimation) and gives the tied pool sizes (leaves per stream): the trees
grow with the data under MDL (its penalty grows like ``log N``, the likelihood gain like ``N``), so the tied
steps' cost per utterance is that of the larger pools, while the batches still score only the pool entries
their own contexts use.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def replicated_corpus(root: Path, factor: int) -> Path:
    """The demo corpus in the generic layout with each utterance ``factor`` times (ids ``rKKvtlNNNN``)."""
    from torchlip.corpus import DEMO_CORPUS

    out = root / f"x{factor}"
    if out.exists():
        return out
    for sub in ("audio", "motion", "labels"):
        (out / sub).mkdir(parents=True)
    (out / "corpus.json").symlink_to(DEMO_CORPUS / "corpus.json")
    for wav in sorted((DEMO_CORPUS / "audio").glob("*.wav")):
        uid = wav.stem
        for k in range(factor):
            rid = f"r{k:02d}{uid}"
            (out / "audio" / f"{rid}.wav").symlink_to(wav)
            for sub, ext in (("motion", "npy"), ("labels", "lab")):
                src = DEMO_CORPUS / sub / f"{uid}.{ext}"
                if src.exists():
                    (out / sub / f"{rid}.{ext}").symlink_to(src)
    return out


def run(data: Path, model: Path, cache: Path, processes: int) -> dict:
    sets = ["--set", f'features.cache="{cache}"', "--set", 'corpus.test_glob=["r??vtl013?", "r??vtl014?"]']
    args = [str(ROOT / "train.py"), "--data", str(data), "--out", str(model), "--quiet", "--no-eval", *sets]
    if processes > 1:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}", *args]
    else:
        cmd = [sys.executable, *args]
    # a fresh interpreter per run, so that its RUSAGE_CHILDREN peak is this run's (the largest process of it)
    probe = ("import resource, subprocess, sys, json; r = subprocess.run(sys.argv[1:], capture_output=True, text=True);"
             "print(json.dumps({'rc': r.returncode, 'err': r.stderr[-3000:],"
             " 'peak': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", probe, *cmd], capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    res = json.loads(r.stdout.strip().splitlines()[-1])
    if res["rc"] != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res['err']}")
    meta = json.loads((model / "model.json").read_text())
    steps = meta["training"].get("step_seconds", {})
    phases = {ph: round(sum(v for k, v in steps.items() if k.split(":")[0] in names), 2) for ph, names in PHASES.items()}
    return {"wall": wall, "train": float(meta["training"]["seconds"]), "peak_mb": res["peak"] / 1024,
            "utterances": len(meta["corpus"]["train_ids"]), "phases": phases,
            "leaves": {s: p["num_states"] for s, p in meta.get("tied_pools", {}).items()}}


#: phase -> the recipe steps (``name`` of ``name:i``) it sums
PHASES = {"init": ("flat_start", "init"), "ci": ("embedded", "rec_mix"), "cd_stats": ("cd_stats",),
          "cluster": ("cluster",), "tied": ("tied", "tied_mix")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--factors", type=int, nargs="+", default=[1, 4, 16])
    p.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    p.add_argument("--out", help="working folder (default: a temporary one)")
    a = p.parse_args(argv)
    work = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="torchlip-scaling-"))
    cache = work / "cache"
    rows = []
    run(replicated_corpus(work, 1), work / "warm-up", cache, 1)  # fills the feature cache: the rows time the recipe
    print(f"{'data':>5} {'procs':>5} {'utts':>6} {'wall s':>8} {'train s':>8} {'s/utt rel. 1x':>13} {'peak MB':>8}")
    base = {}
    for n in a.processes:
        for f in a.factors:
            data = replicated_corpus(work, f)
            res = run(data, work / f"model-x{f}-p{n}", cache, n)
            per = res["train"] / res["utterances"]
            base.setdefault(n, per)
            rows.append({"factor": f, "processes": n, **res, "per_utt_rel": per / base[n]})
            print(f"{f:>4}x {n:>5} {res['utterances']:>6} {res['wall']:>8.1f} {res['train']:>8.1f} "
                  f"{per / base[n]:>13.2f} {res['peak_mb']:>8.0f}", flush=True)
    (work / "scaling.json").write_text(json.dumps(rows, indent=1))
    print(f"(peak MB: resident memory of the largest process of the run; results in {work / 'scaling.json'})")
    print(f"\n{'data':>5} {'procs':>5} " + " ".join(f"{ph + ' s':>10}" for ph in PHASES) + "  tied leaves per stream")
    for r in rows:
        print(f"{r['factor']:>4}x {r['processes']:>5} " + " ".join(f"{r['phases'][ph]:>10.2f}" for ph in PHASES)
              + "  " + " ".join(f"{s}={n}" for s, n in r["leaves"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
