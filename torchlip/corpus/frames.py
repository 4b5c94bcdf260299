"""Utterance features as the frame-level trainers read them: one dict of tensors per utterance."""

from __future__ import annotations

from typing import List, Sequence

import torch

from torchlip.features.lips import motion_columns

__all__ = ["frame_items"]


def frame_items(features, motion: Sequence[str], dtype: torch.dtype = torch.float32) -> List[dict]:
    """Per utterance (``UtteranceFeatures`` of the cache): ``id``; ``speech (T, 39)``, ``lf0 (T, 3)`` float and
    ``voiced (T, 3)`` bool, the front end's streams; ``y (T, K·D)`` of ``dtype``, the ``motion`` lip columns (static
    and every window's, zeros where not valid); ``valid (T,)`` bool, the frames whose lip features are all finite
    and valid."""
    out = []
    for f in features:
        cols = motion_columns(f.lip_names, motion)
        y = f.lips[:, cols].to(dtype)
        valid = f.lips_valid.bool() & torch.isfinite(y).all(-1)
        out.append({"id": f.id, "speech": f.speech.float(), "lf0": f.lf0.float(), "voiced": f.lf0_voiced.bool(),
                    "y": torch.where(valid[:, None], y, torch.zeros_like(y)), "valid": valid})
    return out
