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
    """``[(name, kind, seed, weight, Config)]``: the member models of an ensemble config, in order. Member ``i`` of
    kind ``k`` is the config with ``[model] kind = k``, only ``[k]`` of the kinds' sections, and its ``seed + i``."""
    from torchlip.kinds import get_kind

    ec = cfg.kind_section("ensemble")
    ec.validate()
    weights = iter(ec.member_weights())
    out = []
    for kind in ec.members:
        section = get_kind(kind).section
        for i in range(ec.seeds):
            mc = copy.deepcopy(cfg)
            mc.model.kind = kind
            sec = mc.kind_section(kind)
            mc.kinds = {section: sec}
            sec.seed = sec.seed + i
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


def _train_member(kind: str, mc, member_dir: str, resume: bool, prefix: str, log: Callable[[str], None] = print,
                  progress: bool = True, splits=None):
    """Train one member model into ``member_dir`` with its kind's trainer; the seconds it took. Module-level so
    that a worker process can run it (there ``splits`` is ``None``: the features are read back from the cache,
    and the screening findings, logged once by the ensemble, are not logged again)."""
    from torchlip.corpus.screen import screened_splits
    from torchlip.kinds import get_kind

    t = time.perf_counter()
    member_log = lambda s: log(prefix + s)  # noqa: E731
    member_log("training")
    if splits is None:
        splits = screened_splits(mc, member_log, findings=False)
    get_kind(kind).trainer()(mc, Path(member_dir), resume=resume, log=member_log, progress=progress, splits=splits)
    return round(time.perf_counter() - t, 2)


def train_ensemble(cfg, out_dir, *, resume: bool = False, log: Callable[[str], None] = print, progress: bool = True,
                   splits=None) -> Path:
    """Train the ensemble of ``cfg`` (a :class:`torchlip.config.Config`) into the model directory ``out_dir``
    (see the module docstring); returns ``out_dir``. ``splits``: the corpus already screened
    (:func:`torchlip.corpus.screened_splits`), shared by the members trained in this process."""
    from torchlip.corpus.frames import frame_items
    from torchlip.corpus.screen import screened_splits
    from torchlip.ensemble.synthesizer import EnsembleLipSynthesizer
    from torchlip.evaluation.heldout import evaluate_split, split_summary
    from torchlip.evaluation.report import to_json
    from torchlip.io import atomic_dir, checkpoint_dir
    from torchlip.modeldir import model_meta
    from torchlip.synthesis import LipSynthesizer

    out_dir = Path(out_dir)
    members = member_configs(cfg)
    stage = checkpoint_dir(out_dir) / "members"
    if not resume and stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # the features of both splits are computed (and cached) and screened once here, before any member reads them
    splits = splits if splits is not None else screened_splits(cfg, log)
    todo = []
    for n, (name, kind, seed, weight, mc) in enumerate(members, 1):
        prefix = f"ensemble [{n}/{len(members)}] {name}: "
        if resume and _finished(stage / name, mc):
            log(prefix + "finished in an earlier run, kept")
        else:
            todo.append((kind, mc, str(stage / name), resume, prefix))
    ec = cfg.kind_section("ensemble")
    workers = min(len(todo), ec.workers or _cores())
    seconds = {}
    if workers <= 1:
        for job in todo:
            seconds[job[2]] = _train_member(*job, log=log, progress=progress, splits=splits)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        log(f"ensemble: {len(todo)} member models, {workers} at a time (one process each)")
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {job[2]: pool.submit(_train_member, *job, progress=False) for job in todo}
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
    first = synth.members[0].meta
    motion = list(cfg.features.motion)
    metrics = evaluate_split(synth, frame_items(splits.test, motion))
    seconds = time.perf_counter() - t0
    log(split_summary(metrics, motion, f", the ensemble of {len(trained)}"))
    synth.meta = model_meta(
        "ensemble", cfg, features=first["features"], lip_names=first["lip_names"], frame_rate=first["frame_rate"],
        corpus=first["corpus"], screening=first.get("screening"),
        training={"seconds": round(seconds, 2), "members": trained}, metrics={"test": to_json(metrics)},
        lip_calibration=first.get("lip_calibration"),
        members=[{k: m[k] for k in ("dir", "kind", "seed", "weight")} for m in trained])
    with atomic_dir(out_dir) as tmp:
        synth.save(tmp, member_dirs=[stage / n for n in names])
    shutil.rmtree(checkpoint_dir(out_dir), ignore_errors=True)
    log(f"model written to {out_dir}")
    return out_dir
