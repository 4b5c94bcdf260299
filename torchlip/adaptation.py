"""Adaptation of a model trained on several speakers to a new one: ``train.py --adapt MODEL --data NEW --out M2``.

    python train.py --adapt models/pooled --data path/to/new-speaker --out models/new-speaker
    torchlip.adapt("models/pooled", "path/to/new-speaker", "models/new-speaker", tau=20)

The model must have been trained with per-speaker normalisation (several ``--data`` folders, or
``[corpus] speaker_norm = "speaker"``: ``model.json`` ``corpus.speakers``). The new folder (one speaker) is
split by the model's ``[corpus] test_glob`` (``overrides`` such as ``corpus.test_glob=[...]`` and
``corpus.max_utterances=N`` apply), screened as in training, and its speaker's moments are computed from its
training utterances (:mod:`torchlip.corpus.speakers`), which maps its speech and lips onto the model's pooled
reference. Then, per kind:

* ``joint``: MAP adaptation of the mixture's Gaussian means and (``covariances``, the default) full covariances
  with prior weight ``tau`` frames (:func:`torchlip.joint.adapt.map_adapt`; docs/speakers.md measures both);
* ``neural``: up to ``epochs`` more epochs from the trained weights at ``lr_factor`` times the learning rate,
  the best on the new speaker's validation utterances kept (the normalisation and GV statistics of the pooled
  model are kept; 20 epochs at the trained rate won over 5 at a tenth, docs/speakers.md);
* ``ensemble``: every member adapted by its kind, the ensemble reassembled with the same weights and spread.

The adapted model folder records the new speaker among ``corpus.speakers`` (so its synthesis maps the lips
back to that speaker's range), ``corpus`` the new folder's split, and ``training.adapted_from``.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
from pathlib import Path
from typing import Callable, Sequence, Union

__all__ = ["adapt"]


def _splits(cfg, meta: dict, model_dir: Path, log):
    """The new folder's screened splits, normalised onto the model's reference with the new speaker's moments."""
    from torchlip.corpus.screen import screened_splits
    from torchlip.corpus.speakers import SpeakerNorm, speaker_stats

    norm = SpeakerNorm.from_dict(meta["corpus"]["speakers"], f"{model_dir}/model.json corpus.speakers")
    splits = screened_splits(cfg, log)
    names = sorted({u.speaker for u in splits.train_utterances})
    if len(names) != 1:
        raise ValueError(f"{cfg.corpus.root}: adaptation is to one speaker; its training utterances are of {names}")
    lips = {f.lip_names[: len(f.lip_names) // len(splits.feature_config.windows)] for f in splits.train}
    want = tuple(meta["lip_names"])
    for names_ in lips:
        missing = [n for n in want if n not in names_]
        if missing:
            raise ValueError(f"{cfg.corpus.root}: its lip features {list(names_)} lack the model's {missing}")
    S = splits.train[0].speech.shape[1] // len(splits.feature_config.windows)
    if S + 1 != norm.reference.speech_mean.shape[0]:
        raise ValueError(f"{cfg.corpus.root}: {S} speech statics, the model's speakers have "
                         f"{norm.reference.speech_mean.shape[0] - 1}")
    st = speaker_stats(splits.train, S, norm.lip_names)
    if st.lip_mean is None:
        raise ValueError(f"{cfg.corpus.root}: no valid lip frames in the training utterances to adapt to")
    norm = norm.with_speaker(names[0], st)
    splits.train = [norm.normalize_features(f, st) for f in splits.train]
    splits.test = [norm.normalize_features(f, st) for f in splits.test]
    splits.speakers = norm
    log(f"adapt: speaker {names[0]!r}, {len(splits.train)} training utterances"
        + (" (a speaker the model was trained on: its moments replaced)" if names[0] in meta["corpus"]["speakers"]["speakers"] else ""))
    return splits


def _record(meta: dict, splits, model_dir: Path, how: dict, metrics) -> dict:
    from torchlip.evaluation.report import to_json

    out = copy.deepcopy(meta)
    out["corpus"] = splits.record()
    out["screening"] = splits.screening
    out["training"] = {"adapted_from": str(model_dir), **how, "fit_ids": [f.id for f in splits.train],
                       "pooled": meta.get("training")}
    out["metrics"] = {"test": to_json(metrics)}
    return out


def _adapt_joint(model_dir: Path, meta: dict, splits, out: Path, tau: float, iterations: int, covariances: bool,
                 log) -> Path:
    from torchlip.evaluation.heldout import evaluate_split, split_summary
    from torchlip.io import atomic_dir
    from torchlip.joint.adapt import map_adapt
    from torchlip.joint.train import joint_items
    from torchlip.synthesis import LipSynthesizer

    synth = LipSynthesizer.load(model_dir)
    jc, fc, motion = synth.model.config, splits.feature_config, list(meta["lip_names"])
    args = (motion, fc.windows, fc.n_ceps, jc.normalize, jc.position)
    info = map_adapt(synth.model, joint_items(splits.train, *args), tau, iterations, log, covariances)
    metrics = evaluate_split(synth, joint_items(splits.test, *args))
    log(split_summary(metrics, motion))
    synth.meta = _record(meta, splits, model_dir, {"method": "map", "tau": tau, "iterations": iterations,
                                                          "covariances": covariances, **info},
                         metrics)
    with atomic_dir(out) as tmp:
        synth.save(tmp)
    return out


def _adapt_neural(model_dir: Path, meta: dict, cfg, splits, out: Path, epochs: int, lr_factor: float, log) -> Path:
    from torchlip.io import atomic_write_text
    from torchlip.nn.train import train_neural
    from torchlip.synthesis import LipSynthesizer

    init = LipSynthesizer.load(model_dir).model.state_dict()
    mc = copy.deepcopy(cfg)
    ncfg = mc.kind_section("neural")
    ncfg.epochs, ncfg.learning_rate = int(epochs), ncfg.learning_rate * float(lr_factor)
    train_neural(mc, out, log=log, progress=False, splits=splits, init=init)
    m = json.loads((out / "model.json").read_text())
    m["training"] = {"adapted_from": str(model_dir), "method": "fine-tune", "epochs": int(epochs),
                     "learning_rate": ncfg.learning_rate, **m.get("training", {}), "pooled": meta.get("training")}
    m["config"] = meta["config"]  # the pooled model's recipe (the epochs above are the fine-tuning's)
    atomic_write_text(out / "model.json", json.dumps(m, indent=1, sort_keys=True))
    return out


def _adapt_ensemble(model_dir: Path, meta: dict, cfg, splits, out: Path, opts: dict, log) -> Path:
    from torchlip.corpus.frames import frame_items
    from torchlip.ensemble.synthesizer import EnsembleLipSynthesizer
    from torchlip.evaluation.data import config_of
    from torchlip.evaluation.heldout import evaluate_split, split_summary
    from torchlip.io import atomic_dir, checkpoint_dir
    from torchlip.modeldir import read_model_json
    from torchlip.synthesis import LipSynthesizer

    stage = checkpoint_dir(out) / "members"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    entries = meta.get("members") or []
    for e in entries:
        src = model_dir / e["dir"]
        mm = read_model_json(src)
        log(f"adapt: member {e['dir']} ({mm['kind']})")
        _adapt_kind(src, mm, config_of(mm), splits, stage / Path(e["dir"]).name, opts, log)
    members = [LipSynthesizer.load(stage / Path(e["dir"]).name) for e in entries]
    spread = ((meta.get("config") or {}).get("ensemble") or {}).get("spread", "members")
    synth = EnsembleLipSynthesizer(members, [float(e["weight"]) for e in entries], spread)
    metrics = evaluate_split(synth, frame_items(splits.test, list(meta["lip_names"])))
    log(split_summary(metrics, list(meta["lip_names"]), f", the ensemble of {len(members)}"))
    synth.meta = _record(meta, splits, model_dir, {"method": "members", **opts}, metrics)
    with atomic_dir(out) as tmp:
        synth.save(tmp, member_dirs=[stage / Path(e["dir"]).name for e in entries])
    shutil.rmtree(checkpoint_dir(out), ignore_errors=True)
    return out


def _adapt_kind(model_dir: Path, meta: dict, cfg, splits, out: Path, opts: dict, log) -> Path:
    kind = meta.get("kind")
    if kind == "joint":
        return _adapt_joint(model_dir, meta, splits, out, opts["tau"], opts["iterations"], opts["covariances"], log)
    if kind == "neural":
        return _adapt_neural(model_dir, meta, cfg, splits, out, opts["epochs"], opts["lr_factor"], log)
    if kind == "ensemble":
        return _adapt_ensemble(model_dir, meta, cfg, splits, out, opts, log)
    raise ValueError(f"{model_dir}: a {kind!r} model cannot be adapted (joint, neural and ensemble models can)")


def adapt(model_dir: Union[str, os.PathLike], data: Union[str, os.PathLike], out: Union[str, os.PathLike], *,
          tau: float = 20.0, iterations: int = 3, covariances: bool = True, epochs: int = 20, lr_factor: float = 1.0,
          overrides: Sequence[str] = (), log: Callable[[str], None] = print) -> Path:
    """Adapt the model in ``model_dir`` to the speaker of the corpus folder ``data`` and write ``out`` (see the
    module docstring); returns ``out``. Errors are :class:`ValueError` naming the folder or file."""
    from torchlip.config import apply_overrides, config_from_dict
    from torchlip.evaluation.data import config_of
    from torchlip.modeldir import read_model_json

    model_dir, out = Path(model_dir), Path(out)
    meta = read_model_json(model_dir)
    if not (meta.get("corpus") or {}).get("speakers"):
        raise ValueError(f"{model_dir}: trained without per-speaker normalisation (model.json has no "
                         "corpus.speakers); train it on several --data folders, or with --set "
                         "'corpus.speaker_norm=\"speaker\"', to adapt it")
    cfg = config_of(meta)
    if overrides:
        cfg = config_from_dict(apply_overrides(cfg.to_dict(), overrides), f"{cfg.source or model_dir} with --set")
    cfg.corpus.root, cfg.corpus.roots, cfg.corpus.speaker_norm = str(data), [], "none"
    splits = _splits(cfg, meta, model_dir, log)
    opts = {"tau": float(tau), "iterations": int(iterations), "covariances": bool(covariances), "epochs": int(epochs),
            "lr_factor": float(lr_factor)}
    _adapt_kind(model_dir, meta, cfg, splits, out, opts, log)
    log(f"model written to {out}")
    return out
