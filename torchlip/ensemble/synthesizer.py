"""The :class:`~torchlip.synthesis.LipSynthesizer` of ensemble model directories (``kind = "ensemble"``)::

    MODEL_DIR/model.json                  kind "ensemble": config, features, lip names, corpus split, and
                                          "members": [{"dir": "members/joint-0", "kind": "joint", "seed": 0,
                                                       "weight": 0.5}, ...]
    MODEL_DIR/members/<kind>-<seed>/      one complete model directory per member (model.json + tensors)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional, Sequence

import torch
from torch import Tensor

from torchlip.ensemble.config import SPREAD
from torchlip.ensemble.functional import fuse_trajectories
from torchlip.synthesis import FrameSynthesizer, LipSynthesizer, ModelFormatError, Synthesis, meta_field

__all__ = ["EnsembleLipSynthesizer", "member_global_std"]


def member_global_std(members: Sequence[FrameSynthesizer], weights: Sequence[float]) -> Tensor:
    """``(D,)`` ``sqrt(Σ_k w_k GV_k)``: the square root of the members' weighted global variances of the static
    lips (each member's ``model.gv_mean``: the mean over its training utterances of each utterance's variance,
    in the data's units), the target of ``spread = "gv"``."""
    gv = []
    for m in members:
        g = getattr(getattr(m, "model", None), "gv_mean", None)
        if not isinstance(g, Tensor) or g.shape != (len(m.lip_names),):
            raise ValueError(f"spread = 'gv': a {m.kind!r} member has no global-variance statistics")
        gv.append(g.detach().double())
    w = torch.tensor(weights, dtype=torch.float64)
    target = torch.einsum("k,kd->d", w / w.sum(), torch.stack(gv)).sqrt()
    if not bool(torch.isfinite(target).all()) or bool((target <= 0).any()):
        raise ValueError(f"spread = 'gv': the members' global variances {target.pow(2).tolist()} are not positive")
    return target


class EnsembleLipSynthesizer(FrameSynthesizer):
    """:class:`~torchlip.synthesis.LipSynthesizer` for ``kind = "ensemble"`` model directories.

    ``synth(waveform, sr)`` runs the shared speech front end once, every member's ``synth_features`` on its
    streams, and :func:`torchlip.ensemble.fuse_trajectories` over their trajectories with the members' weights.
    ``variance`` is the weighted mean of the members' variances where every member gives one; ``states`` is
    ``None`` (the members' states are not comparable).

    ``LipSynthesizer.load(dir, threads=...)`` sets every member's torch threads.
    """

    kind = "ensemble"

    def __init__(self, members: Sequence[FrameSynthesizer], weights: Sequence[float], spread: str = "members",
                 meta: Optional[dict] = None, threads: Optional[int] = None):
        members = list(members)
        if not members or len(weights) != len(members):
            raise ValueError(f"an ensemble needs members and one weight each, got {len(members)} and {len(weights)}")
        first = members[0]
        for m in members[1:]:
            if tuple(m.lip_names) != tuple(first.lip_names) or float(m.frame_rate) != float(first.frame_rate):
                raise ValueError(f"ensemble members disagree: lips {m.lip_names} at {m.frame_rate} Hz against "
                                 f"{first.lip_names} at {first.frame_rate} Hz")
            if m.feature_config.to_json() != first.feature_config.to_json():
                raise ValueError("ensemble members were trained on different speech front ends")
        if spread not in SPREAD:
            raise ValueError(f"spread: expected one of {list(SPREAD)}, got {spread!r}")
        self.members = members
        self.weights = [float(w) for w in weights]
        self.spread = spread
        self.target_std = member_global_std(members, self.weights) if spread == "gv" else None
        self.feature_config = first.feature_config
        self.lip_names = tuple(first.lip_names)
        self.frame_rate = float(first.frame_rate)
        self.meta = meta or {}
        self.threads = first.threads if threads is None else int(threads)
        if threads is not None:
            for m in members:
                m.threads = int(threads)

    @classmethod
    def _load(cls, model_dir: Path, meta: dict, threads: Optional[int] = None, **kwargs) -> "EnsembleLipSynthesizer":
        if kwargs:
            raise TypeError(f"EnsembleLipSynthesizer.load: unexpected argument(s) {sorted(kwargs)}")
        entries = meta_field(meta, "members", list, model_dir, "ensemble")
        if not entries:
            raise ModelFormatError(f"{model_dir}: ensemble model without members")
        members, weights = [], []
        for e in entries:
            if not isinstance(e, dict) or not isinstance(e.get("dir"), str) or not isinstance(e.get("weight"), (int, float)):
                raise ModelFormatError(f"{model_dir}: ensemble member entry {e!r}: expected {{'dir': str, 'weight': number}}")
            sub = (model_dir / e["dir"]).resolve()
            if model_dir.resolve() not in sub.parents:
                raise ModelFormatError(f"{model_dir}: ensemble member {e['dir']!r} lies outside the model directory")
            m = LipSynthesizer.load(sub)
            if not isinstance(m, FrameSynthesizer):
                raise ModelFormatError(f"{sub}: a {m.kind!r} model cannot be an ensemble member (frame-level kinds only)")
            members.append(m)
            weights.append(float(e["weight"]))
        spread = ((meta.get("config") or {}).get("ensemble") or {}).get("spread", "members")
        try:
            return cls(members, weights, spread, meta, threads)
        except ValueError as e:
            raise ModelFormatError(f"{model_dir}: {e}") from None

    def save(self, model_dir, member_dirs: Optional[Sequence[Path]] = None) -> Path:
        """Write the ensemble's model folder: every member as a complete model folder under ``members/`` (the
        ``dir`` of each ``meta["members"]`` entry; copied from ``member_dirs`` where given, else written by the
        member's own ``save``) and ``model.json`` (``self.meta``)."""
        import shutil

        from torchlip.modeldir import write_model_json

        model_dir = Path(model_dir)
        entries = self.meta.get("members") or []
        if len(entries) != len(self.members):
            raise ValueError(f"{model_dir}: the ensemble's meta lists {len(entries)} members, it has {len(self.members)}")
        model_dir.mkdir(parents=True, exist_ok=True)
        for i, (e, m) in enumerate(zip(entries, self.members)):
            if member_dirs is not None:
                shutil.copytree(member_dirs[i], model_dir / e["dir"])
            else:
                m.save(model_dir / e["dir"])
        write_model_json(model_dir, self.meta)
        return model_dir

    @torch.no_grad()
    def synth_features(self, speech: List[Tensor], lf0: List[Tensor], voiced: List[Tensor]) -> List[Synthesis]:
        """Synthesis from precomputed speech streams (lists of ``(T_i, 39)``, ``(T_i, 3)``, ``(T_i, 3)``)."""
        outs = [m.synth_features(speech, lf0, voiced) for m in self.members]  # K lists of N results
        res = []
        for i in range(len(speech)):
            parts = [o[i] for o in outs]
            T = min(p.trajectory.shape[0] for p in parts)
            y = torch.stack([p.trajectory[:T].double() for p in parts])  # (K, T, D)
            spread = "target" if self.spread == "gv" else self.spread  # target_std: set for "gv" only
            traj = fuse_trajectories(y, self.weights, spread, self.target_std).float()
            var = None
            if all(p.variance is not None for p in parts):
                w = torch.tensor(self.weights, dtype=torch.float64)
                var = torch.einsum("k,ktd->td", w / w.sum(), torch.stack([p.variance[:T].double() for p in parts])).float()
            res.append(Synthesis(trajectory=traj, lip_names=self.lip_names, frame_rate=self.frame_rate, variance=var))
        return res
