"""Training data of the HMM system: streams per utterance, unit labels, contexts and batches.

The streams (the seed's five, F0 as three MSD streams) are those of :mod:`torchlip.features.streams`,
re-exported here with :func:`~torchlip.corpus.labels.unit_frames`, for the recipe.

Units come from the utterance's phone labels through the configured inventory (silence phones become the
silence unit, consecutive identical units merge into one segment), or from data-driven motion units fitted
on the training lip trajectories. Contexts are triphones ``(L, C, R)`` with the silence unit at the edges.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Sequence

import torch
from torch import Tensor

from torchlip.corpus.labels import Segment, merge_segments
from torchlip.features.streams import STREAMS
from torchlip.units import get_inventory, get_phone_set

__all__ = ["Item", "corpus_phone_set", "contexts", "context_label", "make_batches", "unit_names"]


@dataclass
class Item:
    """One training utterance: ``features`` name → ``(T, D)``, units with frame spans."""

    id: str
    features: Dict[str, Tensor]
    units: List[str] = field(default_factory=list)
    spans: List[tuple] = field(default_factory=list)  # (first frame, end frame) per unit

    @property
    def n_frames(self) -> int:
        return int(self.features["speech"].shape[0])


def corpus_phone_set(root, configured: str = "") -> str:
    """The phone set of the labels: the config's, else the corpus's ``corpus.json`` ``phone_set``, else arpabet."""
    if configured:
        return configured
    try:
        meta = json.loads((Path(root) / "corpus.json").read_text())
        return str(meta.get("phone_set", "arpabet"))
    except (OSError, ValueError):
        return "arpabet"


def unit_names(inventory: str, phone_set: str, silence: str = "sil", motion_units: int = 0) -> List[str]:
    """The unit inventory of the system, silence unit last (when separate)."""
    if inventory == "motion":
        names = [f"mu{k}" for k in range(motion_units)]
    else:
        inv = get_inventory(inventory, phone_set)
        names = list(inv.classes)
        if silence:
            ps = get_phone_set(phone_set)
            used = {inv.unit(p) for p in ps if not p.is_silence}
            names = [n for n in names if n in used]
    if silence and silence not in names:
        names.append(silence)
    return names


def contexts(units: Sequence[str], boundary: str = "sil") -> List[tuple]:
    """Triphone contexts ``(L, C, R)`` of a unit sequence; the utterance edges read as ``boundary``."""
    u = list(units)
    return [(u[i - 1] if i > 0 else boundary, c, u[i + 1] if i + 1 < len(u) else boundary) for i, c in enumerate(u)]


def context_label(ctx: tuple) -> str:
    return f"{ctx[0]}-{ctx[1]}+{ctx[2]}"


def make_batches(items: Sequence[Item], unit_ids: Sequence[Sequence[int]], batch_frames: int,
                 streams: Sequence[str] = STREAMS) -> List[dict]:
    """Length-sorted batches of at most ``batch_frames`` padded frames: dicts with ``features``, ``units``,
    ``lengths``, ``unit_lengths`` and ``index`` (positions in ``items``)."""
    order = sorted(range(len(items)), key=lambda i: (items[i].n_frames, items[i].id))
    batches, cur = [], []
    for i in order:
        T = items[i].n_frames
        if cur and (len(cur) + 1) * T > batch_frames:
            batches.append(cur)
            cur = []
        cur.append(i)
    if cur:
        batches.append(cur)
    out = []
    for idx in batches:
        T = max(items[i].n_frames for i in idx)
        L = max(len(unit_ids[i]) for i in idx)
        feats = {}
        for s in streams:
            D = items[idx[0]].features[s].shape[1]
            x = torch.zeros(len(idx), T, D)
            for b, i in enumerate(idx):
                f = items[i].features[s]
                x[b, : f.shape[0]] = f
            feats[s] = x
        units = torch.zeros(len(idx), L, dtype=torch.long)
        for b, i in enumerate(idx):
            units[b, : len(unit_ids[i])] = torch.as_tensor(list(unit_ids[i]), dtype=torch.long)
        out.append({
            "features": feats,
            "units": units,
            "lengths": torch.tensor([items[i].n_frames for i in idx]),
            "unit_lengths": torch.tensor([len(unit_ids[i]) for i in idx]),
            "index": list(idx),
        })
    return out
