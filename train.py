"""Train a torchlip model (see ``python train.py --help`` and :mod:`torchlip.training`).

    python train.py                                   # the default recipe on the built-in demo corpus
    python train.py --config NAME|FILE.toml [--data DIR] [--out MODEL_DIR] [--resume] [--strict]
    torchrun --nproc_per_node=2 train.py --config ...  # every kind: the work split over the processes (gloo)
"""

from torchlip.training import main

if __name__ == "__main__":
    raise SystemExit(main())
