"""The HMM system's streams of front-end features: their names, their dimensions, and the streams of an utterance.

The seed's five streams, with F0 as three MSD streams as HTS models it::

    speech  (T, 39)    12 mel-cepstra + energy, Δ, Δ² (3 (n_ceps + 1))      Gaussian mixtures
    lf0     (T, 1)     log F0            NaN where unvoiced                  MSD
    dlf0    (T, 1)     Δ log F0          NaN where its window is unvoiced    MSD
    ddlf0   (T, 1)     Δ² log F0                                             MSD
    lips    (T, 3 D)   [static D | Δ D | Δ² D] of the configured motion features; all-NaN rows where the
                       sensors dropped out (marginalised by the Gaussian pool)

Training (:mod:`torchlip.system`) and the system's own recogniser (:mod:`torchlip.recognition.hmm`) build
their streams with :func:`make_streams`.
"""

from __future__ import annotations

from typing import Dict, Optional

import torch
from torch import Tensor

__all__ = ["STREAMS", "SPEECH_STREAMS", "MSD_STREAMS", "stream_dims", "make_streams"]

STREAMS = ("speech", "lf0", "dlf0", "ddlf0", "lips")
SPEECH_STREAMS = ("speech", "lf0", "dlf0", "ddlf0")
MSD_STREAMS = ("lf0", "dlf0", "ddlf0")


def stream_dims(n_motion: int, speech_dim: int = 39, n_windows: int = 3) -> Dict[str, int]:
    """Dimensions of the five streams: ``speech_dim`` = :attr:`FeatureConfig.speech_dim
    <torchlip.features.FeatureConfig.speech_dim>` (39 for 12 cepstra + energy), one per MSD stream, and
    ``n_windows * n_motion`` for the lip stream."""
    return {"speech": int(speech_dim), "lf0": 1, "dlf0": 1, "ddlf0": 1, "lips": n_windows * n_motion}


def make_streams(speech: Tensor, lf0: Tensor, lf0_voiced: Tensor, lips: Optional[Tensor] = None,
                 lips_valid: Optional[Tensor] = None) -> Dict[str, Tensor]:
    """HMM streams from front-end features (see the module docstring); ``lips`` already column-selected."""
    nan = torch.tensor(float("nan"))
    out = {"speech": speech.float()}
    for k, name in enumerate(MSD_STREAMS):
        out[name] = torch.where(lf0_voiced[:, k : k + 1], lf0[:, k : k + 1].float(), nan)
    if lips is not None:
        x = lips.float()
        if lips_valid is not None:
            x = torch.where(lips_valid[:, None], x, nan)
        out["lips"] = x
    return out
