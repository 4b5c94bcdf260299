"""Refinement of the lip stream through the MLPG layer: minimum generation error or trajectory-HMM training.

ML training fits the tied lip-stream Gaussians frame by frame and ignores the Δ/Δ² constraint that MLPG
imposes at synthesis. With the state alignment ``q`` of every training utterance fixed (forced alignment of
its context-dependent models to its speech, speech streams only — as at synthesis time), the lip pool's
means ``mu_j`` and log-variances are moved by gradient descent through :func:`~torchlip.functional.mlpg`:

* ``method = "mge"`` (Wu & Wang 2006): minimise the generation error
  ``E = sum_u sum_t ||c*_u(t) - c_u(t)||^2 / N`` with ``c*_u = mlpg(mu_q, P_q)`` over the recorded frames;
* ``method = "trajectory"`` (Zen, Tokuda & Kitamura 2007): maximise the trajectory-HMM likelihood
  ``sum_u log N(c_u; c̄_u, R_u^{-1}) / N`` (:func:`~torchlip.functional.trajectory_log_likelihood`), whose
  covariance couples the frames through ``R = W^T P W``.

One step per ``[refine] iterations``: the full-batch gradient (summed over processes under torchrun), then
an Adam update of the parameters in units of the global standard deviation (means) and of log-variance,
so ``learning_rate`` reads the same for every corpus. The Adam moments are part of the checkpoint.
"""

from __future__ import annotations

import math
from typing import List

import torch

from torchlip.system.data import SPEECH_STREAMS, contexts

__all__ = ["refine_steps", "align_for_refinement"]


def align_for_refinement(trainer) -> None:
    """Lip-pool ids ``(T,)`` per local training utterance from the tied models (speech streams only)."""
    system = trainer.system
    distinct, cd_ids = trainer._cd_contexts()
    model = system.cd_model(distinct)
    model.set_stream_weights(**{s: (1.0 if s in SPEECH_STREAMS else 0.0) for s in model.stream_names})
    lips_of = model.state_to_pool("lips")
    out = {}
    batches = trainer._batches(trainer.items, cd_ids)
    for b in trainer._bar(batches, "refine_align"):
        feats = {s: b["features"][s] for s in SPEECH_STREAMS}
        v = model.align(feats, b["units"], b["lengths"], b["unit_lengths"])
        for bi, i in enumerate(b["index"]):
            L = int(b["lengths"][bi])
            ids = v.paths[bi, :L]
            if bool((ids < 0).any()):
                continue  # no path: this utterance does not take part
            out[i] = lips_of[ids]
    trainer.refine_alignment = out
    trainer.log(f"  refine_align   {len(out)} utterances aligned (speech streams only)")


def _objective(trainer, means, log_var, method: str):
    """Summed objective (to minimise) and the number of recorded frames, over the local utterances."""
    from torchlip.functional import mlpg, trajectory_log_likelihood

    D = len(trainer.motion)
    windows = trainer.feature_config.windows
    total = means.new_zeros(())
    frames = 0
    items = sorted(trainer.refine_alignment)
    for k in range(0, len(items), 16):
        chunk = items[k : k + 16]
        T = max(trainer.items[i].n_frames for i in chunk)
        B = len(chunk)
        pid = torch.zeros(B, T, dtype=torch.long)
        target = torch.zeros(B, T, D, dtype=torch.float64)
        valid = torch.zeros(B, T, dtype=torch.bool)
        lengths = torch.tensor([trainer.items[i].n_frames for i in chunk])
        for b, i in enumerate(chunk):
            ids = trainer.refine_alignment[i]
            pid[b, : len(ids)] = ids
            x = trainer.items[i].features["lips"][:, :D].double()
            ok = ~torch.isnan(x).all(-1)
            target[b, : len(x)] = torch.nan_to_num(x)
            valid[b, : len(x)] = ok
        mu = means[pid]  # (B, T, 3D)
        prec = torch.exp(-log_var[pid])
        n = int(valid.sum())
        frames += n
        if method == "mge":
            c = mlpg(mu, prec, windows, lengths=lengths)
            err = ((c - target) ** 2).sum(-1)
            total = total + torch.where(valid, err, err.new_zeros(())).sum()
        else:
            ll = trajectory_log_likelihood(target, mu, prec, windows, lengths=lengths, mask=valid)
            total = total - ll.sum()
    return total, frames


def _refine_iteration(trainer, i: int) -> None:
    import torch.distributed as dist_mod

    from torchlip.system.recipe import _all_reduce

    cfg = trainer.cfg.refine
    if not hasattr(trainer, "refine_alignment"):  # resumed after the alignment step: the same alignment again
        align_for_refinement(trainer)
    pool = trainer.system.pools["lips"]
    if pool.num_mixtures != 1:
        raise ValueError("[refine] needs a single-Gaussian lip stream ([model] mixtures.lips = 1)")
    scale = (pool.variance_floor.double() / trainer.cfg.training.variance_floor).sqrt()  # global std (3D,)
    state = trainer.__dict__.setdefault("refine_state", {})
    z = (pool.means.detach()[:, 0].double() / scale).requires_grad_(True)
    lv = pool.log_variances.detach()[:, 0].double().requires_grad_(True)
    with torch.enable_grad():
        loss, frames = _objective(trainer, z * scale, lv, cfg.method)
        if loss.requires_grad:
            gz, glv = torch.autograd.grad(loss, (z, lv))
        else:  # no utterance in this process: zero gradient into the all-reduce
            gz, glv = torch.zeros_like(z), torch.zeros_like(lv)
    stats = torch.cat([gz.reshape(-1), glv.reshape(-1), torch.tensor([float(loss.detach()), float(frames)], dtype=torch.float64)])
    _all_reduce([stats])
    n = z.numel()
    frames = float(stats[-1])
    if frames == 0:
        from torchlip.system.recipe import TrainingError

        raise TrainingError("[refine] no recorded lip frames in the aligned training utterances")
    gz, glv = stats[:n].reshape(z.shape) / frames, stats[n : 2 * n].reshape(lv.shape) / frames
    value = float(stats[-2]) / frames
    if not cfg.variances:
        glv = torch.zeros_like(glv)
    # Adam (Kingma & Ba 2015), moments kept in the checkpoint
    b1, b2, eps, lr = 0.9, 0.999, 1e-8, cfg.learning_rate
    step = int(state.get("step", torch.zeros(())).item()) + 1
    new = {"step": torch.tensor(float(step))}
    with torch.no_grad():
        for name, p, g in (("z", z, gz), ("lv", lv, glv)):
            m = b1 * state.get(f"m_{name}", torch.zeros_like(g)) + (1 - b1) * g
            v = b2 * state.get(f"v_{name}", torch.zeros_like(g)) + (1 - b2) * g * g
            new[f"m_{name}"], new[f"v_{name}"] = m, v
            upd = lr * (m / (1 - b1 ** step)) / ((v / (1 - b2 ** step)).sqrt() + eps)
            p -= upd
        floor = pool.variance_floor.double().log()
        pool.means[:, 0] = (z * scale).to(pool.means.dtype)
        pool.log_variances[:, 0] = torch.maximum(lv, floor).to(pool.log_variances.dtype)
    trainer.refine_state = new
    label = "generation error/frame (mm^2)" if cfg.method == "mge" else "-log p(c)/frame"
    trainer.history.append({"step": f"refine:{i}", "objective": value, "method": cfg.method})
    trainer.log(f"  refine:{i:<7} {cfg.method}: {label} {value:.4f} (before this step)")


def refine_steps(trainer) -> List[tuple]:
    cfg = trainer.cfg.refine
    steps = [("refine_align", lambda: align_for_refinement(trainer))]
    steps += [(f"refine:{i}", (lambda i=i: _refine_iteration(trainer, i))) for i in range(cfg.iterations)]
    return steps
