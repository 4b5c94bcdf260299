"""The HMM recipe on real speech (STEM-E2VA speaker CXY, issue 16): baselines, a validation-split search over
what the recipe's config can change, the finals on the test texts, and a joint-density GMM mapping.

    python experiments/real.py prepare      # models/study/data-val: symlinks to texts 01-13 only (no test text)
    python experiments/real.py baselines    # HMM K=6 (configs/stem-e2va-units.toml), neural + MLPG, BiLSTM: test texts 14-16
    python experiments/real.py search       # recipe variants trained on texts 01-11, scored on texts 12-13
    python experiments/real.py final NAME.. # the chosen variants trained on texts 01-13, scored on texts 14-16
    python experiments/real.py gmm [--split val|test] [--components 32 --context 5 --pca 40 --gv 1 --seed 0]
    python experiments/real.py fusions      # trained models' trajectories fused (weights, spread, member families)
    python experiments/real.py table        # reports/study/real.md from every result so far
    python experiments/real.py study        # all of the above as this study ran it (about 45 min on 2 cores)

Splits. "test": train on texts 01-13 (the configs' own split), score on texts 14-16. "val": train on texts
01-11 of a copy of the corpus that holds texts 01-13 only (models/study/data-val, symlinks), score on texts
12-13; every choice is made there, the test texts are never seen before the finals.

Figures. ``stem``: the independent judge's definitions (../shared/tools/stem_eval.py: opening |UL-LL| from the
.mat at 100 Hz, one threshold = 15th percentile of the training openings, closing onsets matched one to one
within +-2 frames, per-utterance Pearson r and std ratio, averaged), re-implemented here as a function of
(training ids, scored ids) so that it also scores the validation split and the GMM, which is no model
directory; on the test split stem_eval.py itself is run on every model directory as well, and both are
recorded (they agree). ``eval``: ``evaluate.py --thresholds set`` (torchlip's own scorer), model directories only.
Training time: wall clock of the train.py process (features are cached after the first run, so the first
model of a split pays the feature extraction; 2 shared cores, other jobs running).

Models in models/study/<split>-<name>, results in models/study/results/<split>-<name>.json, evaluate.py
reports in reports/study/<split>-<name>/. Finished models and results are reused.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
STEM = (ROOT.parent / "shared" / "data" / "stem-e2va").resolve()
JUDGE = ROOT.parent / "shared" / "tools" / "stem_eval.py"
MODELS = ROOT / "models" / "study"
RESULTS = MODELS / "results"
REPORTS = ROOT / "reports" / "study"
VALDATA = MODELS / "data-val"
PY = sys.executable

# ------------------------------------------------------------------------------------------------ data


def prepare() -> Path:
    """models/study/data-val: wavfiles/ and matfiles/ with symlinks to texts 01-13 only."""
    for sub, ext in (("wavfiles", "wav"), ("matfiles", "mat")):
        d = VALDATA / sub
        d.mkdir(parents=True, exist_ok=True)
        for p in sorted((STEM / sub).glob(f"*.{ext}")):
            if int(p.stem[-2:]) <= 13 and not (d / p.name).exists():
                (d / p.name).symlink_to(p)
    return VALDATA


def names(split: str) -> tuple[list, list]:
    """(training ids, scored ids) of a split, as stem_eval.py forms them."""
    all_ = sorted(Path(p).stem for p in glob.glob(str(STEM / "wavfiles" / "*.wav")))
    if split == "test":
        return [n for n in all_ if int(n[-2:]) <= 13], [n for n in all_ if int(n[-2:]) >= 14]
    return [n for n in all_ if int(n[-2:]) <= 11], [n for n in all_ if 12 <= int(n[-2:]) <= 13]


# ------------------------------------------------------------------------------------------------ training


def train(name: str, split: str, config: str = "stem-e2va-units.toml", sets=()) -> Path:
    """Train ``configs/<config>`` with ``--set``s on a split; the wall-clock time goes to <out>/../<name>.time."""
    out = MODELS / f"{split}-{name}"
    tfile = MODELS / f"{split}-{name}.time.json"
    if (out / "model.json").exists():
        return out
    path = ROOT / "experiments" / "configs" / config if config == "stem-e2va-study.toml" else ROOT / "configs" / config
    cmd = [PY, str(ROOT / "train.py"), "--config", str(path), "--out", str(out),
           "--quiet", "--no-eval", "--resume"]
    if split == "val":
        cmd += ["--data", str(prepare()), "--set", 'corpus.test_glob=["*1[2-3]"]']
    elif config.startswith(("neural", "bilstm")):
        cmd += ["--data", str(STEM), "--set", 'corpus.test_glob=["*1[4-6]"]']
    if config.startswith(("neural", "bilstm")):
        cmd += ["--set", 'features.motion=["opening","width"]']
    for s in sets:
        cmd += ["--set", s]
    print("+", " ".join(cmd[1:]), flush=True)
    t0 = time.time()
    subprocess.run(cmd, check=True, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    tfile.write_text(json.dumps({"train_s": time.time() - t0, "cmd": cmd[1:]}))
    return out


def variant(base: Path, name: str, **sections) -> Path:
    """A copy of a trained model with other synthesis-time settings (``recognition=dict(...)``,
    ``generation=dict(...)``; no retraining). Its training time is the base's."""
    out = base.parent / name
    if not (out / "model.json").exists():
        tmp = base.parent / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(base, tmp)
        meta = json.loads((tmp / "model.json").read_text())
        for sec, vals in sections.items():
            meta["config"][sec].update(vals)
        (tmp / "model.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
        tmp.rename(out)
        bt = MODELS / f"{base.name}.time.json"
        if bt.exists():
            (MODELS / f"{name}.time.json").write_text(bt.read_text())
    return out


# ------------------------------------------------------------------------------------------------ scoring


def _opening(name: str) -> np.ndarray:
    import scipy.io as sio
    import scipy.signal as ss

    a = sio.loadmat(str(STEM / "matfiles" / f"{name}.mat"))[name]
    op = np.linalg.norm(a[:, 0:3] - a[:, 6:9], axis=1)
    return ss.resample_poly(op, 2, 5, padtype="line")


def _onsets(o, th):
    d = np.diff(np.r_[0, (o <= th).astype(int), 0])
    return np.flatnonzero(d == 1)


def _match(eo, es, tol):
    used = np.zeros(len(es), bool)
    m = 0
    for o in eo:
        c = np.flatnonzero(~used & (np.abs(es - o) <= tol))
        if len(c):
            used[c[0]] = True
            m += 1
    return m


def stem_figures(split: str, synth_opening) -> dict:
    """stem_eval.py's figures on a split; ``synth_opening(name) -> (T,) opening in mm at 100 Hz``."""
    import scipy.signal as ss

    train_ids, test_ids = names(split)
    theta = np.percentile(np.concatenate([_opening(n) for n in train_ids]), 15)
    n_o = n_s = n_m = 0
    rs, srs = [], []
    for n in test_ids:
        ref = _opening(n)
        syn = np.asarray(synth_opening(n), dtype=np.float64)
        if abs(len(syn) - len(ref)) > 0.1 * len(ref):
            syn = ss.resample(syn, len(ref))
        T = min(len(syn), len(ref))
        syn, ref = syn[:T], ref[:T]
        eo, es = _onsets(ref, theta), _onsets(syn, theta)
        n_o += len(eo)
        n_s += len(es)
        n_m += _match(eo, es, 2)
        rs.append(np.corrcoef(ref, syn)[0, 1] if syn.std() > 0 else 0.0)
        srs.append(syn.std() / ref.std())
    rec = 100 * n_m / max(n_o, 1)
    prec = 100 * n_m / max(n_s, 1)
    f1 = 2 * rec * prec / max(rec + prec, 1e-9)
    return dict(f1=round(f1, 1), recall=round(rec, 1), precision=round(prec, 1), r_open=round(float(np.mean(rs)), 3),
                range_ratio=round(float(np.mean(srs)), 3), n=len(test_ids), theta_mm=round(float(theta), 2))


def metrics_figures(split: str, trajs: dict) -> dict:
    """evaluate.py --thresholds set's closure figures (torchlip.metrics: one threshold pair from all reference
    frames of the scored set, hysteresis detector, >= 2 frames, one-to-one within +-2 frames) computed on
    stem_eval.py's reference opening (|UL-LL| from the .mat, resample_poly to 100 Hz) instead of torchlip's lip
    extractor, for trajectories that are no model directory (the GMM). ``trajs``: id -> (T,) opening."""
    import torch
    from torchlip.metrics import closure_events, closure_thresholds, match_events

    _, test_ids = names(split)
    pairs = []
    for n in test_ids:
        ref, syn = _opening(n), np.asarray(trajs[n], dtype=np.float64)
        T = min(len(ref), len(syn))
        pairs.append((torch.from_numpy(ref[:T]), torch.from_numpy(syn[:T])))
    th = closure_thresholds(torch.cat([r for r, _ in pairs]))
    n_r = n_s = n_m = 0
    for r, s_ in pairs:
        er, es = closure_events(r, th), closure_events(s_, th)
        n_r, n_s, n_m = n_r + len(er), n_s + len(es), n_m + match_events(er, es, 2)
    rec, prec = n_m / max(n_r, 1), n_m / max(n_s, 1)
    return dict(closure_f1=2 * rec * prec / max(rec + prec, 1e-12), closure_recall=rec, closure_precision=prec,
                counts=[n_m, n_r, n_s])


def model_opening(model: Path):
    import soundfile as sf
    import torch
    import torchlip

    synth = torchlip.LipSynthesizer.load(str(model))

    def f(n):
        x, sr = sf.read(str(STEM / "wavfiles" / f"{n}.wav"), dtype="float32")
        out = synth.synth(torch.from_numpy(x if x.ndim == 1 else x[:, 0]), sr)
        return out.trajectory.detach().double().numpy()[:, 0]

    return f


def judge(model: Path, data: Path = STEM) -> dict:
    """../shared/tools/stem_eval.py on a model directory and a corpus folder (test split only: it hard-codes
    texts 14-16)."""
    p = subprocess.run([PY, str(JUDGE), str(model), str(data)], cwd=ROOT, capture_output=True, text=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    for line in p.stdout.splitlines():
        if line.startswith("{"):
            return json.loads(line)
    raise RuntimeError(f"stem_eval.py failed on {model}: {p.stderr[-2000:]}")


def evaluate_set(model: Path) -> dict:
    rep = REPORTS / model.name
    if not (rep / "report.json").exists():
        cmd = [PY, str(ROOT / "evaluate.py"), "--model", str(model), "--out", str(rep), "--thresholds", "set",
               "--no-progress", "--figures", "0"]
        subprocess.run(cmd, check=True, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"},
                       stdout=subprocess.DEVNULL)
    r = json.loads((rep / "report.json").read_text())
    out = {k: r.get(k) for k in ("closure_f1", "closure_recall", "closure_precision", "closure_score", "n_utterances")}
    for k in ("correlation", "dynamic_range_ratio", "rmse"):
        if isinstance(r.get(k), dict) and "opening" in r[k]:
            out[k] = r[k]["opening"]
    per = r.get("per_utterance_mean") or {}
    for k in ("correlation", "dynamic_range_ratio"):
        if isinstance(per.get(k), dict) and "opening" in per[k]:
            out[f"{k}_per_utterance"] = per[k]["opening"]
    out["recognition"] = r.get("recognition")
    return out


def score(model: Path, split: str, label: str = "") -> dict:
    """All figures of a model directory on its split (cached in models/study/results/)."""
    res = RESULTS / f"{model.name}.json"
    if res.exists():
        return json.loads(res.read_text())
    RESULTS.mkdir(parents=True, exist_ok=True)
    t = MODELS / f"{model.name}.time.json"
    out = {"name": model.name, "label": label or model.name, "split": split,
           "train_s": json.loads(t.read_text())["train_s"] if t.exists() else None}
    out["stem"] = stem_figures(split, model_opening(model))
    if split == "test":
        out["judge"] = judge(model)
    out["eval"] = evaluate_set(model)
    res.write_text(json.dumps(out, indent=1))
    print(_line(out), flush=True)
    return out


def _line(r: dict) -> str:
    s, e = r["stem"], r.get("eval") or {}
    ev = ("" if not e else f" | eval(set) F1 {100 * e['closure_f1']:.1f} R {100 * e['closure_recall']:.1f} "
          f"P {100 * e['closure_precision']:.1f}")
    t = "" if r.get("train_s") is None else f" | {r['train_s']:.0f} s"
    return (f"{r['split']:4} {r['label']:40} stem F1 {s['f1']:5.1f} R {s['recall']:5.1f} P {s['precision']:5.1f} "
            f"r {s['r_open']:.3f} range {s['range_ratio']:.3f}{ev}{t}")


# ------------------------------------------------------------------------------------------------ subcommands


def baselines() -> list:
    return [score(train("hmm-k6", "test"), "test", "HMM K=6 (configs/stem-e2va-units.toml)"),
            score(train("neural", "test", "neural.toml"), "test", "neural + MLPG head (configs/neural.toml)"),
            score(train("bilstm", "test", "bilstm.toml"), "test", "BiLSTM regression (configs/bilstm.toml)")]


# name -> (--set overrides of configs/stem-e2va-units.toml) for a retrained variant, or (base name, {section: {k: v}})
# for a synthesis-time variant of a trained model (no retraining)
VARIANTS = {
    "hmm-k6": (),
    "hmm-k12": ("units.motion_units=12",),
    "hmm-k19": ("units.motion_units=19",),
    "hmm-k32": ("units.motion_units=32",),
}
for _k in (6, 12, 19, 32):
    VARIANTS[f"hmm-k{_k}-s3"] = (f"units.motion_units={_k}", "model.states=3")
    VARIANTS[f"hmm-k{_k}-s7"] = (f"units.motion_units={_k}", "model.states=7")
    VARIANTS[f"hmm-k{_k}-mix"] = (f"units.motion_units={_k}", "model.mixtures.speech=4", "model.mixtures.lips=2",
                                 "model.recognition_mixtures.speech=8")
    VARIANTS[f"hmm-k{_k}-mge"] = (f"units.motion_units={_k}", 'refine.method="mge"')
    VARIANTS[f"hmm-k{_k}-lw03"] = (f"units.motion_units={_k}", "training.lip_stream_weight=0.3")
    VARIANTS[f"hmm-k{_k}-lm2"] = (f"hmm-k{_k}", {"recognition": {"lm_scale": 2.0}})
    VARIANTS[f"hmm-k{_k}-lm10"] = (f"hmm-k{_k}", {"recognition": {"lm_scale": 10.0}})
    VARIANTS[f"hmm-k{_k}-lm20"] = (f"hmm-k{_k}", {"recognition": {"lm_scale": 20.0}})
    VARIANTS[f"hmm-k{_k}-ip"] = (f"hmm-k{_k}", {"recognition": {"insertion_penalty": -20.0}})
    VARIANTS[f"hmm-k{_k}-ip10"] = (f"hmm-k{_k}", {"recognition": {"insertion_penalty": 10.0}})
    VARIANTS[f"hmm-k{_k}-ip20"] = (f"hmm-k{_k}", {"recognition": {"insertion_penalty": 20.0}})
    VARIANTS[f"hmm-k{_k}-traj"] = (f"units.motion_units={_k}", 'refine.method="trajectory"')
    VARIANTS[f"hmm-k{_k}-mge-ip20"] = (f"hmm-k{_k}-mge", {"recognition": {"insertion_penalty": 20.0}})
    VARIANTS[f"hmm-k{_k}-mge-ip10"] = (f"hmm-k{_k}-mge", {"recognition": {"insertion_penalty": 10.0}})
    VARIANTS[f"hmm-k{_k}-nogv"] = (f"hmm-k{_k}", {"generation": {"global_variance": False}})


# direction 2: the labelled-data recipe on pocketsphinx's phones ([units] labels = "pocketsphinx",
# configs/stem-e2va-phones.toml), eVis or all phones as units; "-ps": pocketsphinx recognises at synthesis too
for _inv in ("eVis", "phone"):
    _n = f"ps-{_inv.lower()}"
    VARIANTS[_n] = (f'units.inventory="{_inv}"', 'units.labels="pocketsphinx"', 'units.silence="sil"',
                    "units.motion_units=0")
    VARIANTS[f"{_n}-ps"] = (_n, {"recognition": {"engine": "pocketsphinx"}})
    VARIANTS[f"{_n}-mge"] = VARIANTS[_n] + ('refine.method="mge"',)


# direction 3 as a model kind ([model] kind = "joint", configs/stem-e2va.toml) and what was tried on it:
# per-utterance normalisation (direction 4 on one speaker) and MGE refinement of its conditionals (direction 5)
# Every variant names its covariance floor: the study ran with 0.001 until the floor itself was searched (0.01
# won and is configs/stem-e2va.toml's since), so the earlier variants keep 0.001 and their results stay valid.
_F = ("joint.covariance_floor=0.001",)
JOINT = {
    "joint": _F,
    "joint-ergodic": _F + ('joint.transitions="ergodic"',),
    "joint-cmn": _F + ('joint.normalize="utterance"',),
    "joint-mge": _F + ("joint.refine_epochs=20", "joint.refine_lr=0.002"),
    "joint-mge-mv": _F + ("joint.refine_epochs=30", "joint.refine_lr=0.003",
                          'joint.refine_parameters=["means","variances"]'),
    "joint-ceps24": _F + ("features.n_ceps=24", "features.n_mels=40"),
    "joint-opening": _F + ('features.motion=["opening"]',),
    "joint-stride2": _F + ("joint.context_stride=2",),
    "joint-stride3": _F + ("joint.context_stride=3",),
    "joint-floor01": ("joint.covariance_floor=0.01",),  # = configs/stem-e2va.toml's members before the HMM form
    "joint-floor05": ("joint.covariance_floor=0.05",),
    "joint-floor10": ("joint.covariance_floor=0.1",),
    "joint-floor20": ("joint.covariance_floor=0.2",),
    "joint-m64": ("joint.components=64",),  # with the shipped floor 0.01
    "joint-pca60": ("joint.pca=60",),
    "joint-pca80": ("joint.pca=80",),
    "joint-pca60-floor02": ("joint.pca=60", "joint.covariance_floor=0.02"),
    "joint-pos50": ("joint.position=50",),
    "joint-floor01-ergodic": ('joint.transitions="ergodic"',),  # the HMM form with the shipped floor  # where the frame lies relative to the voiced speech (joint.position)
}

# [model] kind = "ensemble" (configs/stem-e2va.toml: three joint models with the floor 0.01 and three BiLSTM
# regressions, seeds 0-2 each, trajectories averaged and their spread restored to the members'); a seed suffix N
# moves every member's seed by N x (models per kind), so that no two runs share a member. The study ran its joint
# and ensemble variants with the GMM's per-frame posteriors (_GMM, prepended to every such variant's settings) until
# the ergodic ensemble tied and the shipped configs took the HMM form: "ensemble-ergodic" is them as shipped.
_GMM = 'joint.transitions="none"'
ENSEMBLE = {
    "ensemble": (),
    "ensemble-s1": ("ensemble.seeds=1",),
    "ensemble-none": ('ensemble.spread="none"',),
    "ensemble-pca60": ("joint.pca=60",),
    "ensemble-pos50": ("joint.position=50",),
    "ensemble-ergodic": ('joint.transitions="ergodic"',),  # the joint members in their HMM form
}
# synthesis-time variants of trained ensembles (no retraining): the fused spread scaled to the training
# utterances' global variance instead of the members' spread
VARIANTS["ensemble-ergodic-gv"] = ("ensemble-ergodic", {"ensemble": {"spread": "gv"}})


# BiLSTM regressions (configs/bilstm.toml) with other [neural] settings: the ensemble's BiLSTM members searched
BILSTM = {
    "bl-drop3": ("neural.dropout=0.3",),
    "bl-wd": ("neural.weight_decay=0.0001",),
    "bl-h32": ("neural.hidden=32",),
    "bl-h128": ("neural.hidden=128",),
    "bl-gru": ('neural.encoder="bigru"',),
    "bl-l3": ("neural.layers=3",),
    "bl-warp10": ("neural.time_warp=0.1",),
    "bl-warp20": ("neural.time_warp=0.2",),
    "bl-corr05": ("neural.correlation_weight=0.5",),
    "bl-corr1": ("neural.correlation_weight=1.0",),
    "bl-ceps24": ("features.n_ceps=24", "features.n_mels=40"),  # a richer front end (24 mel-cepstra)
    "bl-conformer": ('neural.encoder="conformer"',),  # convolution-augmented self-attention instead of the BiLSTM
}


def build(name: str, split: str) -> Path:
    if name.split("-seed")[0] in BILSTM:
        base, _, seed = name.partition("-seed")
        return train(name, split, "bilstm.toml", BILSTM[base] + (f"neural.seed={int(seed or 0)}", "neural.progress=false"))
    if name.split("-seed")[0] in ("neural", "bilstm"):  # neural, bilstm, bilstm-seed1, ...
        kind, _, seed = name.partition("-seed")
        sets = ("neural.progress=false",) + ((f"neural.seed={int(seed)}",) if seed else ())
        return train(name, split, f"{kind}.toml", sets)
    if name.split("-seed")[0] in ENSEMBLE:  # [model] kind = "ensemble"
        base, _, seed = name.partition("-seed")
        sets = (_GMM,) + ENSEMBLE[base] + ("neural.progress=false",)
        if seed:
            step = 1 if "ensemble.seeds=1" in sets else 3
            sets += (f"joint.seed={int(seed) * step}", f"neural.seed={int(seed) * step}")
        return train(name, split, "stem-e2va.toml", sets)
    if name.split("-seed")[0] in JOINT:  # [model] kind = "joint"
        base, _, seed = name.partition("-seed")
        sets = ('model.kind="joint"', _GMM) + JOINT[base]  # one joint model (configs/stem-e2va.toml is an ensemble of them)
        return train(name, split, "stem-e2va.toml", sets + ((f"joint.seed={int(seed)}",) if seed else ()))
    if name == "study-config":  # experiments/configs/stem-e2va-study.toml as written (must equal hmm-k12-mge-ip10)
        return train(name, split, "stem-e2va-study.toml")
    if "-seed" in name:  # an HMM variant with another training.seed (the motion units' k-means)
        base, _, seed = name.partition("-seed")
        spec = VARIANTS[base]
        if len(spec) == 2 and isinstance(spec[1], dict):
            return variant(build(f"{spec[0]}-seed{seed}", split), f"{split}-{name}", **spec[1])
        return train(name, split, "stem-e2va-units.toml", tuple(spec) + (f"training.seed={int(seed)}",))
    spec = VARIANTS[name]
    if len(spec) == 2 and isinstance(spec[1], dict):
        base = build(spec[0], split)
        return variant(base, f"{split}-{name}", **spec[1])
    return train(name, split, "stem-e2va-units.toml", spec)


def search(todo) -> list:
    """Variants trained on texts 01-11 and scored on texts 12-13 (the validation split)."""
    todo = todo or ["hmm-k6", "hmm-k12", "hmm-k19", "hmm-k32"]
    return [score(build(n, "val"), "val", n) for n in todo]


def final(todo) -> list:
    """Variants trained on texts 01-13 and scored on the test texts 14-16."""
    return [score(build(n, "test"), "test", n) for n in todo]


# ------------------------------------------------------------------------------------------------ joint-density GMM


def _gmm_features() -> dict:
    """Per utterance: speech statics (12 mel-cepstra + energy, log F0 with unvoiced frames interpolated, voicing)
    from torchlip's front end, and the lips (opening, width; |UL-LL|, |LC-RC| from the .mat at 100 Hz, as
    stem_eval.py reads the opening), cropped to a common length. Cached in models/study/gmm-features.npz."""
    cache = MODELS / "gmm-features.npz"
    if cache.exists():
        z = np.load(cache)
        return {k[2:]: (z[k], z["L_" + k[2:]]) for k in z.files if k.startswith("S_")}
    import scipy.io as sio
    import scipy.signal as ss
    import soundfile as sf
    import torch
    from torchlip.features.frontend import FeatureConfig, waveform_features

    torch.set_num_threads(1)
    cfg = FeatureConfig()
    out = {}
    for p in sorted((STEM / "wavfiles").glob("*.wav")):
        n = p.stem
        x, sr = sf.read(str(p), dtype="float32")
        st = waveform_features(torch.from_numpy(x if x.ndim == 1 else x[:, 0]), sr, cfg)
        ceps = st.speech[:, : cfg.n_ceps + 1].double().numpy()
        v = st.lf0_voiced[:, 0].numpy()
        lf0 = st.lf0[:, 0].double().numpy()
        t = np.arange(len(lf0))
        lf0 = np.interp(t, t[v], lf0[v]) if v.any() else np.zeros_like(lf0)
        speech = np.column_stack([ceps, lf0, v.astype(float)])
        a = sio.loadmat(str(STEM / "matfiles" / f"{n}.mat"))[n]
        lips = np.column_stack([ss.resample_poly(np.linalg.norm(a[:, i:i + 3] - a[:, j:j + 3], axis=1), 2, 5,
                                                 padtype="line") for i, j in ((0, 6), (12, 18))])
        T = min(len(speech), len(lips))
        out[n] = (speech[:T], lips[:T])
    np.savez(cache, **{f"S_{k}": v[0] for k, v in out.items()}, **{f"L_{k}": v[1] for k, v in out.items()})
    return out


def _context(x: np.ndarray, k: int) -> np.ndarray:
    pad = np.concatenate([np.repeat(x[:1], k, 0), x, np.repeat(x[-1:], k, 0)])
    return np.concatenate([pad[i: i + len(x)] for i in range(2 * k + 1)], axis=1)


def gmm(split: str, components: int, context: int, pca: int, gv: bool, seed: int = 0) -> dict:
    """Joint-density GMM mapping (Toda, Black & Tokuda 2008): z = PCA of the standardised speech statics with
    +-context frames; y = lips static + delta + delta-delta (torchlip's windows); full-covariance GMM on [z; y]
    (sklearn, EM, seed 0); conversion: per-frame posteriors P(m | z), conditional means E[y | z, m] and the
    diagonals of the conditional covariances, then MLPG over the mixture by EM (torchlip.functional.mlpg_em),
    or, with GV, torchlip.functional.mlpg_gv on the posterior-weighted statistics with the training
    utterances' global variance of the static lips. Scored with stem_eval.py's definitions."""
    import torch
    from scipy.special import logsumexp
    from sklearn.decomposition import PCA
    from sklearn.mixture import GaussianMixture
    from torchlip.functional import mlpg_em, mlpg_gv
    from torchlip.windows import DELTA_WINDOWS, apply_windows

    name = f"{split}-jdgmm-m{components}-k{context}-p{pca}" + ("-gv" if gv else "") + (f"-seed{seed}" if seed else "")
    res = RESULTS / f"{name}.json"
    if res.exists():
        r = json.loads(res.read_text())
        print(_line(r))
        return r
    torch.set_num_threads(1)
    t0 = time.time()
    feats = _gmm_features()
    train_ids, test_ids = names(split)
    train_ids = [n for n in train_ids if n in feats]
    sp = np.concatenate([feats[n][0] for n in train_ids])
    mu, sd = sp.mean(0), sp.std(0) + 1e-8

    def zfeat(n):
        return _context((feats[n][0] - mu) / sd, context)

    def yfeat(n):
        return apply_windows(torch.from_numpy(feats[n][1]), DELTA_WINDOWS).numpy()

    Z = np.concatenate([zfeat(n) for n in train_ids])
    pc = PCA(pca, random_state=0).fit(Z)
    Zp = pc.transform(Z)
    zs = Zp.std(0)
    Zp /= zs
    Y = np.concatenate([yfeat(n) for n in train_ids])
    ym, ys = Y.mean(0), Y.std(0)
    J = np.column_stack([Zp, (Y - ym) / ys])
    g = GaussianMixture(components, covariance_type="full", reg_covar=1e-3, max_iter=200, random_state=seed).fit(J)
    P, D = pca, Y.shape[1]
    mz, my = g.means_[:, :P], g.means_[:, P:]
    Szz, Syz, Syy = g.covariances_[:, :P, :P], g.covariances_[:, P:, :P], g.covariances_[:, P:, P:]
    Szz_inv = np.linalg.inv(Szz)
    A = np.einsum("myp,mpq->myq", Syz, Szz_inv)  # (M, D, P) regression matrices
    Dcov = Syy - np.einsum("myq,mwq->myw", A, Syz)  # conditional covariances
    prec = 1.0 / (np.einsum("myy->my", Dcov) * ys ** 2)  # diagonal precisions in mm units
    _, logdet = np.linalg.slogdet(Szz)
    gv_v = np.stack([feats[n][1].var(0) for n in train_ids])
    gv_mean, gv_prec = torch.from_numpy(gv_v.mean(0)), torch.from_numpy(1.0 / gv_v.var(0))
    train_s = time.time() - t0

    def convert(n):
        z = pc.transform(zfeat(n)) / zs  # (T, P)
        d = z[:, None, :] - mz[None]  # (T, M, P)
        maha = np.einsum("tmp,mpq,tmq->tm", d, Szz_inv, d)
        logp = np.log(g.weights_)[None] - 0.5 * (maha + logdet[None] + P * np.log(2 * np.pi))
        logpost = logp - logsumexp(logp, 1, keepdims=True)
        cm = my[None] + np.einsum("myp,tmp->tmy", A, d)  # (T, M, D) normalised
        cm = cm * ys + ym
        T = len(z)
        if not gv:
            c, _ = mlpg_em(torch.from_numpy(logpost)[None], torch.from_numpy(cm)[None],
                           torch.from_numpy(prec)[None, None].expand(1, T, components, D).contiguous(), DELTA_WINDOWS)
        else:
            w = np.exp(logpost)
            pbar = w @ prec  # (T, D)
            mbar = np.einsum("tm,my,tmy->ty", w, prec, cm) / pbar
            c = mlpg_gv(torch.from_numpy(mbar)[None], torch.from_numpy(pbar)[None], gv_mean, gv_prec, DELTA_WINDOWS)
        trajs[n] = c[0, :, 0].double().numpy()
        return trajs[n]

    trajs = {}
    r = {"name": name, "label": f"joint-density GMM M={components} +-{context} PCA-{pca}" + (" + GV" if gv else "") + (f" (seed {seed})" if seed else ""),
         "split": split, "train_s": train_s, "stem": stem_figures(split, convert), "eval": None,
         "gmm_converged": bool(g.converged_), "gmm_iterations": int(g.n_iter_)}
    r["metrics"] = metrics_figures(split, trajs)
    np.savez_compressed(MODELS / f"{name}.npz", **trajs)
    RESULTS.mkdir(parents=True, exist_ok=True)
    res.write_text(json.dumps(r, indent=1))
    print(_line(r), flush=True)
    return r


# ------------------------------------------------------------------------------------------------ report


# ------------------------------------------------------------------------------------------------ fusion

_SEEDS = ("", "-seed1", "-seed2")


def _trajectories(model_name: str, split: str) -> dict:
    """id -> (T,) opening of a trained model directory on a split's scored utterances (cached in memory)."""
    key = (model_name, split)
    if key not in _TRAJ:
        f = model_opening(build(model_name, split))
        _TRAJ[key] = {n: f(n) for n in names(split)[1]}
    return _TRAJ[key]


_TRAJ: dict = {}


def fusion(split: str, name: str, members: list, weights=None, spread: str = "members") -> dict:
    """The trajectories of trained model directories fused with torchlip.ensemble.fuse_trajectories (what
    ``[model] kind = "ensemble"`` does at synthesis), without training an ensemble: for the weight, spread and
    member-family variants. ``spread = "training"``: the mean's spread scaled to the training utterances'
    mean per-utterance standard deviation of the reference opening instead of the members' (not in the
    library). Scored like the GMM rows (stem figures; evaluate.py's closure definition on stem_eval's opening)."""
    import torch
    from torchlip.ensemble import fuse_trajectories

    res = RESULTS / f"{split}-{name}.json"
    if res.exists():
        r = json.loads(res.read_text())
        print(_line(r))
        return r
    parts = [_trajectories(m, split) for m in members]
    target = float(np.mean([_opening(n).std() for n in names(split)[0]]))
    trajs = {}
    for n in names(split)[1]:
        T = min(len(p[n]) for p in parts)
        y = torch.from_numpy(np.stack([p[n][:T] for p in parts]))[..., None]  # (K, T, 1)
        out = fuse_trajectories(y, weights, "none" if spread == "training" else spread)[:, 0].numpy()
        if spread == "training":
            out = out.mean() + (out - out.mean()) * target / out.std()
        trajs[n] = out
    r = {"name": f"{split}-{name}", "label": name, "split": split, "train_s": None, "members": members,
         "weights": weights, "spread": spread, "stem": stem_figures(split, lambda n: trajs[n]),
         "metrics": metrics_figures(split, trajs)}
    RESULTS.mkdir(parents=True, exist_ok=True)
    res.write_text(json.dumps(r, indent=1))
    print(_line(r), flush=True)
    return r


def fusions() -> None:
    """The fusion variants of the validation split, each over the three seeds' members (seed suffix = the
    members' seed); "3+3": all three seeds of both families in one ensemble."""
    joint, bilstm = "joint-floor01", "bilstm"
    for i, s in enumerate(_SEEDS):
        sfx = f"-seed{i}" if i else ""
        fusion("val", f"fuse-jb{sfx}", [joint + s, bilstm + s])
        fusion("val", f"fuse-jb-mean{sfx}", [joint + s, bilstm + s], spread="none")
        fusion("val", f"fuse-jb-w03{sfx}", [joint + s, bilstm + s], [0.3, 0.7])
        fusion("val", f"fuse-jb-w07{sfx}", [joint + s, bilstm + s], [0.7, 0.3])
        fusion("val", f"fuse-jbn{sfx}", [joint + s, bilstm + s, "neural" + s])
        fusion("val", f"fuse-jn{sfx}", [joint + s, "neural" + s])
    three = [joint + s for s in _SEEDS] + [bilstm + s for s in _SEEDS]
    fusion("val", "fuse-3+3", three)
    fusion("val", "fuse-3+3-training", three, spread="training")
    fusion("val", "fuse-3+3+3-neural", three + ["neural" + s for s in _SEEDS])
    for b in ("bl-drop3", "bl-wd", "bl-h32", "bl-h128", "bl-gru", "bl-l3"):
        for i, s in enumerate(_SEEDS):
            fusion("val", f"fuse-j-{b}{f'-seed{i}' if i else ''}", [joint + s, b + s])
        fusion("val", f"fuse-3+3-{b}", [joint + s for s in _SEEDS] + [b + s for s in _SEEDS])


def table() -> str:
    rows = [json.loads(p.read_text()) for p in sorted(RESULTS.glob("*.json"))]
    head = ("| split | model | closure F1 / recall / precision (stem_eval) | r (opening, per utt.) | range ratio | "
            "evaluate.py --thresholds set F1 / recall / precision | pooled r | RMSE (mm) | closings matched / ref / synth "
            "(evaluate.py) | training time (s) |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    lines = []
    for split in ("val", "test"):
        for r in [r for r in rows if r["split"] == split]:
            s, e = r["stem"], r.get("eval") or {}
            m = r.get("metrics")
            ev = (f"{100 * e['closure_f1']:.1f} / {100 * e['closure_recall']:.1f} / {100 * e['closure_precision']:.1f}"
                  if e else (f"{100 * m['closure_f1']:.1f} / {100 * m['closure_recall']:.1f} / "
                             f"{100 * m['closure_precision']:.1f} *" if m else "–"))
            pr = f"{e['correlation']:.3f}" if e.get("correlation") is not None else "–"
            rep = REPORTS / r["name"] / "report.json"
            if rep.exists():
                rj = json.loads(rep.read_text())
                cc = rj["closure_counts"]
                pr += f" | {rj['rmse']['opening']:.2f} | {cc['matched']} / {cc['reference_closings']} / {cc['synthesised_closings']}"
            elif m:
                pr += f" | – | {m['counts'][0]} / {m['counts'][1]} / {m['counts'][2]} *"
            else:
                pr += " | – | –"
            t = f"{r['train_s']:.0f}" if r.get("train_s") is not None else "–"
            lines.append(f"| {split} | {r['label']} | {s['f1']:.1f} / {s['recall']:.1f} / {s['precision']:.1f} | "
                         f"{s['r_open']:.3f} | {s['range_ratio']:.3f} | {ev} | {pr} | {t} |")
    # mean [min, max] over seeds: rows whose names differ only by a -seedN suffix (no suffix: seed 0)
    groups = {}
    for r in rows:
        groups.setdefault((r["split"], r["name"].split("-seed")[0]), []).append(r)
    spread = ["", "Over seeds (training.seed / neural.seed / the GMM's EM seed; 0, 1, 2): mean [min, max].", "",
              "| split | model | seeds | stem F1 | stem recall | r (per utt.) | evaluate.py F1 (* for the GMM) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for (split, base), rs in sorted(groups.items(), key=lambda kv: (kv[0][0] != "val", kv[0][1])):
        if len(rs) < 2:
            continue

        def agg(vals, fmt):
            return f"{fmt.format(np.mean(vals))} [{fmt.format(min(vals))}, {fmt.format(max(vals))}]"

        ev = [100 * (r.get("eval") or r.get("metrics"))["closure_f1"] for r in rs if r.get("eval") or r.get("metrics")]
        ev = ev if len(ev) == len(rs) else []
        spread.append(f"| {split} | {base} | {len(rs)} | {agg([r['stem']['f1'] for r in rs], '{:.1f}')} | "
                      f"{agg([r['stem']['recall'] for r in rs], '{:.1f}')} | {agg([r['stem']['r_open'] for r in rs], '{:.3f}')} | "
                      f"{agg(ev, '{:.1f}') if ev else '–'} |")
    text = ("# STEM-E2VA CXY: the HMM recipe and its variants (experiments/real.py)\n\n"
            "val: trained on texts 01-11, scored on texts 12-13 (14 utterances); test: trained on texts 01-13, "
            "scored on texts 14-16 (21 utterances). stem_eval figures: one threshold (15th percentile of the "
            "training openings), onsets within +-2 frames; on the test split identical to "
            "../shared/tools/stem_eval.py's output (recorded beside them in models/study/results/). "
            "* (GMM, no model directory): evaluate.py's set-threshold closure definition (torchlip.metrics) applied "
            "to stem_eval's reference opening (|UL-LL| from the .mat) rather than torchlip's lip features.\n\n"
            f"{head}\n" + "\n".join(lines) + "\n" + "\n".join(spread) + "\n")
    REPORTS.mkdir(parents=True, exist_ok=True)
    (REPORTS / "real.md").write_text(text)
    print(text)
    return text


def calibrate(todo) -> None:
    """metrics_figures (the GMM rows' evaluate.py-like column) on model directories, beside evaluate.py's own
    figures: how much the reference opening (stem_eval's vs torchlip's lip features) moves the number."""
    for n in todo or ["test-hmm-k6", "test-bilstm"]:
        split = n.split("-")[0]
        f = model_opening(MODELS / n)
        trajs = {i: f(i) for i in names(split)[1]}
        m = metrics_figures(split, trajs)
        e = json.loads((RESULTS / f"{n}.json").read_text())["eval"]
        print(f"{n}: on stem_eval's reference F1 {100 * m['closure_f1']:.1f} R {100 * m['closure_recall']:.1f} "
              f"P {100 * m['closure_precision']:.1f} (matched/ref/synth {m['counts']}); evaluate.py F1 "
              f"{100 * e['closure_f1']:.1f} R {100 * e['closure_recall']:.1f} P {100 * e['closure_precision']:.1f}")


def study() -> None:
    """Everything this study ran, in order (finished models and results are reused)."""
    prepare()
    baselines()
    search(["hmm-k6", "hmm-k12", "hmm-k19", "hmm-k32", "bilstm", "neural",
            "hmm-k12-lm2", "hmm-k12-lm10", "hmm-k12-lm20", "hmm-k12-ip", "hmm-k12-nogv", "hmm-k19-lm10", "hmm-k32-lm10",
            "hmm-k12-ip10", "hmm-k12-ip20", "hmm-k12-s7", "hmm-k12-s3", "hmm-k12-mix", "hmm-k12-lw03", "hmm-k12-mge",
            "hmm-k12-mge-ip10", "hmm-k12-mge-ip20", "hmm-k19-mge", "hmm-k12-traj",
            "hmm-k6-mge", "hmm-k6-mge-ip10", "hmm-k6-ip10"])
    for kw in (dict(), dict(gv=False), dict(components=64), dict(context=10, pca=60)):
        a = dict(components=32, context=5, pca=40, gv=True)
        a.update(kw)
        gmm("val", **a)
    final(["hmm-k12", "hmm-k12-mge", "hmm-k12-mge-ip10"])
    gmm("test", 32, 5, 40, True)
    gmm("test", 64, 5, 40, True)
    final(["hmm-k6-seed1", "hmm-k12-mge-ip10-seed1", "bilstm-seed1", "hmm-k6-seed2", "hmm-k12-mge-ip10-seed2",
           "bilstm-seed2"])
    for seed in (1, 2):
        gmm("test", 32, 5, 40, True, seed)
    search(["hmm-k6-seed1", "hmm-k12-mge-ip10-seed1", "hmm-k6-seed2", "hmm-k12-mge-ip10-seed2"])
    final(["study-config"])
    calibrate(["test-hmm-k6", "test-bilstm"])
    gmm("val", 32, 3, 30, True)
    gmm("val", 16, 5, 40, True)
    for seed in (0, 1, 2):
        gmm("test", 32, 3, 30, True, seed)
    # direction 2: the labelled-data recipe on pocketsphinx's phones
    search(["ps-evis", "ps-phone", "ps-evis-ps", "ps-phone-ps", "ps-phone-mge"])
    final(["ps-phone"])
    # direction 3 as a model kind: the joint-density GMM and its ergodic-HMM form, 3 seeds each
    search(["joint", "joint-seed1", "joint-seed2", "joint-ergodic", "joint-ergodic-seed1", "joint-ergodic-seed2"])
    final(["joint", "joint-seed1", "joint-seed2", "joint-ergodic", "joint-ergodic-seed1", "joint-ergodic-seed2"])
    # direction 4 (per-utterance normalisation) and direction 5 (MGE) on the joint model, validation split
    search(["joint-cmn", "joint-cmn-seed1", "joint-cmn-seed2", "joint-mge", "joint-mge-seed1", "joint-mge-seed2",
            "joint-mge-mv", "joint-mge-mv-seed1", "joint-mge-mv-seed2"])
    # richer cepstra (24 from 40 mel bands) and wider speech windows (context frames 2 or 3 apart)
    search([f"{b}{s}" for b in ("joint-ceps24", "joint-stride2", "joint-stride3", "joint-opening")
            for s in ("", "-seed1", "-seed2")])
    # the covariance floor (0.001 until then): 0.01 won all three validation figures, then the finals
    search([f"joint-floor{f}{s}" for f in ("01", "05", "10", "20") for s in ("", "-seed1", "-seed2")])
    final(["joint-floor01", "joint-floor01-seed1", "joint-floor01-seed2"])
    # with the floor 0.01: more components, more principal components
    search([f"{b}{s}" for b in ("joint-m64", "joint-pca60", "joint-pca80", "joint-pca60-floor02")
            for s in ("", "-seed1", "-seed2")])
    # fusing joint models with BiLSTMs ([model] kind = "ensemble"): the fusion variants from the members'
    # trajectories, then the ensembles as trained by train.py, and the finals
    search(["bilstm", "bilstm-seed1", "bilstm-seed2", "neural-seed1", "neural-seed2"]
           + [f"{b}{s}" for b in BILSTM for s in _SEEDS])
    fusions()
    search([f"{b}{s}" for b in ("ensemble", "ensemble-s1", "ensemble-pca60") for s in _SEEDS])
    # the joint members in their HMM form (ergodic), with the shipped floor, alone and fused
    search([f"joint-floor01-ergodic{s}" for s in _SEEDS])
    for i, s in enumerate(_SEEDS):
        fusion("val", f"fuse-jerg-b{f'-seed{i}' if i else ''}", ["joint-floor01-ergodic" + s, "bilstm" + s])
    fusion("val", "fuse-3+3-jerg", ["joint-floor01-ergodic" + s for s in _SEEDS] + ["bilstm" + s for s in _SEEDS])
    # BiLSTM members trained on time-warped utterances or with a correlation term, alone and fused
    for b in ("bl-warp10", "bl-warp20", "bl-corr05", "bl-corr1"):
        search([f"{b}{s}" for s in _SEEDS])
        for i, s in enumerate(_SEEDS):
            fusion("val", f"fuse-j-{b}{f'-seed{i}' if i else ''}", ["joint-floor01" + s, b + s])
        fusion("val", f"fuse-3+3-{b}", ["joint-floor01" + s for s in _SEEDS] + [b + s for s in _SEEDS])
    # where the frame lies relative to the voiced speech, as joint statics, alone and fused
    search([f"joint-pos50{s}" for s in _SEEDS])
    for i, s in enumerate(_SEEDS):
        fusion("val", f"fuse-jpos-b{f'-seed{i}' if i else ''}", ["joint-pos50" + s, "bilstm" + s])
    fusion("val", "fuse-3+3-jpos", ["joint-pos50" + s for s in _SEEDS] + ["bilstm" + s for s in _SEEDS])
    final(["bilstm", "ensemble", "ensemble-seed1", "ensemble-seed2"])
    # the ensemble with its joint members in their HMM form, trained by train.py: tied on the validation split,
    # so the shipped configs take the HMM form (ENSEMBLE["ensemble"] then is the ergodic ensemble as well)
    search([f"ensemble-ergodic{s}" for s in _SEEDS])
    final([f"joint-floor01-ergodic{s}" for s in _SEEDS] + [f"ensemble-ergodic{s}" for s in _SEEDS])
    # the fused spread scaled to the training utterances' global variance ([ensemble] spread = "gv")
    search([f"ensemble-ergodic-gv{s}" for s in _SEEDS])
    final([f"ensemble-ergodic-gv{s}" for s in _SEEDS])
    # a richer front end for the BiLSTM alone (24 mel-cepstra from 40 mel bands)
    search([f"bl-ceps24{s}" for s in _SEEDS])
    # the conformer encoder instead of the BiLSTM (alone)
    search([f"bl-conformer{s}" for s in _SEEDS])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("command", choices=["prepare", "baselines", "search", "final", "gmm", "table", "study", "calibrate",
                                        "fusions"])
    ap.add_argument("names", nargs="*")
    ap.add_argument("--split", default="val", choices=["val", "test"])
    ap.add_argument("--components", type=int, default=32)
    ap.add_argument("--context", type=int, default=5)
    ap.add_argument("--pca", type=int, default=40)
    ap.add_argument("--gv", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="gmm: the EM initialisation's seed")
    a = ap.parse_args(argv)
    if a.command == "prepare":
        print(prepare())
    elif a.command == "baselines":
        baselines()
    elif a.command == "search":
        search(a.names)
    elif a.command == "final":
        final(a.names)
    elif a.command == "calibrate":
        calibrate(a.names)
    elif a.command == "study":
        study()
    elif a.command == "fusions":
        fusions()
    elif a.command == "gmm":
        gmm(a.split, a.components, a.context, a.pca, bool(a.gv), a.seed)
    table()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
