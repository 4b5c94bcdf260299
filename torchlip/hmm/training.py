"""Training by EM in the HTK way: HCompV flat start, HInit, HERest re-estimation, HHEd ``CL``, ``TI``, ``MU``.

A *batch* is a mapping with ``features`` (``name -> (B, T, D_s)``), ``units (B, L)`` and optionally
``lengths (B,)`` and ``unit_lengths (B,)``. Functions that iterate over data take any re-iterable of batches.

Distributed training (HERest ``-p``: parallel accumulators): each process passes its share of the batches
and a ``reduce`` hook, ``reduce(tensors)``, that sums a list of tensors in place over the processes
(:func:`torchlip.distributed.all_reduce` for ``torch.distributed``). Every function here applies it to its accumulators before they are used, so every process ends
with the same model; a process without batches contributes zeros.

One re-estimation (:func:`reestimate`) is the M-step of HInit, HRest and HERest alike:
reduce the statistics, tie the transition counts of state groups (HHEd ``TI``), report the log-likelihood
of the E-step (total and per stream, as HERest prints it), update (:func:`update`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import Callable, Dict, Iterable, List, Mapping, Optional, Sequence

import torch
from torch import Tensor

from torchlip.distributed import Reduce, all_reduce
from torchlip.hmm.emissions import MIN_VARIANCE
from torchlip.hmm.multistream import MultiStreamHMM
from torchlip.hmm.stats import HMMStats, StreamStats, accumulate, accumulate_alignment, zero_stats
from torchlip.hmm.tree import ClusterStats

__all__ = [
    "Reestimation",
    "stream_log_likelihoods",
    "tie_transitions",
    "update",
    "update_pool",
    "reestimate",
    "herest",
    "global_statistics",
    "flat_start",
    "clone_statistics",
    "split_mixtures",
    "uniform_segmentation",
    "hinit",
    "hrest",
]

_LOG_2PI = math.log(2 * math.pi)


def _reduce_hook(reduce: Optional[Reduce], distributed: bool, group) -> Optional[Reduce]:
    if distributed and reduce is not None:
        raise ValueError("reduce: give either reduce or distributed=True, not both")
    return partial(all_reduce, group=group) if distributed else reduce


def _batch_args(batch: Mapping):
    if not isinstance(batch, Mapping) or "features" not in batch or "units" not in batch:
        raise ValueError("batches: each batch must be a mapping with 'features' and 'units'")
    return batch["features"], batch["units"], batch.get("lengths"), batch.get("unit_lengths")


def _summed(stats: Optional[HMMStats], s: HMMStats) -> HMMStats:
    return s if stats is None else stats + s


def _or_zero(model: MultiStreamHMM, stats: Optional[HMMStats], reduce: Optional[Reduce], what: str) -> HMMStats:
    """``stats``, or zeros for a process without data that still takes part in the reduction."""
    if stats is not None:
        return stats
    if reduce is None:
        raise ValueError(f"{what}: no data")
    return zero_stats(model)


@dataclass
class Reestimation:
    """The report of one re-estimation, all under the model *before* its update.

    ``log_likelihood``: ``log p(O)`` per frame (the E-step's total over ``num_frames`` frames of
    ``num_sequences`` sequences; ``num_rejected`` had no path and contribute nothing); ``streams``: per
    stream ``name ->`` :func:`stream_log_likelihoods` per frame.
    """

    log_likelihood: float
    streams: Dict[str, float]
    num_frames: int
    num_sequences: int
    num_rejected: int


@torch.no_grad()
def stream_log_likelihoods(model: MultiStreamHMM, stats: HMMStats) -> Dict[str, float]:
    """Expected log-likelihood of each stream's observations under the current parameters (HERest's per-stream
    report), from the statistics alone:

    .. math::

        \\sum_t \\sum_{jm} L_{jm}(t) \\log [w_{jm} \\mathcal{N}(o_t; \\mu_{jm}, \\Sigma_{jm})]
        = \\sum_{jm} \\gamma_{jm} \\log w_{jm}
          - \\tfrac12 \\sum_{jm} [\\gamma_{jm} (D \\log 2\\pi + \\log|\\Sigma_{jm}|)
          + \\sum_d (s^{(2)}_{jmd} - 2 \\mu_{jmd} s^{(1)}_{jmd} + \\mu_{jmd}^2 \\gamma_{jm}) / \\sigma^2_{jmd}]

    with ``gamma = occupancy``, ``s1 = first``, ``s2 = second``; MSD streams add ``sum_j space_j . log
    (space weights)_j``. Totals (divide by the number of frames for HERest's per-frame figure).
    """
    out = {}
    for name in model.stream_names:
        pool, st = model.streams[name], stats.streams[name]
        mu = pool.means.detach().double()
        lv = pool.log_variances.detach().double()
        lw = torch.log_softmax(pool.log_weights.detach().double(), -1)
        occ = st.occupancy
        quad = ((st.second - 2 * mu * st.first + mu * mu * occ[..., None]) * torch.exp(-lv)).sum(-1)
        ll = torch.where(occ > 0, occ * lw.clamp(min=-1e30) - 0.5 * (occ * (pool.dim * _LOG_2PI + lv.sum(-1)) + quad),
                         torch.zeros((), dtype=torch.float64))
        total = float(ll.sum())
        if pool.kind == "msd":
            sw = torch.log_softmax(pool.log_space_weights.detach().double(), -1)
            total += float((st.space * sw).sum())
        out[name] = total
    return out


def tie_transitions(stats: HMMStats, groups: Tensor) -> HMMStats:
    """HHEd ``TI`` on transitions: sum the transition and entry counts of the states of each group (in place),
    so that :func:`update` gives every state of a group the same transition probabilities.

    ``groups (N,)`` long: the group of every global state (e.g. the centre unit's state of a triphone).
    """
    groups = torch.as_tensor(groups, device=stats.transitions.device).long()
    if groups.shape != stats.entry.shape:
        raise ValueError(f"groups: expected shape {tuple(stats.entry.shape)}, got {tuple(groups.shape)}")
    G = int(groups.max()) + 1
    tr = torch.zeros(G, stats.transitions.shape[1], dtype=stats.transitions.dtype).index_add_(0, groups, stats.transitions)
    stats.transitions = tr[groups]
    en = torch.zeros(G, dtype=stats.entry.dtype).index_add_(0, groups, stats.entry)
    stats.entry = en[groups]
    return stats


def _check_update_options(update: str, **floors: float) -> None:
    bad = set(update) - set("tmvw")
    if bad:
        raise ValueError(f"update: unknown letters {sorted(bad)} (use t, m, v, w)")
    for name, val in floors.items():
        if not val >= 0:
            raise ValueError(f"{name}: must be >= 0, got {val}")


@torch.no_grad()
def update_pool(
    pool,
    stats: StreamStats,
    *,
    update: str = "mvw",
    min_occupancy: float = 1e-3,
    mixture_weight_floor: float = 1e-5,
    space_weight_floor: float = 1e-5,
) -> None:
    """The M-step of one state pool from its statistics (in place): :func:`update` for one stream.

    With ``gamma = occupancy (S, M)``, ``s1 = first``, ``s2 = second`` (``(S, M, D)``)::

        mu_jm = s1_jm / gamma_jm        var_jm = max(s2_jm / gamma_jm - 2 mu_jm m_jm + mu_jm^2, floor)
        w_jm = max(gamma_jm / sum_m gamma_jm, mixture_weight_floor), renormalised

    (``m_jm = s1 / gamma`` in float64, ``mu`` as stored: the variance about the stored mean), MSD space
    weights as the mixture weights from ``space (S, 2)``. ``update`` letters ``m``, ``v``, ``w`` choose the
    parameters; components below ``min_occupancy`` keep theirs (see :func:`update`). Also the tied states'
    Gaussians of decision-tree clustering: pooled single-Gaussian statistics, ``M = 1``.
    """
    _check_update_options(update, min_occupancy=min_occupancy, mixture_weight_floor=mixture_weight_floor,
                          space_weight_floor=space_weight_floor)
    st = stats
    occ = st.occupancy  # (S, M) float64
    active = torch.isfinite(pool.log_weights.detach()).to(occ.device)
    comp_ok = (occ >= max(min_occupancy, 1e-300)) & active
    safe = occ.clamp(min=1e-300)[..., None]
    mean = st.first / safe
    if "m" in update:
        pool.means.copy_(torch.where(comp_ok[..., None], mean, pool.means.double()).to(pool.means.dtype))
    if "v" in update:
        mu = pool.means.double()
        var = st.second / safe - 2 * mu * mean + mu * mu  # E[(o - mu)^2] about the (updated) mean
        var = torch.maximum(var, pool.variance_floor.double().clamp(min=MIN_VARIANCE))
        pool.log_variances.copy_(
            torch.where(comp_ok[..., None], var.log(), pool.log_variances.double()).to(pool.log_variances.dtype)
        )
    if "w" in update:
        tot = occ.sum(-1, keepdim=True)
        state_ok = tot >= max(min_occupancy, 1e-300)
        w = torch.where(active, occ / tot.clamp(min=1e-300), torch.zeros((), dtype=occ.dtype))
        w = torch.where(active, w.clamp(min=mixture_weight_floor), w)
        w = w / w.sum(-1, keepdim=True)
        pool.log_weights.copy_(torch.where(state_ok, w.log(), pool.log_weights.double()).to(pool.log_weights.dtype))
        if pool.kind == "msd":
            sp = st.space
            stot = sp.sum(-1, keepdim=True)
            sw = (sp / stot.clamp(min=1e-300)).clamp(min=space_weight_floor)
            sw = sw / sw.sum(-1, keepdim=True)
            ok = stot >= max(min_occupancy, 1e-300)
            pool.log_space_weights.copy_(
                torch.where(ok, sw.log(), pool.log_space_weights.double()).to(pool.log_space_weights.dtype)
            )


@torch.no_grad()
def update(
    model: MultiStreamHMM,
    stats: HMMStats,
    *,
    update: str = "tmvw",
    min_occupancy: float = 1e-3,
    mixture_weight_floor: float = 1e-5,
    transition_floor: float = 1e-5,
    space_weight_floor: float = 1e-5,
) -> None:
    """HERest M-step from accumulated statistics (in place).

    ``update``: which parameters, HERest ``-u`` letters: ``t`` transitions, ``m`` means, ``v`` variances,
    ``w`` mixture and MSD space weights. A component (or state) whose occupancy is below ``min_occupancy``
    keeps its parameters (HTK keeps the old values of a model with too little data): nothing is divided by an
    occupancy below ``min_occupancy``, so zero or tiny occupancies (units never seen in the data, states
    whose frames are all missing or unvoiced) leave the previous, finite, parameters in place. Variances are
    floored at each pool's ``variance_floor`` (HCompV ``-f``) and never below
    :data:`~torchlip.hmm.emissions.MIN_VARIANCE` (a constant column would otherwise collapse to variance 0);
    mixture weights, MSD space weights and allowed transition probabilities are floored and renormalised.
    The pools are updated by :func:`update_pool`.
    """
    _check_update_options(update, min_occupancy=min_occupancy, mixture_weight_floor=mixture_weight_floor,
                          transition_floor=transition_floor, space_weight_floor=space_weight_floor)
    for name, pool in model.streams.items():
        update_pool(pool, stats.streams[name], update=update.replace("t", ""), min_occupancy=min_occupancy,
                    mixture_weight_floor=mixture_weight_floor, space_weight_floor=space_weight_floor)
    if "t" in update:
        hs = model.hmm_set
        mask = hs.transition_mask
        cnt = stats.transitions
        tot = cnt.sum(-1, keepdim=True)
        p = torch.where(mask, (cnt / tot.clamp(min=1e-300)).clamp(min=transition_floor), torch.zeros((), dtype=cnt.dtype))
        p = p / p.sum(-1, keepdim=True)
        ok = tot >= max(min_occupancy, 1e-300)
        hs.log_transitions.copy_(torch.where(ok, p.log(), hs.log_transitions.double()).to(hs.log_transitions.dtype))
        e = stats.entry
        utot = torch.zeros(hs.num_units, dtype=e.dtype, device=e.device).index_add_(0, hs.state_unit, e)[hs.state_unit]
        pe = torch.where(hs.entry_mask, (e / utot.clamp(min=1e-300)).clamp(min=transition_floor), torch.zeros((), dtype=e.dtype))
        pe = pe / torch.zeros(hs.num_units, dtype=e.dtype, device=e.device).index_add_(0, hs.state_unit, pe)[hs.state_unit]
        ok = utot >= max(min_occupancy, 1e-300)
        hs.log_entry.copy_(torch.where(ok, pe.log(), hs.log_entry.double()).to(hs.log_entry.dtype))


def reestimate(
    model: MultiStreamHMM,
    stats: HMMStats,
    *,
    reduce: Optional[Reduce] = None,
    tie: Optional[Tensor] = None,
    **update_options,
) -> Reestimation:
    """One re-estimation from an E-step's statistics (in place): the M-step of HInit, HRest and HERest.

    ``reduce`` sums the statistics over the processes first; ``tie (N,)`` ties the transitions of state
    groups (:func:`tie_transitions`); the report (:class:`Reestimation`) is taken under the model before
    the update; then :func:`update` with ``update_options``.
    """
    if reduce is not None:
        reduce(stats.tensors())
    if tie is not None:
        tie_transitions(stats, tie)
    frames = max(float(stats.num_frames), 1.0)
    streams = {n: v / frames for n, v in stream_log_likelihoods(model, stats).items()}
    update(model, stats, **update_options)
    return Reestimation(float(stats.log_likelihood) / frames, streams, int(stats.num_frames),
                        int(stats.num_sequences), int(stats.num_rejected))


def herest(
    model: MultiStreamHMM,
    batches: Iterable[Mapping],
    iterations: int = 1,
    *,
    reduce: Optional[Reduce] = None,
    tie: Optional[Tensor] = None,
    report: Optional[Callable[[Reestimation], None]] = None,
    group=None,
    distributed: bool = False,
    **update_options,
) -> List[float]:
    """HERest embedded re-estimation: ``iterations`` of (:func:`~torchlip.hmm.stats.accumulate` over all
    batches, :func:`reestimate`).

    ``reduce`` sums the statistics over the processes before each M-step (every process then holds the same
    model); ``distributed=True`` is ``reduce=partial(all_reduce, group=group)``. ``tie (N,)``: transition
    groups (:func:`tie_transitions`, e.g. triphones sharing their centre unit's transitions). ``report`` is
    called with each iteration's :class:`Reestimation`. Returns the average log-likelihood per frame of each
    iteration's E-step (under the model *before* that iteration's update).
    """
    if iterations < 0:
        raise ValueError(f"iterations: must be >= 0, got {iterations}")
    reduce = _reduce_hook(reduce, distributed, group)
    history = []
    for _ in range(iterations):
        stats = None
        for batch in batches:
            stats = _summed(stats, accumulate(model, *_batch_args(batch)))
        r = reestimate(model, _or_zero(model, stats, reduce, "batches"), reduce=reduce, tie=tie, **update_options)
        if report is not None:
            report(r)
        history.append(r.log_likelihood)
    return history


def _observed_frames(batch: Mapping, stream: str):
    """``(x (N, D) float64, N_inside)``: the frames of ``stream`` inside the lengths that are not all-NaN."""
    if not isinstance(batch, Mapping) or "features" not in batch:
        raise ValueError("batches: each batch must be a mapping with 'features'")
    feats, lengths = batch["features"], batch.get("lengths")
    if stream not in feats:
        raise ValueError(f"batches: stream {stream!r} missing from 'features'")
    from torchlip.functional.hmm import check_lengths

    x = feats[stream].double()
    B, T, D = x.shape
    L = check_lengths(lengths, B, T, device=x.device)
    inside = torch.arange(T, device=x.device)[None, :] < L[:, None]
    xs = x[inside & ~torch.isnan(x).all(-1)]
    if not torch.isfinite(xs).all():
        raise ValueError(f"features[{stream!r}]: contains NaN or inf")
    return xs, int(inside.sum())


@torch.no_grad()
def _moments(batches: Iterable[Mapping], stream: str, dim: Optional[int], reduce: Optional[Reduce]):
    """Float64 ``(n, sum x, sum x^2, frames)`` over the observed frames of ``stream`` (summed batch by batch)."""
    n = total = torch.zeros((), dtype=torch.float64)
    s1 = s2 = None if dim is None else torch.zeros(dim, dtype=torch.float64)
    for batch in batches:
        xs, inside = _observed_frames(batch, stream)
        n = n + xs.shape[0]
        total = total + inside
        s1 = xs.sum(0) if s1 is None else s1 + xs.sum(0)
        s2 = (xs * xs).sum(0) if s2 is None else s2 + (xs * xs).sum(0)
    if s1 is None:
        raise ValueError(f"batches: no frames for stream {stream!r}")
    if reduce is not None:
        reduce([n, s1, s2, total])
    if float(n) == 0:
        raise ValueError(f"batches: no frames for stream {stream!r}")
    return n, s1, s2, total


@torch.no_grad()
def global_statistics(batches: Iterable[Mapping], stream: str, *, reduce: Optional[Reduce] = None):
    """HCompV: global mean and variance ``(D,)`` of one stream over all (voiced, observed) frames of all batches.

    ``mean = sum x / n``, ``var = max(sum x^2 / n - mean^2, 0)``, accumulated in float64 batch by batch;
    ``reduce`` sums the accumulators over the processes.
    """
    n, s1, s2, _ = _moments(batches, stream, None, reduce)
    mean = s1 / n
    return mean, (s2 / n - mean * mean).clamp(min=0)


@torch.no_grad()
def flat_start(model: MultiStreamHMM, batches: Iterable[Mapping], *, floor_fraction: float = 0.01,
               reduce: Optional[Reduce] = None) -> None:
    """HCompV flat start: every state of every stream gets the global mean and variance; sets variance floors.

    The variance floor is ``floor_fraction`` of the global variance (HCompV ``-f``), the variance itself at
    least 1e-10; MSD streams start with the voiced fraction of the frames (clamped to ``[1e-3, 1 - 1e-3]``)
    as their space weight. Batches need only ``features`` (and ``lengths``); ``reduce`` as in
    :func:`herest` (a process without batches contributes zeros).
    """
    batches = list(batches)
    for name, pool in model.streams.items():
        n, s1, s2, total = _moments(batches, name, pool.dim if reduce is not None else None, reduce)
        mean = s1 / n
        var = (s2 / n - mean * mean).clamp(min=1e-10)
        kw = {}
        if pool.kind == "msd":
            kw["voiced_fraction"] = min(max(float(n / total), 1e-3), 1 - 1e-3)
        pool.flat_start(mean, var, floor_fraction=floor_fraction, **kw)


@torch.no_grad()
def clone_statistics(model: MultiStreamHMM, batches: Iterable[Mapping], num_clones: int, *,
                     reduce: Optional[Reduce] = None) -> Dict[str, ClusterStats]:
    """HHEd ``CL`` and one HERest E-step: single-Gaussian statistics of every state of cloned (e.g. triphone)
    models, for decision-tree clustering.

    The clones of a unit start as copies of it, so their posteriors are those of ``model`` itself: one
    forward-backward pass over each batch's ``units (B, L)`` gives, through ``clones (B, L)`` (the clone,
    ``0..C-1``, of every label; ``C = num_clones``), the statistics of state ``e`` of clone ``c`` in row
    ``c E + e`` (every unit has ``E`` states), with ``gamma (B, T, S)`` the composite-state posteriors::

        occupancy[c E + e] = sum_t gamma_ce(t) [o_t observed]    first = sum_t gamma_ce(t) o_t
        second = sum_t gamma_ce(t) o_t^2                          space = sum_t gamma_ce(t) ([voiced], [unvoiced])

    summed over the mixture components and accumulated in float64 (``first``/``second`` over the observed,
    for MSD streams the voiced, frames; ``space`` for MSD streams only). Sequences without a path add
    nothing. Returns ``stream -> ClusterStats`` with ``C E`` rows, for every stream of ``model``.
    """
    hs = model.hmm_set
    E = int(hs.unit_num_states[0])
    if bool((hs.unit_num_states != E).any()):
        raise ValueError("model: cloning needs every unit to have the same number of states")
    rows = int(num_clones) * E
    acc = {}
    for name in model.stream_names:
        pool = model.streams[name]
        acc[name] = [torch.zeros(rows, dtype=torch.float64), torch.zeros(rows, pool.dim, dtype=torch.float64),
                     torch.zeros(rows, pool.dim, dtype=torch.float64)]
        if pool.kind == "msd":
            acc[name].append(torch.zeros(rows, 2, dtype=torch.float64))
    from torchlip.functional.hmm import check_lengths

    for batch in batches:
        feats, units, lengths, unit_lengths = _batch_args(batch)
        if "clones" not in batch:
            raise ValueError("batches: each batch needs 'clones (B, L)'")
        clones = torch.as_tensor(batch["clones"]).long()
        fb = model.forward_backward(feats, units, lengths, unit_lengths)
        gamma = fb.state_posteriors.double()  # (B, T, S)
        B, T, S = gamma.shape
        gamma = gamma * torch.isfinite(fb.log_likelihood)[:, None, None]
        if clones.shape != torch.as_tensor(units).shape:
            raise ValueError(f"clones: expected the shape of units {tuple(torch.as_tensor(units).shape)}, "
                             f"got {tuple(clones.shape)}")
        if bool((clones < 0).any()) or bool((clones >= num_clones).any()):
            raise ValueError(f"clones: ids must be in [0, {num_clones})")
        L = clones.shape[1]
        ul = torch.full((B,), L) if unit_lengths is None else torch.as_tensor(unit_lengths).long()
        # composite position -> (label, state position) -> cloned state row (padding: row 0, weight 0)
        ids = (clones[:, :, None] * E + torch.arange(E)[None, None, :]).reshape(B, L * E)[:, :S]
        ids = torch.where(torch.arange(S)[None, :] < (ul * E)[:, None], ids, torch.zeros((), dtype=torch.long))
        ids = ids.reshape(-1)
        inside = torch.arange(T)[None, :] < check_lengths(lengths, B, T)[:, None]
        for name in model.stream_names:
            x = feats[name].double()
            obs = ~torch.isnan(x).all(-1)  # voiced (MSD) / observed (Gaussian) frames
            g = gamma * (obs & inside)[..., None]
            x0 = torch.where(obs[..., None], x, torch.zeros((), dtype=torch.float64))
            a = acc[name]
            a[0].index_add_(0, ids, g.sum(1).reshape(-1))
            a[1].index_add_(0, ids, torch.einsum("bts,btd->bsd", g, x0).reshape(B * S, -1))
            a[2].index_add_(0, ids, torch.einsum("bts,btd->bsd", g, x0 * x0).reshape(B * S, -1))
            if len(a) == 4:
                gi = gamma * inside[..., None]
                a[3][:, 0].index_add_(0, ids, (gi * obs[..., None]).sum(1).reshape(-1))
                a[3][:, 1].index_add_(0, ids, (gi * (~obs)[..., None]).sum(1).reshape(-1))
    if reduce is not None:
        reduce([t for a in acc.values() for t in a])
    return {name: ClusterStats(*a) for name, a in acc.items()}


@torch.no_grad()
def split_mixtures(pool, num_mixtures: int, *, perturbation: float = 0.2, defunct_weight: float = 1e-5) -> None:
    """HHEd ``MU num_mixtures``: repeatedly split the heaviest component of every state.

    The split component's weight is halved between two copies whose means are ``mu +- perturbation * sigma``;
    variances are copied. States already at ``num_mixtures`` live components are left alone.

    As in HHEd, a *defunct* component, one whose weight is below ``defunct_weight`` (HTK's ``MINMIX``,
    ``1e-5``: the weight floor of :func:`update`, which a component without occupancy ends up at), is
    replaced first: it is deleted (weight 0, the others renormalised) and its slot receives a copy of the
    heaviest component, so splitting revives dead components instead of carrying them through every later
    mixing-up step. The heaviest component is never defunct, and it is the one split, so the copies have
    finite parameters and weights; a state that saw no data at all keeps the weights it had and is split
    as before. ``defunct_weight = 0`` switches the replacement off. A state without any component of finite
    weight is an error (splitting could not give it one).
    """
    S, M, D = pool.means.shape
    if num_mixtures < 1:
        raise ValueError(f"num_mixtures: must be >= 1, got {num_mixtures}")
    if not 0 <= defunct_weight < 1:
        raise ValueError(f"defunct_weight: must lie in [0, 1), got {defunct_weight}")
    if num_mixtures > M:
        pool.resize_mixtures(num_mixtures)
    lw = pool.log_weights
    active = torch.isfinite(lw)
    if not bool(active.any(-1).all()):
        bad = int((~active.any(-1)).nonzero()[0, 0])
        raise ValueError(f"log_weights: state {bad} has no component with a finite weight")
    if defunct_weight > 0:
        live = torch.log_softmax(torch.where(active, lw, lw.new_full((), float("-inf"))), -1)
        defunct = active & (live < math.log(defunct_weight))
        # keep at least the heaviest component of every state
        heaviest = torch.where(active, lw, lw.new_full((), float("-inf"))).argmax(-1, keepdim=True)
        defunct.scatter_(-1, heaviest, False)
        # only in states that still need live components (HHEd leaves them where the target is reached)
        n_live = (active & ~defunct).sum(-1)
        todo = defunct & ((n_live < num_mixtures)[:, None])
        if bool(todo.any()):
            rows = todo.any(-1)
            new = torch.where(todo, lw.new_full((), float("-inf")), lw)
            lw[rows] = torch.log_softmax(new[rows], -1)
    rows = torch.arange(S, device=pool.means.device)
    while True:
        active = torch.isfinite(pool.log_weights)
        n_active = active.sum(-1)
        todo = n_active < num_mixtures
        if not bool(todo.any()):
            break
        heavy = torch.where(active, pool.log_weights, pool.log_weights.new_full((), float("-inf"))).argmax(-1)
        free = (~active).to(torch.int8).argmax(-1)  # first unused slot
        r, h, f = rows[todo], heavy[todo], free[todo]
        sigma = torch.exp(0.5 * pool.log_variances[r, h])
        mu = pool.means[r, h].clone()
        lw = pool.log_weights[r, h] - math.log(2.0)
        pool.means[r, h] = mu + perturbation * sigma
        pool.means[r, f] = mu - perturbation * sigma
        pool.log_variances[r, f] = pool.log_variances[r, h]
        pool.log_weights[r, h] = lw
        pool.log_weights[r, f] = lw


def uniform_segmentation(num_states: Tensor, lengths: Tensor, frames: int) -> Tensor:
    """HInit's first pass: frame ``t`` of a sequence of ``L`` frames over ``S`` states goes to ``floor(t S / L)``.

    ``num_states (B,)``, ``lengths (B,)`` -> positions ``(B, frames)`` (``-1`` on padding). Needs ``L >= S``.
    """
    num_states = torch.as_tensor(num_states).long()
    lengths = torch.as_tensor(lengths).long()
    if bool((lengths < num_states).any()):
        raise ValueError("lengths: a segment is shorter than its number of states (cannot segment uniformly)")
    t = torch.arange(frames, device=lengths.device)[None, :]
    pos = (t * num_states[:, None]) // lengths[:, None]
    return torch.where(t < lengths[:, None], pos, torch.full_like(pos, -1))


def hinit(
    model: MultiStreamHMM,
    segments: Sequence[Mapping],
    iterations: int = 5,
    *,
    uniform: bool = True,
    reduce: Optional[Reduce] = None,
    report: Optional[Callable[[Reestimation], None]] = None,
    **update_options,
) -> List[float]:
    """HInit on labelled segments (each batch: one unit sequence per segment, usually ``units (B, 1)``).

    Uniform segmentation, M-step, then ``iterations`` rounds of segmental k-means: Viterbi re-alignment
    with the current model and re-estimation from the hard alignment (states are hard, mixture components
    soft). Start from one component per state and grow with :func:`split_mixtures` (HHEd ``MU``).
    ``uniform=False`` leaves out the uniform segmentation and continues from the current model (HInit one
    round at a time: ``hinit(m, s, 0)``, then ``hinit(m, s, 1, uniform=False)`` per round). ``reduce`` and
    ``report`` as in :func:`herest` (``report`` sees the uniform pass too). Returns the best-path
    log-likelihood per frame of each round's alignment.
    """
    from torchlip.functional.hmm import viterbi

    if iterations < 0:
        raise ValueError(f"iterations: must be >= 0, got {iterations}")
    segments = list(segments)

    def reestimated(stats):
        r = reestimate(model, _or_zero(model, stats, reduce, "segments"), reduce=reduce, **update_options)
        if report is not None:
            report(r)
        return r

    if uniform:
        stats = None
        for batch in segments:
            feats, units, lengths, ul = _batch_args(batch)
            comp = model.hmm_set.composite(units, ul)
            T = next(iter(feats.values())).shape[1]
            dev = comp.states.device
            L = torch.full((comp.states.shape[0],), T, device=dev) if lengths is None else torch.as_tensor(lengths, device=dev)
            paths = uniform_segmentation(comp.num_states, L, T)
            stats = _summed(stats, accumulate_alignment(model, feats, units, paths, lengths, ul))
        reestimated(stats)
    history = []
    for _ in range(iterations):
        stats = None
        for batch in segments:
            feats, units, lengths, ul = _batch_args(batch)
            with torch.no_grad():
                em, comp, L = model._emissions(feats, lengths, units, ul)
                v = viterbi(em, comp.log_transitions, comp.log_initial, L, log_final=comp.log_final, banded=True)
            stats = _summed(stats, accumulate_alignment(model, feats, units, v.paths, lengths, ul))
        history.append(reestimated(stats).log_likelihood)
    return history


def hrest(model: MultiStreamHMM, segments: Sequence[Mapping], iterations: int = 5, **update_options) -> List[float]:
    """HRest: Baum-Welch re-estimation on isolated labelled segments (one unit per segment, ``units (B, 1)``).

    The same E-step and M-step as :func:`herest`, run on segments instead of whole sentences; usually
    after :func:`hinit`. Returns the average log-likelihood per frame of each iteration.
    """
    for i, batch in enumerate(segments):
        _, units, _, ul = _batch_args(batch)
        if torch.as_tensor(units).dim() != 2:
            raise ValueError(f"segments[{i}]: units must have shape (B, L)")
    return herest(model, segments, iterations, **update_options)
