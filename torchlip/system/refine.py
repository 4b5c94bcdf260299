"""Refinement of the lip stream through the MLPG layer: minimum generation error or trajectory-HMM training.

ML training fits the tied lip-stream Gaussians frame by frame and ignores the Δ/Δ² constraint that MLPG
imposes at synthesis. With the state alignment ``q`` of every training utterance fixed (forced alignment of
its context-dependent models to its speech, speech streams only — as at synthesis time:
:func:`lip_alignment`), the lip pool's means ``mu_j`` and log-variances are moved by gradient descent
through :func:`~torchlip.functional.mlpg` (:func:`refine`):

* ``method = "mge"`` (Wu & Wang 2006): minimise the generation error
  ``E = sum_u sum_t ||c*_u(t) - c_u(t)||^2 / N`` with ``c*_u = mlpg(mu_q, P_q)`` over the recorded frames;
* ``method = "trajectory"`` (Zen, Tokuda & Kitamura 2007): maximise the trajectory-HMM likelihood
  ``sum_u log N(c_u; c̄_u, R_u^{-1}) / N`` (:func:`~torchlip.functional.trajectory_log_likelihood`), whose
  covariance couples the frames through ``R = W^T P W``.

One step per ``[refine] iterations``: the full-batch gradient (summed over processes by the ``reduce`` hook
under torchrun), then a :class:`torch.optim.Adam` step on the parameters in units of the global standard
deviation (means) and of log-variance, so ``learning_rate`` reads the same for every corpus. The
optimiser's state is returned as flat tensors, for the checkpoint, and taken back by the next call.
"""

from __future__ import annotations

from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import torch
from torch import Tensor

from torchlip.distributed import Reduce
from torchlip.features.streams import SPEECH_STREAMS

__all__ = ["lip_alignment", "refinement_objective", "refine"]

_CHUNK = 16  # utterances per MLPG batch


@torch.no_grad()
def lip_alignment(model, batches: Sequence[Mapping], stream: str = "lips") -> Dict[int, Tensor]:
    """Forced alignment with the speech streams only (as at synthesis time): ``index -> (T,)`` pool ids of
    ``stream`` for every utterance of the batches (``index`` as :func:`~torchlip.system.data.make_batches`
    gives it) that has a path. Switches ``model``'s other streams off."""
    model.set_stream_weights(**{s: (1.0 if s in SPEECH_STREAMS else 0.0) for s in model.stream_names})
    pool_of = model.state_to_pool(stream)
    out = {}
    for b in batches:
        feats = {s: b["features"][s] for s in SPEECH_STREAMS}
        v = model.align(feats, b["units"], b["lengths"], b["unit_lengths"])
        for bi, i in enumerate(b["index"]):
            ids = v.paths[bi, : int(b["lengths"][bi])]
            if not bool((ids < 0).any()):  # no path: this utterance does not take part
                out[i] = pool_of[ids]
    return out


def refinement_objective(means: Tensor, log_variances: Tensor, alignment: Sequence[Tensor],
                         targets: Sequence[Tensor], windows, method: str) -> Tuple[Tensor, int]:
    """Summed objective to minimise and the number of recorded frames.

    ``means, log_variances (J, 3 D)``: the lip pool's single Gaussians; ``alignment[u] (T_u,)``: pool ids;
    ``targets[u] (T_u, D)``: the recorded static features (all-NaN rows where missing). ``"mge"``:
    ``sum_u sum_t ||mlpg(mu_q, P_q)(t) - c_u(t)||^2``; ``"trajectory"``: ``-sum_u log N(c_u; c̄_u, R_u^{-1})``
    (over the recorded frames).
    """
    from torchlip.functional import mlpg, trajectory_log_likelihood

    if method not in ("mge", "trajectory"):
        raise ValueError(f"method: expected 'mge' or 'trajectory', got {method!r}")
    total = means.new_zeros(())
    frames = 0
    for k in range(0, len(alignment), _CHUNK):
        ids, xs = alignment[k : k + _CHUNK], targets[k : k + _CHUNK]
        B, T, D = len(ids), max(len(q) for q in ids), xs[0].shape[1]
        pid = torch.zeros(B, T, dtype=torch.long)
        target = torch.zeros(B, T, D, dtype=torch.float64)
        valid = torch.zeros(B, T, dtype=torch.bool)
        lengths = torch.tensor([len(q) for q in ids])
        for b, (q, x) in enumerate(zip(ids, xs)):
            x = x.double()
            pid[b, : len(q)] = q
            target[b, : len(x)] = torch.nan_to_num(x)
            valid[b, : len(x)] = ~torch.isnan(x).all(-1)
        mu = means[pid]  # (B, T, 3D)
        prec = torch.exp(-log_variances[pid])
        frames += int(valid.sum())
        if method == "mge":
            c = mlpg(mu, prec, windows, lengths=lengths)
            err = ((c - target) ** 2).sum(-1)
            total = total + torch.where(valid, err, err.new_zeros(())).sum()
        else:
            ll = trajectory_log_likelihood(target, mu, prec, windows, lengths=lengths, mask=valid)
            total = total - ll.sum()
    return total, frames


def refine(pool, alignment: Sequence[Tensor], targets: Sequence[Tensor], windows, config, *,
           reduce: Optional[Reduce] = None, scale: Optional[Tensor] = None,
           state: Optional[Mapping[str, Tensor]] = None, iterations: int = 1) -> Tuple[List[float], Dict[str, Tensor]]:
    """``iterations`` Adam steps of ``config.method`` (a ``[refine]`` section: ``method``, ``learning_rate``,
    ``variances``) on the single-Gaussian ``pool`` (in place).

    ``alignment``, ``targets``: this process's utterances (:func:`refinement_objective`); ``reduce`` sums the
    gradient, the objective and the frame count over the processes; ``scale (3 D,)``: the units in which the
    means are optimised (the global standard deviation; default 1). The log-variances stay at or above the
    pool's variance floor; with ``config.variances`` false only the means move.

    Each step starts from the pool's parameters and the optimiser ``state`` (``None``: a fresh Adam), so
    steps one at a time with the returned state in between equal one call with ``iterations``. Returns the
    objective per recorded frame before each step and the new optimiser state (flat tensors).
    """
    if pool.num_mixtures != 1:
        raise ValueError("[refine] needs a single-Gaussian lip stream ([model] mixtures.lips = 1)")
    scale = torch.ones(pool.dim, dtype=torch.float64) if scale is None else scale.double()
    values = []
    for _ in range(iterations):
        z = (pool.means.detach()[:, 0].double() / scale).requires_grad_(True)
        lv = pool.log_variances.detach()[:, 0].double().requires_grad_(True)
        opt = torch.optim.Adam([z, lv], lr=config.learning_rate)
        if state:
            _load_state(opt, state)
        with torch.enable_grad():
            loss, frames = refinement_objective(z * scale, lv, alignment, targets, windows, config.method)
            if loss.requires_grad:
                gz, glv = torch.autograd.grad(loss, (z, lv))
            else:  # no utterance in this process: zero gradient into the reduction
                gz, glv = torch.zeros_like(z), torch.zeros_like(lv)
        n = z.numel()
        total = torch.cat([gz.reshape(-1), glv.reshape(-1),
                           torch.tensor([float(loss.detach()), float(frames)], dtype=torch.float64)])
        if reduce is not None:
            reduce([total])
        frames = float(total[-1])
        if frames == 0:
            raise ValueError("[refine] no recorded lip frames in the aligned training utterances")
        z.grad = total[:n].reshape(z.shape) / frames
        lv.grad = total[n : 2 * n].reshape(lv.shape) / frames if config.variances else torch.zeros_like(lv)
        values.append(float(total[-2]) / frames)
        opt.step()
        with torch.no_grad():
            pool.means[:, 0] = (z * scale).to(pool.means.dtype)
            pool.log_variances[:, 0] = torch.maximum(lv, pool.variance_floor.double().log()).to(pool.log_variances.dtype)
        state = _flat_state(opt)
    return values, dict(state or {})


def _flat_state(opt: torch.optim.Optimizer) -> Dict[str, Tensor]:
    """The optimiser's per-parameter state as ``"{param}.{name}" -> tensor`` (safetensors-ready)."""
    return {f"{i}.{k}": torch.as_tensor(v).detach().clone() for i, st in opt.state_dict()["state"].items()
            for k, v in st.items()}


def _load_state(opt: torch.optim.Optimizer, flat: Mapping[str, Tensor]) -> None:
    state: Dict[int, dict] = {}
    for key, v in flat.items():
        i, _, name = key.partition(".")
        state.setdefault(int(i), {})[name] = v.clone()
    opt.load_state_dict({"state": state, "param_groups": opt.state_dict()["param_groups"]})
