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

Under ``torchrun`` (:mod:`torchlip.distributed`), ``[ensemble] distribute`` says how the processes share the
work. ``"members"`` (the default): the members still to train are dealt out to the processes (member ``i`` to
process ``i mod N``), each process trains its share by itself (``workers`` at a time, the cores divided among
the processes of its machine), and once all are done process 0 gathers the member folders (copied over the
group from a process whose folder it cannot see, e.g. on another machine), scores the ensemble and writes it.
``"data"``: every member is trained by all the processes together, one after the other (the joint model's
sharded EM, the neural model's ``DistributedDataParallel``). ``docs/distributed.md`` measures both.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import time
from pathlib import Path
from typing import Callable

from torchlip import distributed as TD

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
                  progress: bool = True, splits=None, together: bool = False):
    """Train one member model into ``member_dir`` with its kind's trainer; the seconds it took. Module-level so
    that a worker process can run it (there ``splits`` is ``None``: the features are read back from the cache,
    and the screening findings, logged once by the ensemble, are not logged again). ``together``: all the
    ``torchrun`` processes train it (``distribute = "data"``); else this process trains it by itself."""
    import contextlib

    from torchlip.corpus.screen import screened_splits
    from torchlip.kinds import get_kind

    t = time.perf_counter()
    member_log = lambda s: log(prefix + s)  # noqa: E731
    with contextlib.nullcontext() if together else TD.alone():
        member_log("training")
        if splits is None:
            splits = screened_splits(mc, member_log, findings=False)
        get_kind(kind).trainer()(mc, Path(member_dir), resume=resume, log=member_log, progress=progress, splits=splits)
    return round(time.perf_counter() - t, 2)


def _peak_rss_mb() -> float:
    """The largest resident set of this process and of any worker process it waited for (MB)."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(max(own, kids) / 1024.0, 1)


def _gather_members(stage: Path, owner: dict) -> None:
    """Copy to process 0 the member folders it cannot see (trained by a process on another machine): process 0
    names the missing ones, each owner sends its files' bytes over the group."""
    from torchlip.io import atomic_dir

    missing = TD.broadcast_object(sorted(n for n in owner if not (stage / n / "model.json").is_file())
                                  if TD.is_main() else None)
    for name in missing:
        files = None
        if TD.rank() == owner[name]:
            root = stage / name
            files = {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()}
        files = TD.broadcast_object(files, src=owner[name])
        if TD.is_main():
            with atomic_dir(stage / name) as tmp:
                for rel, data in files.items():
                    (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                    (tmp / rel).write_bytes(data)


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
    ec = cfg.kind_section("ensemble")
    part, parts, main = TD.rank(), TD.world(), TD.is_main()
    together = parts > 1 and ec.distribute == "data"
    job_log = log if main or (parts > 1 and not together) else (lambda msg: None)  # the lines of its own members
    if not main:
        log = lambda msg: None  # noqa: E731 - process 0 logs for the ensemble
    stage = checkpoint_dir(out_dir) / "members"
    if not resume and stage.exists() and main:
        shutil.rmtree(stage)
    TD.barrier()
    stage.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # the features of both splits are computed (and cached) and screened once here, before any member reads them
    splits = splits if splits is not None else screened_splits(cfg, log)
    todo = []
    done = TD.broadcast_object([resume and _finished(stage / name, mc) for name, _, _, _, mc in members]
                               if main else None)  # process 0 decides what is left to train
    for n, ((name, kind, seed, weight, mc), finished) in enumerate(zip(members, done), 1):
        prefix = f"ensemble [{n}/{len(members)}] {name}: "
        if finished:
            log(prefix + "finished in an earlier run, kept")
        else:
            todo.append((kind, mc, str(stage / name), resume, prefix))
    owner = {Path(job[2]).name: i % parts for i, job in enumerate(todo)}
    cores = _cores()
    if parts > 1 and not together:
        todo = todo[part::parts]  # this process's share of the members
        local = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
        cores = max(1, cores // max(1, local))  # the machine's cores shared by its processes
        log(f"ensemble: {len(owner)} member models over {parts} processes "
            f"({', '.join(f'process {r}: {sum(1 for o in owner.values() if o == r)}' for r in range(parts))})")
    workers = 1 if together else min(len(todo), ec.workers or cores)
    seconds = {}
    if workers <= 1:
        for job in todo:
            seconds[job[2]] = _train_member(*job, log=job_log, progress=progress and main, splits=splits,
                                            together=together)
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
    share = {"process": part, "members": [Path(k).name for k in seconds], "member_seconds": list(seconds.values()),
             "seconds": round(time.perf_counter() - t0, 2), "peak_rss_mb": _peak_rss_mb()}
    if parts > 1:
        import torch.distributed as dist

        shares = [None] * parts
        dist.all_gather_object(shares, share)  # every process's work, for the log and model.json
        if not together:
            _gather_members(stage, owner)
            seconds = {str(stage / m): s for sh in shares for m, s in zip(sh["members"], sh.get("member_seconds", []))}
        for sh in shares:
            n = len(sh["members"])
            log(f"ensemble: process {sh['process']}: {n} member{'' if n == 1 else 's'} {sh['members']} in "
                f"{sh['seconds']:.0f} s, peak resident memory {sh['peak_rss_mb']:.0f} MB")
        if not main:
            TD.barrier()  # process 0 scores and writes the ensemble
            return out_dir
    else:
        shares = [share]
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
        training={"seconds": round(seconds, 2), "members": trained, "processes": shares},
        metrics={"test": to_json(metrics)},
        lip_calibration=first.get("lip_calibration"),
        members=[{k: m[k] for k in ("dir", "kind", "seed", "weight")} for m in trained])
    with atomic_dir(out_dir) as tmp:
        synth.save(tmp, member_dirs=[stage / n for n in names])
    shutil.rmtree(checkpoint_dir(out_dir), ignore_errors=True)
    log(f"model written to {out_dir}")
    TD.barrier()
    return out_dir
