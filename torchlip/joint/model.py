""":class:`JointDensityModel`: the joint-density GMM (or ergodic joint HMM) lip model as a thin ``nn.Module``.

It holds the parameters as buffers (the input standardisation and PCA, the lips' standardisation, the mixture
over ``[z; y]``, the HMM transitions, the global-variance statistics) and calls :mod:`torchlip.joint.functional`
and the MLPG functions of :mod:`torchlip.functional`. Quantities derived from the mixture (the speech → lips
conditionals, the Cholesky factors) are recomputed by :meth:`JointDensityModel.refresh`, so a saved model
holds only its parameters and a loaded one computes exactly what the trained one did.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence

import torch
from torch import Tensor, nn

from torchlip.joint import functional as JF
from torchlip.joint.config import JointConfig
from torchlip.windows import DELTA_WINDOWS, as_windows

__all__ = ["JointDensityModel", "JointOutput", "speech_statics"]

_F64 = torch.float64


class JointOutput(NamedTuple):
    """One utterance: ``trajectory (T, D)``, the component/state ``posteriors (T, M)``, and the MLPG inputs
    ``mean``, ``precision`` ``(T, K*D)`` (the posterior-weighted statistics, data units)."""

    trajectory: Tensor
    posteriors: Tensor
    mean: Tensor
    precision: Tensor


def voicing_distances(voiced: Tensor, limit: int) -> Tensor:
    """``(T, 2)`` float64: frames to the next voiced frame and frames since the last one (0 on a voiced frame),
    each clipped at ``limit`` and divided by it (1: no voiced frame within ``limit`` frames that way)."""
    v = voiced.bool()
    T = v.shape[0]
    t = torch.arange(T)
    on = torch.nonzero(v).flatten()
    if on.numel() == 0:
        return torch.ones(T, 2, dtype=_F64)
    i = torch.searchsorted(on, t)  # first voiced frame >= t
    nxt = torch.where(i < on.numel(), on[i.clamp(max=on.numel() - 1)] - t, torch.full_like(t, limit))
    j = torch.searchsorted(on, t, right=True) - 1  # last voiced frame <= t
    prv = torch.where(j >= 0, t - on[j.clamp(min=0)], torch.full_like(t, limit))
    return torch.stack([nxt, prv], 1).clamp(max=limit).to(_F64) / limit


def speech_statics(speech: Tensor, lf0: Tensor, voiced: Tensor, n_ceps: int, normalize: str = "none",
                   position: int = 0) -> Tensor:
    """The speech statics the joint model reads, ``(T, n_ceps + 3)`` float64: the ``n_ceps`` mel-cepstra and the
    energy (the static columns of the front end's ``speech`` stream), log F0 with unvoiced frames interpolated
    (:func:`~torchlip.joint.functional.interpolate_unvoiced`) and the voicing flag (0 / 1).

    ``normalize = "utterance"``: the utterance's own mean is subtracted from the cepstra, the energy and the
    log F0 (cepstral mean normalisation, with the F0 level and loudness of the utterance taken out), so that
    the mixture sees the speech relative to its speaker's and recording's level; the voicing flag is kept.

    ``position > 0`` appends :func:`voicing_distances` (``(T, 2)``, clipped at ``position`` frames): where the
    frame lies relative to the voiced speech around it, e.g. in the silence before an utterance starts."""
    v = voiced[:, 0].bool()
    x = torch.cat([speech[:, : n_ceps + 1].to(_F64), JF.interpolate_unvoiced(lf0[:, 0], v)[:, None],
                   v.to(_F64)[:, None]], dim=1)
    if normalize == "utterance":
        x = torch.cat([x[:, :-1] - x[:, :-1].mean(0, keepdim=True), x[:, -1:]], dim=1)
    if position > 0:
        x = torch.cat([x, voicing_distances(v, position)], dim=1)
    return x


class JointDensityModel(nn.Module):
    """Speech statics ``(T, S)`` → lip trajectory ``(T, D)`` through a joint-density mixture (see
    :mod:`torchlip.joint.functional`).

    ``n_static``: ``D`` lip features; ``n_inputs``: ``S`` speech statics (:func:`speech_statics`); the buffers
    start at zero and are set by training (:mod:`torchlip.joint.train`) or ``load_state_dict``, followed by
    :meth:`refresh`.
    """

    def __init__(self, n_static: int, config: JointConfig, n_inputs: int, windows: Sequence = DELTA_WINDOWS):
        super().__init__()
        self.config = config
        self.windows = as_windows(windows)
        self.n_static = int(n_static)
        self.n_inputs = int(n_inputs)
        K, D, P, M = len(self.windows), self.n_static, config.pca, config.components
        F = P + K * D
        ctx = (2 * config.context + 1) * self.n_inputs

        def buf(name, *shape):
            self.register_buffer(name, torch.zeros(*shape, dtype=_F64))

        buf("in_mean", self.n_inputs)
        buf("in_std", self.n_inputs)
        buf("pca_mean", ctx)
        buf("pca_components", P, ctx)
        buf("pca_scale", P)
        buf("out_mean", K * D)
        buf("out_std", K * D)
        buf("log_weights", M)
        buf("means", M, F)
        buf("covariances", M, F, F)
        buf("log_transitions", M, M)
        buf("log_initial", M)
        buf("gv_mean", D)
        buf("gv_variance", D)
        self._cond: Optional[JF.Conditional] = None

    # ------------------------------------------------------------------------------------------------ parameters

    @property
    def gmm(self) -> JF.GMM:
        return JF.GMM(self.log_weights, self.means, self.covariances)

    def refresh(self) -> "JointDensityModel":
        """Recompute the conditionals of the mixture (after training or loading)."""
        self._cond = JF.condition(self.gmm, self.config.pca)
        return self

    @property
    def conditional(self) -> JF.Conditional:
        if self._cond is None:
            self.refresh()
        return self._cond

    # ------------------------------------------------------------------------------------------------ the maths

    def project(self, x: Tensor) -> Tensor:
        """Speech statics ``(T, S)`` → ``z (T, P)``: standardised, ``±context`` frames ``context_stride`` apart
        stacked, PCA (whitened)."""
        xs = (x.to(_F64) - self.in_mean) / self.in_std
        return JF.apply_pca(JF.context_frames(xs, self.config.context, self.config.context_stride), self.pca_mean, self.pca_components,
                            self.pca_scale)

    def speech_log_densities(self, z: Tensor) -> Tensor:
        """``log p(z_t | m)`` ``(T, M)``: the marginal densities of the speech block."""
        c = self.conditional
        return JF.gaussian_log_densities(z, c.z_means, c.z_precision_cholesky)

    def posteriors(self, z: Tensor, transitions: Optional[str] = None) -> Tensor:
        """``P(m | z)`` ``(T, M)``: per frame (``"none"``) or by forward-backward over the ergodic HMM (``"ergodic"``;
        default: the model's ``transitions``)."""
        transitions = transitions or self.config.transitions
        le = self.speech_log_densities(z)
        if transitions == "ergodic":
            from torchlip.functional import forward_backward

            return forward_backward(le[None], self.log_transitions, self.log_initial).state_posteriors[0]
        lp = le + self.log_weights
        return torch.softmax(lp, -1)

    def statistics(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """Conditional means ``(T, M, K*D)`` and diagonal variances ``(M, K*D)``, in the data's units."""
        mean, var = JF.conditional_statistics(z, self.conditional)
        return mean * self.out_std + self.out_mean, var * self.out_std ** 2

    def forward(self, x: Tensor, global_variance: Optional[bool] = None,
                transitions: Optional[str] = None) -> JointOutput:
        """One utterance's speech statics ``x (T, S)`` (:func:`speech_statics`) → :class:`JointOutput`."""
        from torchlip.functional import mlpg, mlpg_em, mlpg_gv

        cfg = self.config
        gv = cfg.global_variance if global_variance is None else bool(global_variance)
        z = self.project(x)
        post = self.posteriors(z, transitions)
        means, var = self.statistics(z)
        mbar, pbar = JF.mixture_statistics(post, means, var)
        if cfg.mixture == "em":
            T, M, KD = means.shape
            prec = (1.0 / var)[None, None].expand(1, T, M, KD).contiguous()
            logw = torch.log(post.clamp_min(1e-300))[None]
            c, _, (m_, p_) = mlpg_em(logw, means[None], prec, self.windows, max_iterations=cfg.em_iterations,
                                    return_statistics=True)
            mbar, pbar = m_[0], p_[0]
        if gv and cfg.gv_weight > 0:
            c = mlpg_gv(mbar[None], pbar[None], self.gv_mean, 1.0 / self.gv_variance, self.windows,
                        gv_weight=cfg.gv_weight, iterations=cfg.gv_iterations)
        elif cfg.mixture != "em":
            c = mlpg(mbar[None], pbar[None], self.windows)
        return JointOutput(c[0], post, mbar, pbar)
