r"""Speech chunks: synthesis of long inputs as the utterance-sized pieces that models are trained on.

Frame-level lip models (the neural, joint and ensemble kinds) are trained on utterances of a few seconds that
begin and end with about half a second of silence, and parts of them are per-utterance: global variance (the
joint model's MLPG and the ensemble's ``spread``) scales each input's movement to the training utterances'
average. An input with a long silence around or inside its speech would have that silence counted as
"utterance", and its speech exaggerated. :func:`speech_chunks` cuts an input into chunks that look like
training utterances; :func:`stitch_chunks` puts the chunks' trajectories back on the input's frames.

With ``v_t`` the voicing of frame ``t`` (``T`` frames), ``m`` the margin and ``p`` the longest pause kept
inside a chunk (frames):

* the voiced runs are merged into groups wherever the unvoiced gap between two runs is at most ``p``;
* each group ``[a, b]`` (first and last voiced frame) becomes the chunk ``[max(0, a - m), min(T, b + 1 + m))``;
  chunks that would overlap are merged, so the chunks are disjoint and ordered;
* an input without a voiced frame is one chunk, ``[0, T)``.

Stitching: a frame inside a chunk takes that chunk's value; before the first chunk the first chunk's first
frame is held, after the last chunk its last frame; in a gap between chunks ``[.., e)`` and ``[s, ..)`` the
value goes linearly from frame ``e - 1`` to frame ``s`` (the mouth at rest in a pause).
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

import torch
from torch import Tensor

__all__ = ["speech_chunks", "stitch_chunks"]


def speech_chunks(voiced: Tensor, margin: int, max_pause: int) -> List[Tuple[int, int]]:
    """Chunks ``[(start, end), ...]`` (end exclusive) of an input from its voicing ``voiced (T,)`` (see the module
    docstring); ``margin``, ``max_pause`` >= 0 in frames."""
    v = torch.as_tensor(voiced).flatten().bool()
    T = int(v.numel())
    if margin < 0 or max_pause < 0:
        raise ValueError(f"margin and max_pause must be >= 0, got {margin}, {max_pause}")
    idx = torch.nonzero(v).flatten().tolist()
    if not idx:
        return [(0, T)]
    groups = [[idx[0], idx[0]]]
    for t in idx[1:]:
        if t - groups[-1][1] - 1 <= max_pause:
            groups[-1][1] = t
        else:
            groups.append([t, t])
    chunks: List[Tuple[int, int]] = []
    for a, b in groups:
        s, e = max(0, a - margin), min(T, b + 1 + margin)
        if chunks and s <= chunks[-1][1]:
            chunks[-1] = (chunks[-1][0], e)
        else:
            chunks.append((s, e))
    return chunks


def stitch_chunks(parts: Sequence[Tensor], chunks: Sequence[Tuple[int, int]], T: int) -> Tensor:
    """The input's ``(T, D)`` trajectory from the chunks' ``parts[i] (end_i - start_i, D)`` (see the module
    docstring)."""
    if len(parts) != len(chunks) or not parts:
        raise ValueError(f"expected one part per chunk, got {len(parts)} parts for {len(chunks)} chunks")
    for (s, e), p in zip(chunks, parts):
        if p.dim() != 2 or p.shape[0] != e - s:
            raise ValueError(f"chunk [{s}, {e}): expected {e - s} frames, got shape {tuple(p.shape)}")
    out = parts[0].new_empty((T, parts[0].shape[1]))
    first, last = chunks[0], chunks[-1]
    out[: first[0]] = parts[0][0]
    out[last[1]:] = parts[-1][-1]
    for i, ((s, e), p) in enumerate(zip(chunks, parts)):
        out[s:e] = p
        if i + 1 < len(chunks):
            s2 = chunks[i + 1][0]
            if s2 > e:  # the pause between two chunks: from this chunk's last frame to the next one's first
                w = torch.arange(1, s2 - e + 1, dtype=p.dtype, device=p.device)[:, None] / (s2 - e + 1)
                out[e:s2] = p[-1] + w * (parts[i + 1][0] - p[-1])
    return out
