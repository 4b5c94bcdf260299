"""Multi-stream HMM: an :class:`HMMSet` (topology, shared transitions) plus one state pool per stream.

``log b_j(o_t) = sum_s gamma_s log b_{s, pool_s(j)}(o_{t,s})``: stream ``s`` maps global emitting state ``j`` to
an entry of its (tied) pool through ``state_to_pool_<s> (N,)``. Each pool is evaluated once per batch; a
stream with weight 0 is not evaluated and its features may be absent.

Training and alignment score each sequence only on the pool entries its composite HMM uses, when that is
cheaper: for composite states ``states (B, S)`` and a pool of ``S_pool > S`` entries, stream ``s`` evaluates
entries ``pool_s(states[b, i])`` for sequence ``b`` alone, ``(B, T, S)`` (:class:`StateScores`), instead of the
whole pool for every frame, ``(B, T, S_pool)``. The cost per frame is then ``O(S M D)`` for composite HMMs of
``S`` states, however many leaves the trees grow (a tied pool grows with the data); a pool no larger than the
composite HMMs (the context-independent models) is still scored whole.
"""

from __future__ import annotations

import json
from typing import Dict, Mapping, NamedTuple, Optional

import torch
from torch import Tensor, nn

from torchlip.functional.hmm import ForwardBackward, Viterbi, check_lengths, forward_backward, log_partition, viterbi
from torchlip.hmm.emissions import GaussianMixturePool
from torchlip.hmm.msd import MSDPool
from torchlip.hmm.topology import Composite, HMMSet

__all__ = ["MultiStreamHMM", "StateScores"]


class StateScores(NamedTuple):
    """One stream scored for each sequence on its composite states' pool entries (see the module docstring).

    ``log_likelihood (B, T, S)``: ``log b_{pool_ids[b, i]}(o_bt)``; ``components (B, T, S, M)`` (component
    terms ``log c_jm + log N_jm(o_bt)``) or ``None``; ``pool_ids (B, S)``: the pool entry of each composite state.
    """

    log_likelihood: Tensor
    components: Optional[Tensor]
    pool_ids: Tensor


class MultiStreamHMM(nn.Module):
    """Multi-stream HMM over an :class:`HMMSet`.

    Args:
        hmm_set: unit topologies and transitions (shared by all streams).
        streams: ``name -> pool`` (:class:`GaussianMixturePool` or :class:`~torchlip.hmm.msd.MSDPool`).
        stream_weights: ``name -> gamma_s`` (default 1); 0 switches a stream off.
        state_to_pool: ``name -> (N,)`` long, the tying of global states to pool entries (default identity,
            which needs ``pool.num_states == N``).
    """

    def __init__(
        self,
        hmm_set: HMMSet,
        streams: Mapping[str, GaussianMixturePool],
        *,
        stream_weights: Optional[Mapping[str, float]] = None,
        state_to_pool: Optional[Mapping[str, Tensor]] = None,
    ):
        super().__init__()
        if len(streams) == 0:
            raise ValueError("streams: at least one stream is needed")
        self.hmm_set = hmm_set
        self.streams = nn.ModuleDict(dict(streams))
        self.stream_names = list(streams.keys())
        N = hmm_set.num_states
        state_to_pool = dict(state_to_pool or {})
        for name, pool in self.streams.items():
            idx = state_to_pool.pop(name, None)
            if idx is None:
                if pool.num_states != N:
                    raise ValueError(
                        f"state_to_pool: stream {name!r} has {pool.num_states} pool states for {N} HMM states; "
                        "give its tying"
                    )
                idx = torch.arange(N)
            idx = torch.as_tensor(idx, device=hmm_set.unit_offset.device)
            if idx.shape != (N,) or idx.dtype.is_floating_point:
                raise ValueError(f"state_to_pool[{name!r}]: expected integers of shape ({N},)")
            if int(idx.min()) < 0 or int(idx.max()) >= pool.num_states:
                raise ValueError(f"state_to_pool[{name!r}]: ids must be in [0, {pool.num_states})")
            self.register_buffer(f"state_to_pool_{name}", idx.long())
        if state_to_pool:
            raise ValueError(f"state_to_pool: unknown streams {sorted(state_to_pool)}")
        self.register_buffer("stream_weights", torch.ones(len(self.stream_names), dtype=torch.float64))
        if stream_weights:
            self.set_stream_weights(**stream_weights)

    # -- configuration ------------------------------------------------------------------------

    def set_stream_weights(self, **weights: float) -> None:
        """Set ``gamma_s`` by name; 0 switches a stream off (e.g. ``lips=0`` for recognition)."""
        for name, w in weights.items():
            if name not in self.streams:
                raise ValueError(f"stream_weights: unknown stream {name!r}; streams are {self.stream_names}")
            w = float(w)
            if not w >= 0 or w == float("inf"):
                raise ValueError(f"stream_weights[{name!r}]: must be finite and >= 0, got {w}")
            self.stream_weights[self.stream_names.index(name)] = w

    def active_streams(self):
        return [n for i, n in enumerate(self.stream_names) if float(self.stream_weights[i]) != 0.0]

    def stream_weight(self, name: str) -> float:
        return float(self.stream_weights[self.stream_names.index(name)])

    def state_to_pool(self, name: str) -> Tensor:
        return getattr(self, f"state_to_pool_{name}")

    # -- emissions ------------------------------------------------------------------------------

    def check_features(self, features: Mapping[str, Tensor], lengths=None):
        """Validate the active streams' features ``name -> (B, T, D_s)``; returns ``(features, lengths)``.

        Padding frames are replaced (zeros; unvoiced for MSD streams) so that they are never read.
        """
        if not isinstance(features, Mapping):
            raise ValueError("features: expected a mapping from stream name to a (B, T, D) tensor")
        active = self.active_streams()
        if not active:
            raise ValueError("stream_weights: every stream is switched off")
        unknown = set(features) - set(self.stream_names)
        if unknown:
            raise ValueError(f"features: unknown streams {sorted(unknown)}; streams are {self.stream_names}")
        shape = None
        out = {}
        for name in active:
            if name not in features:
                raise ValueError(f"features: missing stream {name!r} (its weight is non-zero)")
            x = features[name]
            if not isinstance(x, Tensor) or x.dim() != 3:
                raise ValueError(f"features[{name!r}]: expected a tensor of shape (B, T, D)")
            if shape is None:
                shape = x.shape[:2]
            elif x.shape[:2] != shape:
                raise ValueError(f"features[{name!r}]: (B, T) = {tuple(x.shape[:2])} differs from {tuple(shape)}")
            out[name] = x
        B, T = shape
        if B == 0:
            raise ValueError("features: empty batch (B = 0)")
        if T == 0:
            raise ValueError("features: zero-length sequences (T = 0)")
        lengths = check_lengths(lengths, B, T, device=next(iter(out.values())).device)
        pad = torch.arange(T, device=lengths.device)[None, :] >= lengths[:, None]
        for name, x in out.items():
            pool = self.streams[name]
            if pad.any():
                fill = float("nan") if pool.kind == "msd" else 0.0
                x = torch.where(pad[..., None], x.new_full((), fill), x)
            pool.check_observations(f"features[{name!r}]", x)
            out[name] = x.to(pool.means.dtype)
        return out, lengths

    def pool_log_likelihoods(
        self, features: Mapping[str, Tensor], *, return_components: bool = False, states: Optional[Tensor] = None
    ) -> Dict:
        """``name -> (B, T, S_pool)`` for every active stream (``(ll, components)`` pairs if asked).

        With composite ``states (B, S)``, a stream whose pool has more than ``S`` entries scores each sequence
        only on its own states' pool entries: :class:`StateScores` ``(B, T, S)`` (``components`` ``None`` unless
        asked), equal to rounding to the full result gathered at ``pool_s(states)``; the other streams give the
        full result (both kinds go to :meth:`state_log_emissions` and the statistics).
        """
        out = {}
        for n in self.active_streams():
            pool = self.streams[n]
            if states is None or states.shape[1] >= pool.num_states:
                out[n] = pool(features[n], return_components=return_components)
                continue
            ids = self.state_to_pool(n)[states]
            r = pool(features[n], return_components=return_components, states=ids)
            ll, comp = r if return_components else (r, None)
            out[n] = StateScores(ll, comp, ids)
        return out

    def state_log_emissions(self, pool_ll: Mapping[str, Tensor], states: Optional[Tensor] = None) -> Tensor:
        """``log b_j(o_t) = sum_s gamma_s pool_ll_s[..., pool_s(j)]`` for ``states (B, S)`` (default: all ``N``).

        ``pool_ll`` as :meth:`pool_log_likelihoods` returns it; :class:`StateScores` are already per composite
        state and need the ``states`` they were scored for.
        """
        total = None
        for n in self.active_streams():
            scores = pool_ll[n]
            if isinstance(scores, StateScores):
                if states is None or scores.pool_ids.shape != states.shape:
                    raise ValueError("states: StateScores need the composite states they were scored for")
                g = scores.log_likelihood
            else:
                ll = scores[0] if isinstance(scores, tuple) else scores
                idx = self.state_to_pool(n)
                if states is None:
                    g = ll[..., idx]
                else:
                    g = ll.gather(-1, idx[states][:, None, :].expand(ll.shape[0], ll.shape[1], states.shape[1]))
            w = self.stream_weight(n)
            g = g if w == 1.0 else w * g
            total = g if total is None else total + g
        return total

    # -- inference ------------------------------------------------------------------------------

    def composite(self, units: Tensor, unit_lengths: Optional[Tensor] = None) -> Composite:
        return self.hmm_set.composite(units, unit_lengths)

    def _emissions(self, features, lengths, units, unit_lengths):
        features, lengths = self.check_features(features, lengths)
        comp = self.composite(units, unit_lengths)
        if comp.states.shape[0] != lengths.shape[0]:
            raise ValueError(f"units: batch {comp.states.shape[0]} differs from features' batch {lengths.shape[0]}")
        em = self.state_log_emissions(self.pool_log_likelihoods(features, states=comp.states), comp.states)
        return em, comp, lengths

    def forward(self, features: Mapping[str, Tensor], units: Tensor, lengths=None, unit_lengths=None) -> Tensor:
        """Differentiable ``log p(O | composite(units))``, shape ``(B,)``."""
        em, comp, lengths = self._emissions(features, lengths, units, unit_lengths)
        return log_partition(em, comp.log_transitions, comp.log_initial, lengths, log_final=comp.log_final, banded=True)

    def forward_backward(self, features, units, lengths=None, unit_lengths=None) -> ForwardBackward:
        """Forward-backward on the composite HMMs; posteriors ``(B, T, S)`` over composite states."""
        em, comp, lengths = self._emissions(features, lengths, units, unit_lengths)
        return forward_backward(
            em, comp.log_transitions, comp.log_initial, lengths, log_final=comp.log_final, banded=True
        )

    @torch.no_grad()
    def component_posteriors(self, features, units, lengths=None, unit_lengths=None):
        """Occupation probabilities per stream, pool state and component (HTK's ``L_jsm(t)``).

        Returns ``(forward_backward result, {name: (B, T, S_pool, M)})``; for every active stream each
        frame's values sum to 1 (MSD streams: to 1 on voiced frames, 0 on unvoiced ones); pool entries no
        composite state uses have occupation 0 (see :meth:`pool_log_likelihoods` for what is scored).
        """
        features, lengths = self.check_features(features, lengths)
        comp = self.composite(units, unit_lengths)
        pool_ll = self.pool_log_likelihoods(features, return_components=True, states=comp.states)
        em = self.state_log_emissions(pool_ll, comp.states)
        fb = forward_backward(em, comp.log_transitions, comp.log_initial, lengths, log_final=comp.log_final, banded=True)
        out = {}
        gamma = fb.state_posteriors
        B, T, S = gamma.shape
        for n in self.active_streams():
            scores = pool_ll[n]
            P = self.streams[n].num_states
            if isinstance(scores, StateScores):
                ll, c, ids = scores
                post = gamma[..., None] * torch.exp(c - ll[..., None]).nan_to_num_(0.0)  # (B, T, S, M)
                M = post.shape[-1]
                out[n] = post.new_zeros(B, T, P, M).scatter_add_(2, ids[:, None, :, None].expand(B, T, S, M), post)
            else:
                ll, c = scores
                idx = self.state_to_pool(n)[comp.states]
                gp = gamma.new_zeros(B, T, P).scatter_add_(2, idx[:, None, :].expand(B, T, S), gamma)
                out[n] = gp[..., None] * torch.exp(c - ll[..., None]).nan_to_num_(0.0)
        return fb, out

    def align(self, features, units, lengths=None, unit_lengths=None):
        """Viterbi (forced) alignment: ``(best_log_likelihood (B,), state ids (B, T))`` (global ids, -1 on padding)."""
        em, comp, lengths = self._emissions(features, lengths, units, unit_lengths)
        v = viterbi(em, comp.log_transitions, comp.log_initial, lengths, log_final=comp.log_final, banded=True)
        ids = torch.where(v.paths >= 0, comp.states.gather(1, v.paths.clamp(min=0)), v.paths)
        return Viterbi(v.best_log_likelihood, ids)

    # -- persistence ----------------------------------------------------------------------------

    def config(self) -> dict:
        """Everything besides the tensors needed to rebuild this model (JSON-serialisable)."""
        hs = self.hmm_set
        return {
            "format": "torchlip.MultiStreamHMM/1",
            "num_states": hs.unit_num_states.tolist(),
            "max_skip": hs.band_width - 2,
            "entry_width": hs.entry_width,
            "names": hs.names,
            "dtype": str(hs.log_transitions.dtype).replace("torch.", ""),
            "streams": [
                {"name": n, "kind": p.kind, "num_states": p.num_states, "num_mixtures": p.num_mixtures,
                 "dim": p.dim, "dtype": str(p.means.dtype).replace("torch.", "")}
                for n, p in self.streams.items()
            ],
        }

    def save(self, path) -> None:
        """Save as safetensors: the state dict (tensors only) plus :meth:`config` as JSON metadata."""
        from safetensors.torch import save_file

        tensors = {k: v.detach().contiguous().clone() for k, v in self.state_dict().items()}
        save_file(tensors, str(path), metadata={"config": json.dumps(self.config())})

    @classmethod
    def load(cls, path, *, device=None) -> "MultiStreamHMM":
        """Rebuild a model written by :meth:`save` (no pickle involved)."""
        from safetensors import safe_open
        from safetensors.torch import load_file

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        if "config" not in meta:
            raise ValueError(f"path: {path} has no torchlip model configuration")
        cfg = json.loads(meta["config"])
        if cfg.get("format") != "torchlip.MultiStreamHMM/1":
            raise ValueError(f"path: unsupported format {cfg.get('format')!r}")
        tensors = load_file(str(path), device=str(device) if device is not None else "cpu")
        hs = HMMSet(cfg["num_states"], max_skip=cfg["max_skip"], entry_width=cfg["entry_width"],
                    names=cfg["names"], dtype=getattr(torch, cfg["dtype"]), device=device)
        streams, tying = {}, {}
        for sc in cfg["streams"]:
            kind = {"gmm": GaussianMixturePool, "msd": MSDPool}[sc["kind"]]
            streams[sc["name"]] = kind(sc["num_states"], sc["num_mixtures"], sc["dim"],
                                       dtype=getattr(torch, sc["dtype"]), device=device)
            tying[sc["name"]] = tensors[f"state_to_pool_{sc['name']}"]
        model = cls(hs, streams, state_to_pool=tying)
        model.load_state_dict(tensors, strict=True)
        return model
