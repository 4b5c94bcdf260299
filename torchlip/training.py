"""Training: :func:`train` (the Python entry point, ``torchlip.train``) and ``train.py`` (:func:`main`).

    python train.py                                   # the default recipe on the built-in demo corpus
    python train.py --config NAME|FILE.toml [--data DIR] [--out MODEL_DIR] [--resume] [--strict]
    torchrun --nproc_per_node=2 train.py --config ...  # every kind: the work split over the processes (gloo)

    import torchlip
    model_dir = torchlip.train("stem-e2va", data="path/to/corpus", out="models/mine")

A config is a recipe name (:func:`torchlip.config.recipe_names`: ``default``, ``stem-e2va``, ``generic``,
``neural``, ...), a TOML file or a :class:`~torchlip.config.Config`. Its ``[model] kind`` names a registered kind
(:mod:`torchlip.kinds`: the HMM system, the neural lip model, the joint-density trajectory HMM, the ensemble),
whose trainer writes the model directory; the directory appears only when training has finished (checkpoints
live beside it until then) and ``resume`` continues an interrupted run from its last checkpoint. ``train.py``
then scores the model on its held-out split (:func:`torchlip.evaluation.heldout.held_out`). Its errors print
``train.py: message`` and exit with status 2.

Under ``torchrun`` (``docs/distributed.md``) every process joins the gloo group from the environment
(:func:`torchlip.distributed.init_from_env`), the features are computed once over the processes
(:func:`torchlip.distributed.share_features`) and the kind's trainer splits its work (the kinds registered with
``distributed=True``; another kind is refused with one message); process 0 logs, writes the checkpoints and
the model, and scores it. A process that loses the others (one was killed) prints one line and exits 1, and
the same command with ``--resume`` continues from the last checkpoint.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from pathlib import Path
from typing import Callable, Optional, Sequence, Union

__all__ = ["train", "fit", "main", "build_parser"]

PROG = "train.py"


def _world_size() -> int:
    from torchlip.distributed import world

    return world()


def train(config="default", data: Union[str, os.PathLike, Sequence, None] = None, out: Union[str, os.PathLike, None] = None,
          *, overrides: Sequence[str] = (), resume: bool = False, strict: bool = False,
          log: Callable[[str], None] = print, progress: bool = True) -> Path:
    """Train the model of ``config`` and return its model directory.

    ``config``: a recipe name, a TOML path or a :class:`~torchlip.config.Config`; ``data``: the corpus folder
    (overrides ``[corpus] root``), or a list of folders pooled into one training set (``[corpus] roots``; the
    frame-level kinds; each folder's speakers normalised per speaker, :mod:`torchlip.corpus.speakers`); ``out``: the model directory (default ``models/<recipe name>``);
    ``overrides``: ``"section.key=value"`` strings; ``strict``: fail when any utterance cannot be used
    (``[corpus] on_error = "fail"``); ``log``: where progress lines go; ``progress``: progress bars (on a terminal).
    Errors are :class:`ValueError` (:class:`~torchlip.config.ConfigError`, the corpus's and the trainers' errors)
    or :class:`FileNotFoundError`, naming the file and the problem. Under ``torchrun`` it joins the process group
    from the environment when the caller has not (:class:`torchlip.distributed.RendezvousError` when the other
    processes cannot be reached) and every process returns the model directory that process 0 wrote.
    """
    import copy

    from torchlip.config import Config, apply_overrides, config_from_dict, load_config
    from torchlip.kinds import get_kind

    if isinstance(config, Config):
        cfg = copy.deepcopy(config)
        if overrides:
            cfg = config_from_dict(apply_overrides(cfg.to_dict(), overrides), f"{cfg.source or '<config>'} with --set")
        name = Path(cfg.source).stem if cfg.source and not cfg.source.startswith("<") else cfg.model.kind
    else:
        cfg = load_config(config, overrides=overrides)
        name = Path(str(config)).stem
    kind = get_kind(cfg.model.kind)
    if data is not None:
        roots = [str(d) for d in data] if isinstance(data, (list, tuple)) else [str(data)]
        if not roots:
            raise ValueError("data: no corpus folders given")
        cfg.corpus.root = roots[0]
        cfg.corpus.roots = roots if len(roots) > 1 else []
    if cfg.corpus.roots and not kind.frame_level:
        raise ValueError(f"{cfg.source}: [corpus] roots (several --data folders): the {kind.name!r} kind trains on "
                         f"one folder; the frame-level kinds {[k.name for k in _frame_level_kinds()]} pool several")
    if strict:
        cfg.corpus.on_error = "fail"
    if _world_size() > 1 and not kind.distributed:
        raise ValueError(f"{cfg.source}: [model] kind = {kind.name!r} does not train under torchrun (only "
                         f"{[k.name for k in _distributed_kinds()]} split their work over processes); "
                         "run it in one process")
    out = Path(out) if out is not None else Path("models") / name
    if _world_size() > 1:  # under torchrun: join the group (if the caller has not), the features once
        from torchlip.distributed import init_from_env, is_main, share_features

        init_from_env()
        share_features(cfg, log if is_main() else (lambda s: None))
    return Path(kind.trainer()(cfg, out, resume=resume, log=log, progress=progress))


def fit(config, audio: Sequence, lips: Sequence, *, sample_rate: int, lip_names: Sequence[str],
        out: Union[str, os.PathLike, None] = None, overrides: Sequence[str] = (), log: Callable[[str], None] = print,
        progress: bool = False):
    """Train a frame-level kind (``neural``, ``joint``, ``ensemble``: :func:`torchlip.kinds.kinds`) on tensors in
    memory, with no corpus on disk; returns the trained :class:`~torchlip.synthesis.FrameSynthesizer`.

    ``audio``: one waveform per utterance (``(samples,)`` or ``(channels, samples)`` float at ``sample_rate``);
    ``lips``: one ``(T_i, D)`` float tensor per utterance, the static lip features ``lip_names`` (e.g. opening and
    protrusion in mm) at the front end's frame rate (``1 / [features] frame_shift``, 100 frames/s by default;
    NaN marks frames without data), ``T_i`` within ``[features] tolerance`` seconds of the audio's frame count
    (cropped or masked to it). Δ and Δ² are computed here with the config's windows, as the corpus readers do.
    ``config`` as for :func:`train`; ``[features] motion`` becomes ``lip_names``. ``out``: keep the model folder
    there (default: a temporary folder, removed once the model is loaded). Every utterance is training data;
    the returned model's ``meta["metrics"]`` holds no held-out score.

    Trained on the same waveforms and lips, ``fit`` gives the model that :func:`train` gives on a corpus of them,
    to rounding (the corpus readers compute Δ and Δ² before the lips are rounded to float32, ``fit`` after).
    """
    import copy
    import math
    import tempfile

    import torch

    from torchlip.config import Config, load_config
    from torchlip.corpus.base import Corpus, Utterance
    from torchlip.corpus.cache import UtteranceFeatures, waveform_features
    from torchlip.corpus.screen import ScreenReport, Splits
    from torchlip.kinds import get_kind
    from torchlip.synthesis import LipSynthesizer, _as_waveform
    from torchlip.windows import apply_windows, window_mask

    cfg = copy.deepcopy(config) if isinstance(config, Config) else load_config(config, overrides=overrides)
    kind = get_kind(cfg.model.kind)
    if not kind.frame_level:
        raise ValueError(f"fit: [model] kind = {kind.name!r} learns from labelled utterances; train it on a corpus "
                         f"with torchlip.train (fit trains {[k.name for k in _frame_level_kinds()]})")
    audio, lips, names = list(audio), list(lips), [str(n) for n in lip_names]
    if not audio or len(audio) != len(lips):
        raise ValueError(f"fit: expected one lip tensor per waveform, got {len(audio)} waveforms and {len(lips)}")
    if not names or len(set(names)) != len(names):
        raise ValueError(f"fit: lip_names {names}: expected distinct names, one per lip column")
    if not isinstance(sample_rate, int) or sample_rate <= 0:
        raise ValueError(f"fit: sample_rate: expected a positive integer, got {sample_rate!r}")
    cfg.features.motion = list(names)
    fc = cfg.features.feature_config()
    slack = math.ceil(fc.tolerance / fc.frame_shift)
    prefixes = ["", "d_", "dd_"] + [f"w{k}_" for k in range(3, len(fc.windows))]
    all_names = tuple(p + n for p in prefixes[: len(fc.windows)] for n in names)
    feats = []
    for i, (w, y) in enumerate(zip(audio, lips)):
        sp = waveform_features(_as_waveform(w, i), sample_rate, fc)
        T = sp.speech.shape[0]
        y = torch.as_tensor(y)
        if y.dim() != 2 or y.shape[1] != len(names) or not y.dtype.is_floating_point:
            raise ValueError(f"fit: lips[{i}]: expected a float tensor (T, {len(names)}), got {y.dtype} {tuple(y.shape)}")
        if abs(y.shape[0] - T) > slack:
            raise ValueError(f"fit: lips[{i}]: {y.shape[0]} frames for {T} frames of audio (more than [features] "
                             f"tolerance = {fc.tolerance} s apart)")
        y = y.float()[:T]
        if y.shape[0] < T:
            y = torch.cat([y, y.new_full((T - y.shape[0], y.shape[1]), float("nan"))])
        valid = torch.isfinite(y).all(-1)
        filled = torch.where(valid[:, None], y, torch.zeros_like(y))
        values = apply_windows(filled, fc.windows, dim=-2)
        ok = window_mask(valid, fc.windows).all(-1)
        feats.append(UtteranceFeatures(f"utt{i:04d}", sp.speech, sp.lf0, sp.lf0_voiced, values.float(), ok, all_names,
                                       frame_shift=fc.frame_shift))
    corpus = Corpus("in-memory", Path("<memory>"), [Utterance(f.id, "s", (), lambda: None) for f in feats])
    empty = Corpus("in-memory", Path("<memory>"), [])
    splits = Splits(corpus, corpus, empty, fc, feats, [],
                    {"train": ScreenReport("train", len(feats)).to_dict(), "test": ScreenReport("test", 0).to_dict()})
    trainer = kind.trainer()
    if out is not None:
        trainer(cfg, Path(out), log=log, progress=progress, splits=splits)
        return LipSynthesizer.load(out)
    with tempfile.TemporaryDirectory(prefix="torchlip-fit-") as tmp:
        model_dir = trainer(cfg, Path(tmp) / "model", log=log, progress=progress, splits=splits)
        return LipSynthesizer.load(model_dir)


def _frame_level_kinds():
    from torchlip.kinds import kinds

    return kinds(frame_level=True)


def _distributed_kinds():
    from torchlip.kinds import kinds

    return [k for k in kinds() if k.distributed]


_DESCRIPTION = """Train a torchlip model from a recipe (a shipped recipe's name or a TOML file) and score it on its
held-out split.

    python train.py                                   # the default recipe on the built-in demo corpus
    python train.py --config NAME|FILE.toml [--data DIR] [--out MODEL_DIR] [--resume] [--strict]
    torchrun --nproc_per_node=2 train.py --config ...  # every kind: the work split over the processes (gloo)"""


def build_parser(default_config: str = "default") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(default_config),
                   help="a shipped recipe's name (default, stem-e2va, generic, neural, ...) or a TOML file "
                        "(default: %(default)s)")
    p.add_argument("--data", action="append", metavar="DIR",
                   help="corpus directory, overriding [corpus] root; repeat it to pool several corpora (one "
                        "speaker per folder unless its reader names several), normalised per speaker")
    p.add_argument("--adapt", metavar="MODEL",
                   help="adapt this trained model (trained on several speakers) to the speaker of --data: MAP of "
                        "the joint model's Gaussians, more epochs of the neural model from its weights, every "
                        "member of an ensemble; writes --out")
    p.add_argument("--tau", type=float, default=20.0,
                   help="--adapt: the MAP prior's weight in frames (default: %(default)s)")
    p.add_argument("--map-means-only", action="store_true",
                   help="--adapt: MAP-adapt only the joint model's means (by default the covariances, which hold "
                        "the speech -> lips regression, follow too)")
    p.add_argument("--adapt-epochs", type=int, default=20,
                   help="--adapt: fine-tuning epochs of neural members (default: %(default)s)")
    p.add_argument("--out", help="model directory (default: models/<config name>)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint of this --out")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config value (TOML syntax), e.g. --set units.motion_units=9; repeatable")
    p.add_argument("--strict", action="store_true",
                   help="fail when any utterance cannot be used, naming all of them ([corpus] on_error = \"fail\"); "
                        "by default such utterances are left out with a warning")
    p.add_argument("--no-eval", action="store_true", help="skip the held-out closure score at the end")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def _init_distributed():
    from torchlip.distributed import init_from_env

    return init_from_env("gloo")


def _stop(message: Optional[str], status: int):
    """Print ``message`` (one line) and leave at once: the group is broken, and tearing it down could hang."""
    if message:
        sys.stderr.write(message + "\n")
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


_RESUME = "the same command with --resume continues from the last checkpoint"


def _on_sigterm(rank: int, world: int):
    """torchrun stops the other processes with SIGTERM when one fails: process 0 says so in one line."""
    import signal

    def handler(signum, frame):
        _stop(f"{PROG}: torchrun stopped the job (another of its {world} processes failed, or it was interrupted); "
              f"{_RESUME}"
              if rank == 0 else None, 128 + signum)

    signal.signal(signal.SIGTERM, handler)


def _lost_peer(e: BaseException) -> bool:
    """An error of a collective whose peer went away (gloo: a closed connection, a reset, a timeout)."""
    import torch.distributed as dist

    return isinstance(e, getattr(dist, "DistError", ())) or (
        isinstance(e, RuntimeError) and any(w in str(e) for w in ("Connection", "connection", "Gloo", "gloo",
                                                                  "Timed out", "timed out", "peer")))


def main(argv=None, default_config: str = "default") -> int:
    """Parse ``argv`` (``sys.argv[1:]`` when ``None``), train, print the held-out score; the exit status."""
    args = build_parser(default_config).parse_args(argv)
    from torchlip.config import ConfigError, load_config
    from torchlip.io import OutputError, check_writable, writing

    if args.adapt:
        return _adapt_main(args)

    try:
        cfg = load_config(args.config, overrides=args.set)
        out = Path(args.out) if args.out else Path("models") / Path(args.config).stem
        check_writable(out, folder=True)
    except (ConfigError, OutputError) as e:
        if os.environ.get("RANK", "0") == "0":  # the same on every process: one message for the job
            print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    from torchlip.kinds import get_kind

    if _world_size() > 1 and not get_kind(cfg.model.kind).distributed:
        if os.environ.get("RANK", "0") == "0":  # one message for the job, before any process group exists
            print(f"{PROG}: [model] kind = {cfg.model.kind!r} does not train under torchrun (only "
                  f"{[k.name for k in _distributed_kinds()]} split their work over processes); run it in one process",
                  file=sys.stderr)
        return 2
    from torchlip.distributed import RendezvousError

    dist, rank = None, int(os.environ.get("RANK", "0") or 0)
    world = _world_size()
    who = f"process {rank} of {world}: " if rank else ""  # process 0 speaks for the job
    t0 = time.perf_counter()
    if world > 1:
        _on_sigterm(rank, world)
    try:
        dist = _init_distributed()
        rank = dist.get_rank() if dist is not None else 0
        with writing(out, folder=True):  # a full disk while writing the model or its checkpoints: one line
            train(cfg, args.data, out, resume=args.resume, strict=args.strict, progress=not args.quiet)
    except RendezvousError as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        dist = None
        return 2
    except (ValueError, FileNotFoundError, OutputError) as e:
        print(f"{PROG}: {who}{e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        if world <= 1 or not _lost_peer(e):
            raise
        first = re.sub(r"^\[[^\]]*\]\s*", "", (str(e).strip().splitlines() or [type(e).__name__])[0])  # gloo's source
        first = first.split(". ")[0][:160]
        _stop(f"{PROG}: {who}lost contact with another process ({first}); the job stops: {_RESUME}", 1)
    finally:
        if dist is not None:
            dist.destroy_process_group()
    if rank != 0:
        return 0
    minutes = (time.perf_counter() - t0) / 60
    print(f"model: {out.resolve()}  (trained in {minutes:.1f} min)")
    return _score(out, args)


def _adapt_main(args) -> int:
    """``train.py --adapt MODEL --data NEW --out M2`` (:func:`torchlip.adaptation.adapt`), then its held-out score."""
    from torchlip.adaptation import adapt
    from torchlip.config import ConfigError
    from torchlip.io import OutputError, check_writable, writing

    if not args.data or len(args.data) != 1 or not args.out:
        print(f"{PROG}: --adapt MODEL needs one --data folder (the new speaker's) and --out", file=sys.stderr)
        return 2
    if _world_size() > 1:
        print(f"{PROG}: --adapt runs in one process", file=sys.stderr)
        return 2
    out = Path(args.out)
    t0 = time.perf_counter()
    try:
        check_writable(out, folder=True)
        with writing(out, folder=True):
            adapt(args.adapt, args.data[0], out, overrides=args.set, tau=args.tau, covariances=not args.map_means_only,
                  epochs=args.adapt_epochs)
    except (ConfigError, ValueError, FileNotFoundError, OutputError) as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    print(f"model: {out.resolve()}  (adapted in {(time.perf_counter() - t0) / 60:.1f} min)")
    return _score(out, args)


def _score(out: Path, args) -> int:
    """The held-out closure score line of a written model (unless ``--no-eval``); the exit status."""
    if not args.no_eval:
        from torchlip.evaluation.heldout import held_out, held_out_line

        try:
            res = held_out(out)
        except ValueError as e:
            print(f"{PROG}: held-out evaluation: {e}", file=sys.stderr)
            return 2
        if res is None:
            print("no held-out utterances ([corpus] test_glob is empty): no closure score")
        else:
            if res["screening"].findings:
                print(res["screening"].summary())
            print(held_out_line(res))
    return 0
