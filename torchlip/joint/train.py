"""Training of the joint-density model: :func:`train_joint` (``[model] kind = "joint"``).

Recipe (all settings in ``[joint]``, :class:`~torchlip.joint.config.JointConfig`):

1. open ``[corpus]``, split it with ``test_glob`` (the test split is only scored at the end), compute/cache the
   features (:class:`~torchlip.corpus.FeatureCache`) and screen them as the other kinds do;
2. speech statics per frame (:func:`~torchlip.joint.model.speech_statics`), standardised over all training
   frames, ``±context`` frames stacked, PCA to ``pca`` whitened components (``torch.linalg.svd``): ``z``;
   the lips ``y`` = the ``[features] motion`` columns, static + Δ + Δ², standardised over the usable frames —
   frames whose lip features are valid (no sensor dropout, every window's frames valid);
3. a ``components``-component full-covariance GMM on ``[z; y]`` of the usable frames by EM
   (:func:`~torchlip.joint.functional.fit_gmm`: k-means++ seeded with ``seed``, covariance floor);
4. ``transitions = "ergodic"``: the components become the states of an ergodic HMM (initial and transition
   probabilities start at the mixture weights, which is the GMM exactly); ``hmm_iterations`` Baum-Welch
   iterations re-estimate the transitions (and, with ``hmm_emissions``, the Gaussians) with the joint
   emission densities, and the speech-only marginal density on frames without valid lips;
5. ``refine_epochs > 0``: minimum generation error refinement of the speech → lips conditionals through MLPG
   (:func:`~torchlip.joint.refine.refine_conditional`), written back into the mixture's lip block;
6. the global-variance statistics of the training utterances' static lips (:func:`torchlip.functional.gv_statistics`);
7. score the test split (``evaluate.py``'s summary), write the model directory ``OUT`` (``model.json`` +
   ``model.safetensors``) atomically.

Training is deterministic (float64, seeded); there are no intermediate checkpoints (a run takes about a
minute), so ``resume`` trains again from the start and ends with the same model.

Under ``torchrun`` (:mod:`torchlip.distributed`) every process holds a contiguous block of the training
utterances (balanced by frames): the standardisation moments, the PCA scatter, the k-means++ draws, the Lloyd
sums and the EM and Baum-Welch statistics are summed over the processes with the ``reduce`` hook, so every
process ends with the model of one process, to rounding (the k-means++ seeds are the same rows); process 0
scores the test split and writes the model.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import torch

from torchlip import distributed as TD
from torchlip.corpus.frames import frame_items
from torchlip.features.lips import lip_calibration
from torchlip.joint import functional as JF
from torchlip.joint.model import JointDensityModel, speech_statics
from torchlip.joint.refine import joint_from_conditional, refine_conditional
from torchlip.joint.synthesizer import JointLipSynthesizer
from torchlip.runtime import torch_threads
from torchlip.windows import window_mask

__all__ = ["train_joint", "joint_items"]

_F64 = torch.float64


def joint_items(feats, motion, windows, n_ceps: int, normalize: str = "none", position: int = 0) -> list:
    """Per utterance, :func:`torchlip.corpus.frame_items` (``id``, the front end's ``speech``, ``lf0``, ``voiced``:
    what synthesis reads; ``y``, ``valid``) with ``y`` in float64, plus ``x (T, n_ceps + 3)`` the speech statics
    and ``usable (T,)`` the valid frames whose every window reads only valid frames (the mixture's training
    frames)."""
    out = []
    for f, it in zip(feats, frame_items(feats, motion, _F64)):
        usable = window_mask(it["valid"], windows, dim=0).all(-1) & it["valid"]
        out.append({**it, "usable": usable,
                    "x": speech_statics(f.speech, f.lf0, f.lf0_voiced, n_ceps, normalize, position)})
    return out


def _moments(x: torch.Tensor, reduce=None) -> tuple[torch.Tensor, torch.Tensor]:
    if reduce is not None:
        mean, std, _ = JF.sharded_moments(x, reduce)
        return mean, std.clamp_min(1e-5)
    return x.mean(0), x.std(0, unbiased=False).clamp_min(1e-5)


def _total(n: float, reduce) -> float:
    """``n`` summed over the processes."""
    if reduce is None:
        return n
    t = torch.tensor([float(n)], dtype=_F64)
    reduce([t])
    return float(t)


def _emissions(items, zs, ys, gmm: JF.GMM, P: int):
    """Padded ``(B, T, M)`` log emissions of the ergodic HMM: the joint density on usable frames, the speech
    marginal elsewhere; and the lengths."""
    U = JF.precision_cholesky(gmm.covariances)
    Uz = JF.precision_cholesky(gmm.covariances[:, :P, :P])
    T = max(z.shape[0] for z in zs)
    M = gmm.means.shape[0]
    le = torch.zeros(len(items), T, M, dtype=_F64)
    for b, (it, z, y) in enumerate(zip(items, zs, ys)):
        e = JF.gaussian_log_densities(z, gmm.means[:, :P], Uz)
        u = it["usable"]
        if bool(u.any()):
            e[u] = JF.gaussian_log_densities(torch.cat([z[u], y[u]], 1), gmm.means, U)
        le[b, : z.shape[0]] = e
    return le, torch.tensor([z.shape[0] for z in zs])


def _normalise(p: torch.Tensor, floor: float) -> torch.Tensor:
    p = p / p.sum(-1, keepdim=True).clamp_min(1e-300)
    p = p.clamp_min(floor)
    return torch.log(p / p.sum(-1, keepdim=True))


def train_joint(cfg, out_dir, *, resume: bool = False, log: Callable[[str], None] = print, progress: bool = True,
                splits=None) -> Path:
    """Train the joint-density model of ``cfg`` (a :class:`torchlip.config.Config`) into the model directory
    ``out_dir`` (see the module docstring); returns ``out_dir``. ``splits``: the corpus already screened
    (:func:`torchlip.corpus.screened_splits`); ``progress`` is unused (the steps are logged as lines)."""
    from torchlip.corpus.screen import screened_splits
    from torchlip.evaluation.heldout import evaluate_split, split_summary
    from torchlip.evaluation.report import to_json
    from torchlip.functional import gv_statistics
    from torchlip.io import atomic_dir
    from torchlip.modeldir import model_meta

    out_dir = Path(out_dir)
    if not TD.is_main():  # process 0 logs for all
        log = lambda msg: None  # noqa: E731
    jc = cfg.kind_section("joint")
    jc.validate()
    if resume:
        log("resume: the joint model keeps no checkpoints (training is deterministic); training from the start")
    motion = list(cfg.features.motion)
    splits = splits if splits is not None else screened_splits(cfg, log)
    fc = splits.feature_config
    windows = fc.windows
    items = joint_items(splits.train, motion, windows, fc.n_ceps, jc.normalize, jc.position)
    test_items = joint_items(splits.test, motion, windows, fc.n_ceps, jc.normalize, jc.position)
    fit = [it for it in items if int(it["usable"].sum()) > 0]
    if len(fit) < max(1, cfg.corpus.min_utterances):
        raise ValueError(f"{cfg.source}: {len(fit)} of {len(items)} training utterances have frames with valid lip "
                         f"motion ({', '.join(it['id'] for it in items[:8])}{' ...' if len(items) > 8 else ''}); "
                         f"the joint model needs at least {max(1, cfg.corpus.min_utterances)}")
    D, K = len(motion), len(windows)
    t0 = time.perf_counter()
    reduce, part, parts = TD.reduce_hook(), TD.rank(), TD.world()
    all_fit = fit
    if reduce is not None:  # this process's block of the utterances
        if len(fit) < parts:
            raise ValueError(f"{cfg.source}: {len(fit)} training utterances with lip motion for {parts} processes; "
                             "run fewer processes")
        blocks = [TD.block([it["x"].shape[0] for it in fit], k, parts) for k in range(parts)]
        fit = [fit[i] for i in blocks[part]]
        log(f"joint: {len(all_fit)} utterances over {parts} processes, "
            f"{[sum(int(all_fit[i]['x'].shape[0]) for i in b) for b in blocks]} frames each")
    with torch_threads(jc.threads):
        model = JointDensityModel(D, jc, fit[0]["x"].shape[1], windows)
        X = torch.cat([it["x"] for it in fit])
        in_mean, in_std = _moments(X, reduce)
        ctx = [JF.context_frames((it["x"] - in_mean) / in_std, jc.context, jc.context_stride) for it in fit]
        Cx = torch.cat(ctx)
        if jc.pca > Cx.shape[1]:
            raise ValueError(f"{cfg.source}: [joint] pca = {jc.pca}: the stacked speech frames have only "
                             f"{Cx.shape[1]} dimensions ((2 context + 1) x {X.shape[1]})")
        if reduce is None:
            pca_mean, pca_comp, pca_scale = JF.fit_pca(Cx, jc.pca)
        else:
            pca_mean, pca_comp, pca_scale = JF.sharded_pca(Cx, jc.pca, reduce)
        zs = [JF.apply_pca(c, pca_mean, pca_comp, pca_scale) for c in ctx]
        Y = torch.cat([it["y"][it["usable"]] for it in fit])
        out_mean, out_std = _moments(Y, reduce)
        ys = [(it["y"] - out_mean) / out_std for it in fit]
        J = torch.cat([torch.cat([z[it["usable"]], y[it["usable"]]], 1) for it, z, y in zip(fit, zs, ys)])
        shard = None
        if reduce is not None:
            counts = torch.zeros(parts, dtype=_F64)
            counts[part] = J.shape[0]
            reduce([counts])
            shard = JF.Shard(part, parts, int(counts[:part].sum()), int(counts.sum()))
        n_frames = J.shape[0] if shard is None else shard.rows
        need = max(jc.components, J.shape[1] + 1)
        if n_frames < need:
            raise ValueError(f"{cfg.source}: {n_frames} training frames with valid lip motion; a "
                             f"{jc.components}-component mixture of {J.shape[1]} dimensions needs at least {need}")
        log(f"joint: {len(all_fit)} utterances, {n_frames} training frames of "
            f"{int(_total(sum(z.shape[0] for z in zs), reduce))}; "
            f"z = PCA-{jc.pca} of +-{jc.context} frames (stride {jc.context_stride}) x {X.shape[1]} statics, y = {K} x {motion}")
        em = JF.fit_gmm(J, jc.components, floor=jc.covariance_floor, iterations=jc.iterations,
                        tolerance=jc.tolerance, seed=jc.seed, kmeans_iterations=jc.kmeans_iterations,
                        shard=shard, reduce=reduce)
        gmm = em.gmm
        log(f"joint: GMM EM {em.iterations} iterations ({'converged' if em.converged else 'not converged'}), "
            f"log-likelihood per frame {em.history[0]:.3f} -> {em.history[-1]:.3f}  ({time.perf_counter() - t0:.1f}s)")
        log_trans = gmm.log_weights[None].expand(jc.components, -1).clone()
        log_init = gmm.log_weights.clone()
        bw = []
        if jc.transitions == "ergodic" and jc.hmm_iterations > 0:
            P = jc.pca
            for i in range(jc.hmm_iterations + 1):
                le, lengths = _emissions(fit, zs, ys, gmm, P)
                ll, gamma, xi, first = JF.baum_welch_statistics(le, log_trans, log_init, lengths)
                if reduce is not None:
                    reduce([xi, first])
                bw.append(_total(float(ll.sum()), reduce) / _total(float(lengths.sum()), reduce))
                if i == jc.hmm_iterations:
                    break  # the log-likelihood of the final parameters
                log_trans = _normalise(xi, jc.transition_floor)
                log_init = _normalise(first, jc.transition_floor)
                if jc.hmm_emissions:
                    resp = torch.cat([g[: z.shape[0]][it["usable"]] for g, z, it in zip(gamma, zs, fit)])
                    gmm = JF.gmm_m_step(J, resp, jc.covariance_floor, reduce=reduce)
            stay = torch.diagonal(log_trans.exp()).mean()
            log(f"joint: Baum-Welch {jc.hmm_iterations} iterations, log-likelihood per frame {bw[0]:.3f} -> "
                f"{bw[-1]:.3f}; mean self-transition {float(stay):.3f}")
        statics = [it["y"][it["valid"], :D] for it in all_fit]
        gv_mean, gv_var = gv_statistics(statics)
        for name, value in (("in_mean", in_mean), ("in_std", in_std), ("pca_mean", pca_mean),
                            ("pca_components", pca_comp), ("pca_scale", pca_scale), ("out_mean", out_mean),
                            ("out_std", out_std), ("log_weights", gmm.log_weights), ("means", gmm.means),
                            ("covariances", gmm.covariances), ("log_transitions", log_trans),
                            ("log_initial", log_init), ("gv_mean", gv_mean), ("gv_variance", gv_var)):
            getattr(model, name).copy_(value)
        model.refresh().eval()
        mge = []
        if jc.refine_epochs > 0:
            post = [model.posteriors(z) for z in zs]
            ref = refine_conditional(model.conditional, zs, post, [y[:, :D] for y in ys],
                                     [it["valid"] for it in fit], windows, epochs=jc.refine_epochs,
                                     lr=jc.refine_lr, parameters=jc.refine_parameters, log=log, reduce=reduce)
            mge = ref.history
            gmm = joint_from_conditional(model.gmm, ref.conditional, jc.pca)
            model.means.copy_(gmm.means)
            model.covariances.copy_(gmm.covariances)
            model.refresh().eval()
            log(f"joint: MGE {jc.refine_epochs} epochs, generation error {mge[0]:.4f} -> {mge[-1]:.4f}  "
                f"({time.perf_counter() - t0:.1f}s)")
        seconds = time.perf_counter() - t0
        frame_rate = 1.0 / fc.frame_shift
        synth = JointLipSynthesizer(model, fc, motion, frame_rate)
        if not TD.is_main():  # process 0 scores the test split and writes the model
            TD.barrier()
            return out_dir
        metrics = evaluate_split(synth, test_items)

    log(split_summary(metrics, motion))
    synth.meta = model_meta(
        "joint", cfg, features=json.loads(fc.to_json()), lip_names=motion, frame_rate=frame_rate,
        corpus=splits.record(), screening=splits.screening,
        training={"seconds": round(seconds, 2), "frames": int(n_frames), "fit_ids": [it["id"] for it in all_fit],
                  "processes": parts,
                  "em_iterations": em.iterations, "em_converged": em.converged, "em_log_likelihood": em.history,
                  "baum_welch_log_likelihood": bw, "mge_error": mge},
        metrics={"test": to_json(metrics)}, lip_calibration=lip_calibration(statics, motion),
        n_static=D, input_dim=int(X.shape[1]))
    with atomic_dir(out_dir) as tmp:
        synth.save(tmp)
    log(f"model written to {out_dir}")
    TD.barrier()
    return out_dir
