"""``python train.py``: train a torchlip model from a TOML config.

    python train.py                                   # configs/default.toml on the built-in demo corpus
    python train.py --config configs/NAME.toml [--data DIR] [--out MODEL_DIR] [--resume] [--strict]
    torchrun --nproc_per_node=2 train.py --config ...  # EM statistics all-reduced over the processes (gloo)

The config's ``[model] kind`` picks the HMM system (:class:`torchlip.system.Trainer`, default), the neural
lip model (:func:`torchlip.nn.train.train_neural`), the joint-density GMM / ergodic joint HMM
(:func:`torchlip.joint.train.train_joint`) or an ensemble of the latter two
(:func:`torchlip.ensemble.train.train_ensemble`). The model directory appears only when training has
finished (checkpoints live beside it until then); ``--resume`` continues an interrupted run from its last
checkpoint. At the end the model is scored on its held-out split (:func:`torchlip.evaluation.heldout.held_out`).
Errors print ``train.py: message`` and exit with status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

__all__ = ["main", "build_parser"]

PROG = "train.py"


def build_parser(default_config: str = "configs/default.toml") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0].replace("``", ""),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(default_config), help="TOML config (default: %(default)s)")
    p.add_argument("--data", help="corpus directory, overriding [corpus] root")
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
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as dist

        dist.init_process_group("gloo")
        return dist
    return None


def main(argv=None, default_config: str = "configs/default.toml") -> int:
    """Parse ``argv`` (``sys.argv[1:]`` when ``None``), train, print the held-out score; the exit status."""
    args = build_parser(default_config).parse_args(argv)
    from torchlip.config import ConfigError, load_config

    try:
        cfg = load_config(args.config, overrides=args.set)
    except ConfigError as e:
        print(f"train.py: {e}", file=sys.stderr)
        return 2
    if args.data:
        cfg.corpus.root = args.data
    if args.strict:
        cfg.corpus.on_error = "fail"
    out = Path(args.out) if args.out else Path("models") / Path(args.config).stem
    dist = _init_distributed()
    rank = dist.get_rank() if dist else 0
    t0 = time.perf_counter()
    try:
        if cfg.model.kind == "neural":
            from torchlip.nn.train import train_neural

            if args.quiet and cfg.neural is not None:
                cfg.neural.progress = False  # --quiet silences the epoch bars too
            train_neural(cfg, out, resume=args.resume)
        elif cfg.model.kind == "joint":
            from torchlip.joint.train import train_joint

            train_joint(cfg, out, resume=args.resume)
        elif cfg.model.kind == "ensemble":
            from torchlip.ensemble.train import train_ensemble

            if args.quiet and cfg.neural is not None:
                cfg.neural.progress = False
            train_ensemble(cfg, out, resume=args.resume)
        else:
            from torchlip.system import Trainer

            Trainer(cfg, out, resume=args.resume, progress=not args.quiet).run()
    except (ValueError, FileNotFoundError) as e:
        print(f"train.py: {e}", file=sys.stderr)
        return 2
    finally:
        if dist is not None:
            dist.destroy_process_group()
    if rank != 0:
        return 0
    minutes = (time.perf_counter() - t0) / 60
    print(f"model: {out.resolve()}  (trained in {minutes:.1f} min)")
    if not args.no_eval:
        from torchlip.evaluation.heldout import held_out, held_out_line

        try:
            res = held_out(out)
        except ValueError as e:
            print(f"train.py: held-out evaluation: {e}", file=sys.stderr)
            return 2
        if res is None:
            print("no held-out utterances ([corpus] test_glob is empty): no closure score")
        else:
            if res["screening"].findings:
                print(res["screening"].summary())
            print(held_out_line(res))
    return 0

