"""The trained HMM system: recognition models, tied context-dependent models with their trees, the unit bigram.

* ``recognizer``: a :class:`~torchlip.hmm.MultiStreamHMM` over the ``U`` context-independent units (all five
  streams; speech streams with more mixtures), used for recognition with the lip stream switched off.
* context-dependent models: per stream a pool of tied states (the leaves of that stream's trees, one tree per
  state position, HTS style), ``trees[stream][position]``, and transitions tied per centre unit,
  ``cd_log_transitions (U, E, K)`` / ``cd_log_entry (U, E)``. :meth:`HMMSystem.cd_model` builds a
  :class:`MultiStreamHMM` for any list of triphone contexts — seen in training or not: the trees answer.
* ``lm``: the back-off unit bigram (ARPA file in the model directory).

Model directory (written by :meth:`HMMSystem.save`, atomically)::

    model.json             format, kind "hmm", config, features, units, streams, trees, training history
    recognizer.safetensors the context-independent MultiStreamHMM
    tied.safetensors       tied pools (per stream) and the tied transitions
    units.arpa             the unit bigram
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, Optional, Sequence

import torch
from torch import Tensor

from torchlip.hmm import GaussianMixturePool, HMMSet, MSDPool, MultiStreamHMM
from torchlip.io import atomic_dir
from torchlip.lm import BigramLM
from torchlip.synthesis import MODEL_FORMAT, MODEL_VERSION, ModelFormatError, read_model_json
from torchlip.features.streams import MSD_STREAMS
from torchlip.system.data import context_label

__all__ = ["HMMSystem", "make_pool"]


def make_pool(stream: str, num_states: int, num_mixtures: int, dim: int, dtype=torch.float32):
    cls = MSDPool if stream in MSD_STREAMS else GaussianMixturePool
    return cls(num_states, num_mixtures, dim, dtype=dtype)


class HMMSystem:
    """See the module docstring. ``meta`` holds everything JSON (config, features, lip names, units)."""

    def __init__(self, recognizer: MultiStreamHMM, units: Sequence[str], meta: dict, *,
                 pools: Optional[Dict[str, GaussianMixturePool]] = None, trees: Optional[Dict[str, list]] = None,
                 cd_log_transitions: Optional[Tensor] = None, cd_log_entry: Optional[Tensor] = None,
                 lm: Optional[BigramLM] = None):
        self.recognizer = recognizer
        self.units = list(units)
        self.meta = meta
        self.pools = pools or {}
        self.trees = trees or {}
        self.cd_log_transitions = cd_log_transitions
        self.cd_log_entry = cd_log_entry
        self.lm = lm
        self._index = {u: i for i, u in enumerate(self.units)}

    @property
    def num_states(self) -> int:
        return int(self.recognizer.hmm_set.unit_num_states[0])

    @property
    def silence(self) -> str:
        return self.meta.get("silence", "sil")

    def unit_index(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise ValueError(f"unknown unit {name!r}; units are {self.units}") from None

    # -- context-dependent models -----------------------------------------------------------------------

    def tree_leaves(self, ctxs: Sequence[tuple]) -> Dict[str, Tensor]:
        """``stream -> (C, E)`` pool ids of the tied states of each context (through the trees)."""
        cache = self.__dict__.setdefault("_leaf_cache", {})
        todo = sorted({tuple(c) for c in ctxs if tuple(c) not in cache})
        if todo:  # trees are walked once per distinct context, then remembered
            walked = {}
            for s, trees in self.trees.items():
                offsets = self.meta["pool_offsets"][s]
                walked[s] = torch.stack([t.leaves(todo) + off for t, off in zip(trees, offsets)], 1)
            for i, c in enumerate(todo):
                cache[c] = {s: v[i] for s, v in walked.items()}
        return {s: torch.stack([cache[tuple(c)][s] for c in ctxs]) for s in self.trees}

    def cd_model(self, ctxs: Sequence[tuple]) -> MultiStreamHMM:
        """A :class:`MultiStreamHMM` with one unit per context ``(L, C, R)`` (order kept), sharing the tied pools."""
        if not self.trees:
            raise ValueError("the context-dependent models are not trained yet")
        E = self.num_states
        rec = self.recognizer.hmm_set
        hs = HMMSet([E] * len(ctxs), max_skip=rec.band_width - 2, entry_width=rec.entry_width,
                    names=[context_label(c) for c in ctxs], dtype=self.cd_log_transitions.dtype)
        centre = torch.tensor([self.unit_index(c[1]) for c in ctxs], dtype=torch.long)
        with torch.no_grad():
            hs.log_transitions.copy_(self.cd_log_transitions[centre].reshape(-1, hs.band_width))
            hs.log_entry.copy_(self.cd_log_entry[centre].reshape(-1))
        leaves = self.tree_leaves(ctxs)
        tying = {s: v.reshape(-1) for s, v in leaves.items()}
        return MultiStreamHMM(hs, {s: self.pools[s] for s in self.trees}, state_to_pool=tying)

    def store_cd_transitions(self, model: MultiStreamHMM, ctxs: Sequence[tuple]) -> None:
        """Copy tied transitions back from a context-dependent model (the first context of each centre)."""
        E, K = self.num_states, model.hmm_set.band_width
        band = model.hmm_set.log_transitions.detach().reshape(len(ctxs), E, K)
        entry = model.hmm_set.log_entry.detach().reshape(len(ctxs), E)
        for i, c in enumerate(ctxs):
            u = self.unit_index(c[1])
            self.cd_log_transitions[u] = band[i]
            self.cd_log_entry[u] = entry[i]

    # -- persistence ----------------------------------------------------------------------------------------

    def model_json(self) -> dict:
        import torchlip

        meta = dict(self.meta)
        meta.update({
            "format": MODEL_FORMAT, "version": MODEL_VERSION, "kind": "hmm", "torchlip_version": torchlip.__version__,
            "units": self.units,
            "recognizer": self.recognizer.config(),
            "trees": {s: [t.to_dict() for t in ts] for s, ts in self.trees.items()},
            "tied_pools": {s: {"kind": p.kind, "num_states": p.num_states, "num_mixtures": p.num_mixtures,
                               "dim": p.dim} for s, p in self.pools.items()},
        })
        return meta

    def write(self, folder: Path, readable: bool = True) -> None:
        """Write the model files into an existing (temporary) ``folder``; ``readable = False`` writes
        ``model.json`` without indentation (Python's C encoder, about 5x faster: what checkpoints use)."""
        from safetensors.torch import save_file

        folder = Path(folder)
        self.recognizer.save(folder / "recognizer.safetensors")
        tensors = {}
        for s, p in self.pools.items():
            for k, v in p.state_dict().items():
                tensors[f"{s}.{k}"] = v.detach().contiguous().clone()
        if self.cd_log_transitions is not None:
            tensors["cd_log_transitions"] = self.cd_log_transitions.contiguous().clone()
            tensors["cd_log_entry"] = self.cd_log_entry.contiguous().clone()
        if tensors:
            save_file(tensors, str(folder / "tied.safetensors"), metadata={"format": "torchlip.tied/1"})
        if self.lm is not None:
            self.lm.to_arpa(folder / "units.arpa")
        (folder / "model.json").write_text(json.dumps(self.model_json(), indent=1 if readable else None, sort_keys=True))

    def save(self, model_dir) -> Path:
        """Write the model directory whole or not at all."""
        with atomic_dir(model_dir) as tmp:
            self.write(tmp)
        return Path(model_dir)

    @classmethod
    def load(cls, model_dir, meta: Optional[dict] = None) -> "HMMSystem":
        """Read a directory written by :meth:`save` (or a checkpoint); refuses files torchlip did not write."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        from torchlip.hmm.tree import Tree

        model_dir = Path(model_dir)
        meta = read_model_json(model_dir) if meta is None else meta
        if meta.get("kind") != "hmm":
            raise ModelFormatError(f"{model_dir}: not an HMM system (kind {meta.get('kind')!r})")
        try:
            recognizer = MultiStreamHMM.load(model_dir / "recognizer.safetensors")
        except (ValueError, OSError, SafetensorError) as e:
            raise ModelFormatError(f"{model_dir / 'recognizer.safetensors'}: {e}") from None
        pools, trees, tr, en = {}, {}, None, None
        path = model_dir / "tied.safetensors"
        if path.exists():
            try:
                t = load_file(str(path))
            except (OSError, SafetensorError) as e:
                raise ModelFormatError(f"{path}: {e}") from None
            for s, spec in meta.get("tied_pools", {}).items():
                p = make_pool(s, spec["num_states"], spec["num_mixtures"], spec["dim"], dtype=t[f"{s}.means"].dtype)
                p.load_state_dict({k[len(s) + 1:]: v for k, v in t.items() if k.startswith(s + ".")}, strict=True)
                pools[s] = p
            trees = {s: [Tree.from_dict(d) for d in ds] for s, ds in meta.get("trees", {}).items()}
            tr, en = t.get("cd_log_transitions"), t.get("cd_log_entry")
        lm = BigramLM.from_arpa(model_dir / "units.arpa") if (model_dir / "units.arpa").exists() else None
        keep = {k: v for k, v in meta.items() if k not in ("format", "version", "kind", "torchlip_version", "units",
                                                           "recognizer", "trees", "tied_pools")}
        return cls(recognizer, meta["units"], keep, pools=pools, trees=trees, cd_log_transitions=tr,
                   cd_log_entry=en, lm=lm)
