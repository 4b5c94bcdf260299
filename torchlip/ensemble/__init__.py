"""Ensembles of frame-level lip models: several trained models (the joint-density GMM, the neural model, each
with one or more seeds) read the same speech streams, and their trajectories are fused into one.

:mod:`torchlip.ensemble.functional` holds the fusion (a weighted mean whose spread is restored to the
members'); :func:`train_ensemble` trains the members and writes one model directory (``[model] kind =
"ensemble"``, ``[ensemble]``: :class:`EnsembleConfig`); :class:`EnsembleLipSynthesizer` loads it through
:class:`torchlip.synthesis.LipSynthesizer` like any other kind."""

from torchlip.ensemble.config import EnsembleConfig
from torchlip.ensemble.functional import fuse_trajectories
from torchlip.ensemble.synthesizer import EnsembleLipSynthesizer

__all__ = ["EnsembleConfig", "EnsembleLipSynthesizer", "fuse_trajectories", "train_ensemble"]


def __getattr__(name):
    if name == "train_ensemble":
        from torchlip.ensemble.train import train_ensemble

        return train_ensemble
    raise AttributeError(f"module 'torchlip.ensemble' has no attribute {name!r}")
