"""Training of an ensemble: :func:`train_ensemble` (``[model] kind = "ensemble"``).

Recipe (``[ensemble]``, :class:`~torchlip.ensemble.config.EnsembleConfig`):

1. for every member kind ``k`` of ``members`` and ``i < seeds``: the config with ``[model] kind = k`` and the
   ``[k]`` section's ``seed`` raised by ``i`` is trained by that kind's own trainer (:func:`train_joint`,
   :func:`train_neural`: the same corpus, split, screening and feature cache) into
   ``.OUT.checkpoint/members/<k>-<seed>``, where an interrupted run leaves its finished members (and the
   neural members' checkpoints) for ``resume``;
2. the members are loaded as one :class:`~torchlip.ensemble.EnsembleLipSynthesizer` (the same front end and
   lip features, checked) and scored on the test split (``evaluate.py``'s summary);
3. ``OUT`` is written atomically: ``model.json`` and ``members/``, one complete model directory per member.
"""

from __future__ import annotations

import copy
import json
import shutil
import time
from pathlib import Path
from typing import Callable

__all__ = ["train_ensemble", "member_configs"]


def member_configs(cfg) -> list:
    """``[(name, kind, seed, weight, Config)]``: the member models of an ensemble config, in order."""
    from torchlip.ensemble.config import EnsembleConfig
    from torchlip.joint.config import JointConfig
    from torchlip.nn.config import NeuralConfig

    ec = cfg.ensemble if cfg.ensemble is not None else EnsembleConfig()
    ec.validate()
    weights = iter(ec.member_weights())
    out = []
    for kind in ec.members:
        for i in range(ec.seeds):
            mc = copy.deepcopy(cfg)
            mc.model.kind = kind
            mc.ensemble = None
            sec = getattr(mc, kind)
            if sec is None:
                sec = JointConfig() if kind == "joint" else NeuralConfig()
                setattr(mc, kind, sec)
            sec.seed = sec.seed + i
            for other in ("joint", "neural"):
                if other != kind:
                    setattr(mc, other, None)
            out.append((f"{kind}-{sec.seed}", kind, sec.seed, next(weights), mc))
    return out


def _finished(member_dir: Path, mc) -> bool:
    """A member directory of an earlier run that was trained with exactly this config."""
    try:
        meta = json.loads((member_dir / "model.json").read_text())
    except (OSError, ValueError):
        return False
    return meta.get("config") == json.loads(json.dumps(mc.to_dict()))


def _cores() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _train_member(kind: str, mc, member_dir: str, resume: bool, prefix: str, log: Callable[[str], None] = print):
    """Train one member model into ``member_dir`` with its kind's trainer; the seconds it took. Module-level so
    that a worker process can run it."""
    t = time.perf_counter()
    log(prefix + "training")
    if kind == "joint":
        from torchlip.joint.train import train_joint as trainer
    else:
        from torchlip.nn.train import train_neural as trainer
    trainer(mc, Path(member_dir), resume=resume, log=lambda s: log(prefix + s))
    return round(time.perf_counter() - t, 2)


def train_ensemble(cfg, out_dir, *, resume: bool = False, log: Callable[[str], None] = print) -> Path:
    """Train the ensemble of ``cfg`` (a :class:`torchlip.config.Config`) into the model directory ``out_dir``
    (see the module docstring); returns ``out_dir``."""
    from torchlip import __version__
    from torchlip.corpus.screen import screened_splits
    from torchlip.ensemble.config import EnsembleConfig
    from torchlip.ensemble.synthesizer import EnsembleLipSynthesizer
    from torchlip.evaluation.report import to_json
    from torchlip.io import atomic_dir, checkpoint_dir
    from torchlip.nn.train import _items, evaluate_split, split_summary
    from torchlip.synthesis import MODEL_FORMAT, MODEL_VERSION, LipSynthesizer

    out_dir = Path(out_dir)
    if cfg.model.kind != "ensemble":
        raise ValueError(f"{cfg.source}: [model] kind = {cfg.model.kind!r}; train_ensemble needs kind = \"ensemble\"")
    members = member_configs(cfg)
    stage = checkpoint_dir(out_dir) / "members"
    if not resume and stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # the features of both splits are computed (and cached) once here, before any member reads them
    _, _, _, _, _, test_f, _ = screened_splits(cfg, log)
    todo = []
    for n, (name, kind, seed, weight, mc) in enumerate(members, 1):
        prefix = f"ensemble [{n}/{len(members)}] {name}: "
        if resume and _finished(stage / name, mc):
            log(prefix + "finished in an earlier run, kept")
        else:
            todo.append((kind, mc, str(stage / name), resume, prefix))
    ec = cfg.ensemble if cfg.ensemble is not None else EnsembleConfig()
    workers = min(len(todo), ec.workers or _cores())
    seconds = {}
    if workers <= 1:
        for job in todo:
            seconds[job[2]] = _train_member(*job, log=log)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        log(f"ensemble: {len(todo)} member models, {workers} at a time (one process each)")
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {job[2]: pool.submit(_train_member, *job) for job in todo}
            try:
                for key, f in futures.items():
                    seconds[key] = f.result()  # a member's error is raised here, naming its file and key
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)
                raise
    names = [name for name, *_ in members]
    trained = [{"dir": f"members/{name}", "kind": kind, "seed": seed, "weight": weight,
                "seconds": seconds.get(str(stage / name))} for name, kind, seed, weight, _ in members]
    synth = EnsembleLipSynthesizer([LipSynthesizer.load(stage / n) for n in names],
                                   [m["weight"] for m in trained], ec.spread)
    first = json.loads((stage / names[0] / "model.json").read_text())
    metrics = evaluate_split(synth, _items(test_f, list(cfg.features.motion)))
    seconds = time.perf_counter() - t0
    log(split_summary(metrics, list(cfg.features.motion), f", the ensemble of {len(trained)}"))
    meta = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "kind": "ensemble",
        "torchlip_version": __version__,
        "config": cfg.to_dict(),
        "features": first["features"],
        "lip_names": first["lip_names"],
        "frame_rate": first["frame_rate"],
        "corpus": first["corpus"],
        "screening": first.get("screening"),
        "members": [{k: m[k] for k in ("dir", "kind", "seed", "weight")} for m in trained],
        "training": {"seconds": round(seconds, 2), "members": trained},
        "metrics": {"test": to_json(metrics)},
        "lip_calibration": first.get("lip_calibration"),
    }
    with atomic_dir(out_dir) as tmp:
        for n, m in zip(names, trained):
            shutil.copytree(stage / n, tmp / m["dir"])
        (tmp / "model.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    shutil.rmtree(checkpoint_dir(out_dir), ignore_errors=True)
    log(f"model written to {out_dir}")
    return out_dir
