"""HERest accumulators: additive sufficient statistics of a multi-stream HMM.

For stream ``s``, pool state ``j`` and component ``m``, with ``L_jm(t) = p(q_t = j, m_t = m | O)``
(HTK's occupation probability; within a stream it does not depend on the stream weights):

* ``occupancy[j, m] = sum_t L_jm(t)``, ``first[j, m] = sum_t L_jm(t) o_t``, ``second[j, m] = sum_t L_jm(t) o_t^2``;
* MSD streams also ``space[j] = (sum_t L_j(t) [voiced_t], sum_t L_j(t) [unvoiced_t])``;
* ``transitions (N, K)``: expected counts of ``a(i -> i + k)`` (exit included), ``entry (N,)``: of ``a(entry -> i)``.

Statistics add (``a + b``) and reduce across processes with :meth:`HMMStats.all_reduce`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Optional

import torch
from torch import Tensor

from torchlip.distributed import all_reduce
from torchlip.functional.hmm import forward_backward
from torchlip.hmm.multistream import MultiStreamHMM, StateScores

__all__ = ["StreamStats", "HMMStats", "accumulate", "accumulate_alignment", "zero_stats"]


@dataclass
class StreamStats:
    occupancy: Tensor  # (S, M)
    first: Tensor  # (S, M, D)
    second: Tensor  # (S, M, D)
    space: Optional[Tensor] = None  # (S, 2) for MSD streams

    def tensors(self) -> List[Tensor]:
        return [self.occupancy, self.first, self.second] + ([self.space] if self.space is not None else [])

    def __add__(self, other: "StreamStats") -> "StreamStats":
        return StreamStats(
            self.occupancy + other.occupancy,
            self.first + other.first,
            self.second + other.second,
            None if self.space is None else self.space + other.space,
        )


@dataclass
class HMMStats:
    """Accumulated statistics; ``log_likelihood`` is the total over ``num_sequences`` (``num_frames`` frames)."""

    streams: Dict[str, StreamStats]
    transitions: Tensor  # (N, K)
    entry: Tensor  # (N,)
    log_likelihood: Tensor = field(default_factory=lambda: torch.zeros((), dtype=torch.float64))
    num_frames: Tensor = field(default_factory=lambda: torch.zeros((), dtype=torch.float64))
    num_sequences: Tensor = field(default_factory=lambda: torch.zeros((), dtype=torch.float64))
    num_rejected: Tensor = field(default_factory=lambda: torch.zeros((), dtype=torch.float64))

    def tensors(self) -> List[Tensor]:
        out = []
        for name in sorted(self.streams):
            out += self.streams[name].tensors()
        return out + [self.transitions, self.entry, self.log_likelihood, self.num_frames, self.num_sequences,
                      self.num_rejected]

    def __add__(self, other: "HMMStats") -> "HMMStats":
        if set(self.streams) != set(other.streams):
            raise ValueError(f"other: streams {sorted(other.streams)} differ from {sorted(self.streams)}")
        return HMMStats(
            {n: self.streams[n] + other.streams[n] for n in self.streams},
            self.transitions + other.transitions,
            self.entry + other.entry,
            self.log_likelihood + other.log_likelihood,
            self.num_frames + other.num_frames,
            self.num_sequences + other.num_sequences,
            self.num_rejected + other.num_rejected,
        )

    def all_reduce(self, group=None) -> "HMMStats":
        """Sum the statistics over all processes of ``group`` in place (``torch.distributed``, e.g. gloo)."""
        all_reduce(self.tensors(), group)
        return self

    @property
    def average_log_likelihood(self) -> float:
        """Log-likelihood per frame (HERest's "average log prob per frame")."""
        return float(self.log_likelihood / self.num_frames.clamp(min=1))


def zero_stats(model: MultiStreamHMM, streams=None) -> HMMStats:
    """Empty accumulators for ``model`` (every stream, or ``streams``)."""
    streams = model.stream_names if streams is None else streams
    out = {}
    for n in streams:
        p = model.streams[n]
        S, M, D = p.means.shape
        kw = dict(dtype=torch.float64, device=p.means.device)
        out[n] = StreamStats(
            torch.zeros(S, M, **kw), torch.zeros(S, M, D, **kw), torch.zeros(S, M, D, **kw),
            torch.zeros(S, 2, **kw) if p.kind == "msd" else None,
        )
    hs = model.hmm_set
    kw = dict(dtype=torch.float64, device=hs.log_transitions.device)
    return HMMStats(out, torch.zeros(hs.log_transitions.shape, **kw), torch.zeros(hs.num_states, **kw))


def _composite_with_leaves(model: MultiStreamHMM, units, unit_lengths):
    """The composite built from leaf copies of the transition parameters (for the VJP of its statistics)."""
    hs = model.hmm_set
    with torch.enable_grad():
        band = hs.log_transitions.detach().clone().requires_grad_(True)
        entry = hs.log_entry.detach().clone().requires_grad_(True)
        graph = hs.composite(units, unit_lengths, log_transitions=band, log_entry=entry)
    comp = type(graph)(*(t.detach() for t in graph))
    return comp, (graph, band, entry)


def _per_state(a: Tensor, M: int) -> Tensor:
    """Component-major ``(B, M S, D)`` sums -> ``(B S, M, D)`` float64 rows, one per composite state."""
    B, MS, D = a.shape
    S = MS // M
    return a.reshape(B, M, S, D).transpose(1, 2).reshape(B * S, M, D).to(torch.float64)


def _observed(pool, x: Tensor, g: Tensor, st: StreamStats, space_rows=None):
    """Frames this stream adds statistics for: ``(x, g)`` with unobserved frames zeroed (and MSD ``space`` added).

    ``g (B, T, C)``: occupations of ``C`` columns (pool entries or composite states); for MSD streams the
    space counts ``sum_t g (voiced, unvoiced)`` are added to rows ``space_rows (B C,)`` of ``st.space``
    (``None``: the columns are the pool entries themselves).
    """
    if pool.kind == "msd":
        voiced = ~torch.isnan(x).all(-1)  # (B, T)
        v = voiced[..., None].to(g.dtype)
        if space_rows is None:
            st.space[:, 0] += (g * v).sum((0, 1)).to(torch.float64)
            st.space[:, 1] += (g * (1 - v)).sum((0, 1)).to(torch.float64)
        else:
            space = torch.stack([(g * v).sum(1), (g * (1 - v)).sum(1)], -1)  # (B, C, 2)
            st.space.index_add_(0, space_rows, space.reshape(-1, 2).to(torch.float64))
        return torch.where(voiced[..., None], x, x.new_zeros(())), g
    miss = pool.missing(x)  # frames not observed in this stream add nothing
    if miss is None:
        return x, g
    return torch.where(miss[..., None], x.new_zeros(()), x), g * (~miss)[..., None].to(g.dtype)


def _collect(model, features, comp, graph, lengths, gamma, xi, log_likelihood, ok, pool_ll) -> HMMStats:
    """Statistics from composite-state posteriors ``gamma (B, T, S)`` and banded ``xi (B, S, K)``.

    ``pool_ll``: per active stream what :meth:`~torchlip.hmm.multistream.MultiStreamHMM.pool_log_likelihoods`
    gives for the composite states, either

    * :class:`StateScores` ``(B, T, S)``: the sums run over the composite states, whose pool entries are
      ``j(b, i) = pool(states[b, i])``::

          L_bim(t) = gamma_bi(t) p(m | o_bt, j(b, i))                     (B, T, M, S)
          occupancy[j] += sum_t L_bim(t),  first[j] += sum_t L_bim(t) o_bt,  second[j] += sum_t L_bim(t) o_bt^2

      (per sequence: products ``(M S, T) @ (T, D)``), added into rows ``j(b, i)`` with ``index_add``: the
      cost per frame is ``O(S M D)`` however many entries the pool has; or
    * the full pool's ``(ll, components)`` ``(B, T, S_pool)`` (a pool no larger than the composite HMMs):
      ``gamma`` is summed onto the pool entries first, ``L_jm(t)`` ``(B, T, M, S_pool)``, and the sums are
      products ``(M S_pool, B T) @ (B T, D)``: ``O(S_pool M D)`` per frame.

    Either way pool entries no composite state uses get exactly 0.
    """
    B, T, S = gamma.shape
    stats = zero_stats(model, model.active_streams())
    acc_dtype = torch.float64
    for n in model.active_streams():
        pool = model.streams[n]
        scores = pool_ll[n]
        M, D = pool.means.shape[1:]
        st = stats.streams[n]
        if isinstance(scores, StateScores):
            rows = scores.pool_ids.reshape(-1)  # (B S,): pool entry of each composite state
            comp_ms = scores.components.transpose(-1, -2)  # (B, T, M, S)
            resp = torch.exp(comp_ms - scores.log_likelihood[:, :, None, :]).nan_to_num_(0.0)  # p(m | o, j)
            x, g = _observed(pool, features[n], gamma, st, rows)
            occ = resp.mul_(g[:, :, None, :]).reshape(B, T, M * S)  # L_bim(t)
            occ_t = occ.transpose(1, 2)  # (B, M S, T)
            st.occupancy.index_add_(0, rows, _per_state(occ.sum(1)[..., None], M)[..., 0])
            # two batched products (no (B, T, 2 D) copy of [o, o^2])
            st.first.index_add_(0, rows, _per_state(torch.bmm(occ_t, x), M))
            st.second.index_add_(0, rows, _per_state(torch.bmm(occ_t, x * x), M))
            continue
        ll, comp_terms = scores
        P = ll.shape[-1]
        idx = model.state_to_pool(n)[comp.states]  # (B, S)
        gp = gamma.new_zeros(B, T, P).scatter_add_(2, idx[:, None, :].expand(B, T, S), gamma)  # (B, T, P)
        comp_ms = comp_terms.transpose(-1, -2)  # (B, T, M, P)
        resp = torch.exp(comp_ms - ll[..., None, :]).nan_to_num_(0.0)  # p(m | o, j)
        x, gp = _observed(pool, features[n], gp, st)
        occ = resp.mul_(gp[..., None, :]).reshape(B * T, M * P)  # L_jm(t), component-major
        xf = x.reshape(B * T, D)
        occ_t = occ.t()
        st.occupancy += occ.sum(0).reshape(M, P).t().to(acc_dtype)
        # two products (no (N, 2 D) copy of [o, o^2])
        st.first += (occ_t @ xf).reshape(M, P, D).transpose(0, 1).to(acc_dtype)
        st.second += (occ_t @ (xf * xf)).reshape(M, P, D).transpose(0, 1).to(acc_dtype)
    # transition counts: VJP of the composite's gather back to the shared (N, K) / (N,) parameters
    c, band, entry = graph
    with torch.enable_grad():
        idx_last = (lengths - 1)[:, None, None].expand(B, 1, S)
        g0, gl = gamma[:, 0], gamma.gather(1, idx_last)[:, 0]
        gt, ge = torch.autograd.grad(
            (c.log_transitions, c.log_initial, c.log_final), (band, entry), (xi, g0, gl), allow_unused=True
        )
    tr = gt.to(acc_dtype)
    # final (exit) counts were added to the exit column by the VJP of log_final
    stats.transitions += tr
    stats.entry += ge.to(acc_dtype)
    stats.log_likelihood += log_likelihood[ok].to(acc_dtype).sum()
    stats.num_frames += lengths[ok].sum().to(acc_dtype)
    stats.num_sequences += ok.sum().to(acc_dtype)
    stats.num_rejected += (~ok).sum().to(acc_dtype)
    # streams switched off get zero statistics
    full = zero_stats(model)
    full.streams.update(stats.streams)
    stats.streams = full.streams
    return stats


@torch.no_grad()
def accumulate(
    model: MultiStreamHMM,
    features: Mapping[str, Tensor],
    units: Tensor,
    lengths=None,
    unit_lengths=None,
) -> HMMStats:
    """HERest E-step on a batch: forward-backward on the composite HMMs of ``units (B, L)``.

    Sequences with no path (``log p(O) = -inf``) contribute nothing and are counted in ``num_rejected``.
    """
    features, lengths = model.check_features(features, lengths)
    comp, graph = _composite_with_leaves(model, units, unit_lengths)
    if comp.states.shape[0] != lengths.shape[0]:
        raise ValueError(f"units: batch {comp.states.shape[0]} differs from features' batch {lengths.shape[0]}")
    pool_ll = model.pool_log_likelihoods(features, return_components=True, states=comp.states)
    em = model.state_log_emissions(pool_ll, comp.states)
    fb = forward_backward(
        em, comp.log_transitions, comp.log_initial, lengths, log_final=comp.log_final, banded=True,
        return_transitions=True,
    )
    ok = torch.isfinite(fb.log_likelihood)
    return _collect(model, features, comp, graph, lengths, fb.state_posteriors, fb.transition_posteriors,
                    fb.log_likelihood, ok, pool_ll)


@torch.no_grad()
def accumulate_alignment(
    model: MultiStreamHMM,
    features: Mapping[str, Tensor],
    units: Tensor,
    paths: Tensor,
    lengths=None,
    unit_lengths=None,
) -> HMMStats:
    """Statistics from a hard alignment (HInit): ``paths (B, T)`` are composite-state positions (``0..S-1``).

    Consecutive positions may advance by ``0..K-1`` states; ``log_likelihood`` is that of the given path.
    """
    features, lengths = model.check_features(features, lengths)
    comp, graph = _composite_with_leaves(model, units, unit_lengths)
    B, S = comp.states.shape
    if B != lengths.shape[0]:
        raise ValueError(f"units: batch {B} differs from features' batch {lengths.shape[0]}")
    T = lengths.new_tensor(0) + next(iter(features.values())).shape[1]
    paths = torch.as_tensor(paths, device=lengths.device).long()
    if paths.shape != (B, int(T)):
        raise ValueError(f"paths: expected shape ({B}, {int(T)}), got {tuple(paths.shape)}")
    inside = torch.arange(int(T), device=lengths.device)[None, :] < lengths[:, None]
    rejected = ((paths < 0) & inside).any(1)  # e.g. Viterbi found no path
    p = torch.where(inside & ~rejected[:, None], paths, torch.zeros((), dtype=torch.long, device=paths.device))
    if bool((p >= comp.num_states[:, None]).any()):
        raise ValueError("paths: state positions outside the composite HMM")
    K = comp.log_transitions.shape[-1]
    step = p[:, 1:] - p[:, :-1]
    move = inside[:, 1:] & ~rejected[:, None]
    if bool(((step < 0) | (step >= K))[move].any()):
        raise ValueError(f"paths: consecutive positions must advance by 0..{K - 1} states")
    pool_ll = model.pool_log_likelihoods(features, return_components=True, states=comp.states)
    em = model.state_log_emissions(pool_ll, comp.states)
    dtype = em.dtype
    gamma = torch.zeros(B, int(T), S, dtype=dtype, device=em.device)
    gamma.scatter_(2, p[..., None], inside[..., None].to(dtype))
    xi = torch.zeros(B, S, K, dtype=dtype, device=em.device)
    flat = (p[:, :-1] * K + step.clamp(0, K - 1))
    xi.view(B, S * K).scatter_add_(1, flat, move.to(dtype))
    # path score
    ll = (em.gather(2, p[..., None])[..., 0] * inside).sum(1)
    ll = ll + comp.log_initial.gather(1, p[:, :1])[:, 0]
    ll = ll + comp.log_final.gather(1, p.gather(1, (lengths - 1)[:, None]))[:, 0]
    tr = comp.log_transitions.reshape(B, S * K).gather(1, flat)
    ll = ll + torch.where(move, tr, tr.new_zeros(())).sum(1)
    ok = torch.isfinite(ll) & ~rejected
    gamma = gamma * ok[:, None, None]
    xi = xi * ok[:, None, None]
    return _collect(model, features, comp, graph, lengths, gamma, xi, ll, ok, pool_ll)
