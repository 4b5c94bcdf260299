"""Train a torchlip model.

    python train.py                                   # configs/default.toml on the built-in demo corpus
    python train.py --config configs/NAME.toml [--data DIR] [--out MODEL_DIR] [--resume]
    torchrun --nproc_per_node=2 train.py --config ...  # EM statistics all-reduced over the processes (gloo)

The config's ``[model] kind`` picks the HMM system (default) or the neural lip model. The model directory
appears only when training has finished (checkpoints live beside it until then); ``--resume`` continues
an interrupted run from its last checkpoint.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_CONFIG = HERE / "configs" / "default.toml"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="TOML config (default: configs/default.toml)")
    p.add_argument("--data", help="corpus directory, overriding [corpus] root")
    p.add_argument("--out", help="model directory (default: models/<config name>)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint of this --out")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config value (TOML syntax), e.g. --set units.motion_units=9; repeatable")
    p.add_argument("--no-eval", action="store_true", help="skip the held-out closure score at the end")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def _init_distributed():
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as dist

        dist.init_process_group("gloo")
        return dist
    return None


def held_out_score(model_dir: Path, log=print) -> dict | None:
    """Closure score (and r of the opening) of the model on its held-out split; ``None`` without one."""
    import torch

    from torchlip import metrics
    from torchlip.corpus import FeatureCache, FeatureConfig, open_corpus
    from torchlip.synthesis import LipSynthesizer, read_model_json

    meta = read_model_json(model_dir)
    ids = meta["corpus"].get("test_ids") or []
    if not ids:
        return None
    synth = LipSynthesizer.load(model_dir)
    corpus = open_corpus(meta["corpus"]["root"], meta["corpus"].get("layout") or None)
    cache = FeatureCache(meta["config"]["features"]["cache"], FeatureConfig.from_dict(meta["features"]))
    name = meta["lip_names"][0]
    refs, syns, scores = [], [], []
    warm = corpus[ids[0]].load_audio()  # the first call compiles the kernels: not part of the timing
    synth.synth(warm.waveform[:, : warm.sample_rate], warm.sample_rate)
    t0 = time.perf_counter()
    audio_s = 0.0
    for uid in ids:
        utt = corpus[uid]
        feats = cache.get(utt)
        if feats.lips is None:
            continue
        col = list(feats.lip_names).index(name)
        audio = utt.load_audio()
        audio_s += audio.waveform.shape[-1] / audio.sample_rate
        out = synth.synth(audio.waveform, audio.sample_rate)
        ref = feats.lips[:, col]
        n = min(len(ref), out.n_frames)
        ok = feats.lips_valid[:n]
        scores.append(metrics.closure_score(ref[:n], out.trajectory[:n, 0], valid=ok))
        refs.append(ref[:n][ok])
        syns.append(out.trajectory[:n, 0][ok])
    score = None
    for s in scores:
        score = s if score is None else score + s
    r = float(metrics.correlation(torch.cat(refs), torch.cat(syns))) if refs else float("nan")
    res = {"utterances": len(refs), "closure": score.as_dict() if score else None, "correlation": r,
           "synthesis_rtf": (time.perf_counter() - t0) / max(audio_s, 1e-9)}
    return res


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from torchlip.config import ConfigError, load_config

    try:
        cfg = load_config(args.config, overrides=args.set)
    except ConfigError as e:
        print(f"train.py: {e}", file=sys.stderr)
        return 2
    if args.data:
        cfg.corpus.root = args.data
    out = Path(args.out) if args.out else Path("models") / Path(args.config).stem
    dist = _init_distributed()
    rank = dist.get_rank() if dist else 0
    t0 = time.perf_counter()
    try:
        if cfg.model.kind == "neural":
            from torchlip.nn.train import train_neural

            train_neural(cfg, out, resume=args.resume)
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
        res = held_out_score(out)
        if res is None:
            print("no held-out utterances ([corpus] test_glob is empty): no closure score")
        else:
            c = res["closure"]
            print(f"held-out ({res['utterances']} utterances): closure score {c['score']:.1f} "
                  f"(precision {100 * c['precision']:.1f}, F1 {100 * c['f1']:.1f}), opening r = {res['correlation']:.3f}, "
                  f"synthesis RTF {res['synthesis_rtf']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
