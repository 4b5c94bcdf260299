r"""The neural lip model: speech features → sequence encoder → MLPG head (or a plain regression head).

Per frame ``t`` the input is ``x_t = [speech_t (39) | lf0_t (3) | voiced_t (3)]``: the mel-cepstra with
deltas, the three MSD log-F0 values and their voicing flags (``0/1``). The speech and log-F0 values are
normalised with training-set statistics stored in the model (log-F0 statistics over voiced frames only;
unvoiced log-F0 values become ``0``, the voiced mean).

Heads (``B`` utterances, ``T`` frames, ``D`` static lip features, ``K = 3`` windows)
-------------------------------------------------------------------------------------

``"mlpg"``: a linear layer gives, per frame, normalised means ``z_mu`` and raw log-precisions ``z_lp`` of the
``K·D`` static + Δ + Δ² features ``o_t = [c_t | Δc_t | Δ²c_t]``. In the data's units (``m``, ``s``: per-column
mean and standard deviation of ``o`` over the training frames)

.. math::  \mu = m + s \odot z_\mu, \qquad
           P = \exp\big(b \tanh(z_{lp} / b)\big) \,/\, s^2 \quad (b = \texttt{max\_log\_precision}),

and the static trajectory is ``c* = mlpg(μ, P)`` (:func:`torchlip.functional.mlpg`), differentiable, so the
network learns through the smoothing. With ``global_variance`` the synthesiser uses
:func:`~torchlip.functional.mlpg_gv` with the training utterances' variances instead.

``"regression"``: a linear layer straight to normalised static features, ``c = m_s + s_s \odot z``.

Losses (normalised units, averaged over the frames that exist and have valid lip data)
--------------------------------------------------------------------------------------

* ``"mge"`` / regression: ``mean_{t,d} ((c_td - y_td) / s_d)^2``;
* ``"trajectory"``: ``-log N(y; c̄, R^{-1}) / (N D)`` (:func:`~torchlip.functional.trajectory_log_likelihood`),
  the trajectory-HMM likelihood of the reference statics ``y`` in units of ``s`` (``N`` valid frames).

The package has one idea per module: :mod:`torchlip.nn.functional` (the pure tensor functions above),
:mod:`torchlip.nn.encoders`, this module (the model), :mod:`torchlip.modeldir` (the model directory,
``model.json`` + ``model.safetensors``, written by :func:`torchlip.nn.train.train_neural`) and
:mod:`torchlip.nn.synthesizer` (:class:`~torchlip.nn.synthesizer.NeuralLipSynthesizer`, the
:class:`~torchlip.synthesis.LipSynthesizer` of model directories of kind ``"neural"``).
"""

from __future__ import annotations

from typing import List, NamedTuple, Optional, Sequence

import torch
from torch import Tensor, nn

from torchlip.functional.gv import gv_statistics, mlpg_gv
from torchlip.functional.paramgen import mlpg
from torchlip.nn.config import NeuralConfig
from torchlip.nn.encoders import (ConformerEncoder, DelayedRecurrentEncoder, RecurrentEncoder,  # noqa: F401
                                  reverse_padded)
from torchlip.nn.functional import (MLPG_ENGINE, correlation_loss, head_statistics, length_mask,  # noqa: F401
                                    mge_loss, normalize_inputs, trajectory_nll)
from torchlip.windows import DELTA_WINDOWS, as_windows

__all__ = [
    "N_SPEECH", "N_LF0", "INPUT_DIM", "NeuralOutput", "NeuralLipModel", "MLPG_ENGINE",
]

N_SPEECH = 39  # speech columns of the default front end (FeatureConfig.speech_dim)
N_LF0 = 3  # log-F0 columns (FeatureConfig.lf0_dim)
INPUT_DIM = N_SPEECH + 2 * N_LF0  # speech | lf0 | voicing flags, default front end




class NeuralOutput(NamedTuple):
    """``trajectory (B, T, D)`` in the data's units (zero beyond ``lengths``); ``mean``/``precision``
    ``(B, T, K·D)`` of the MLPG head (``None`` for the regression head)."""

    trajectory: Tensor
    mean: Optional[Tensor]
    precision: Optional[Tensor]


class NeuralLipModel(nn.Module):
    """Speech streams → static lip trajectories (see the module docstring).

    Args:
        n_static: ``D``, the number of static lip features generated.
        config: a :class:`~torchlip.nn.config.NeuralConfig` (encoder, head, sizes, GV settings).
        windows: the Δ/Δ² windows of the lip features (those of the feature front end).

    Buffers (saved with the weights): ``in_mean``/``in_std`` ``(42,)``, ``out_mean``/``out_std`` ``(K·D,)``
    (static + Δ + Δ² statistics of the training frames), ``gv_mean``/``gv_var`` ``(D,)`` (mean and variance
    over training utterances of each utterance's static variance; ones until fitted).
    """

    def __init__(self, n_static: int, config: Optional[NeuralConfig] = None, windows: Sequence = DELTA_WINDOWS,
                 speech_dim: int = N_SPEECH, lf0_dim: int = N_LF0):
        super().__init__()
        config = NeuralConfig() if config is None else config
        config.validate()
        self.config = config
        self.windows = as_windows(windows)
        K, D = len(self.windows), int(n_static)
        if D < 1:
            raise ValueError(f"n_static: expected >= 1, got {n_static}")
        self.n_static, self.n_windows = D, K
        self.speech_dim, self.lf0_dim = int(speech_dim), int(lf0_dim)
        input_dim = self.speech_dim + 2 * self.lf0_dim
        if config.encoder == "conformer":
            self.encoder = ConformerEncoder(input_dim, config.hidden, config.layers, config.conformer_heads,
                                            config.conformer_kernel, config.conformer_ff, config.dropout)
        elif config.encoder in ("lstm", "gru"):
            self.encoder = DelayedRecurrentEncoder(input_dim, config.hidden, config.layers, config.dropout,
                                                   config.encoder, config.lookahead)
        else:
            self.encoder = RecurrentEncoder(input_dim, config.hidden, config.layers, config.dropout,
                                            "gru" if config.encoder == "bigru" else "lstm")
        self.drop = nn.Dropout(config.dropout)
        out = 2 * K * D if config.head == "mlpg" else D
        self.head = nn.Linear(self.encoder.out_dim, out)
        self.register_buffer("in_mean", torch.zeros(self.speech_dim + self.lf0_dim))
        self.register_buffer("in_std", torch.ones(self.speech_dim + self.lf0_dim))
        self.register_buffer("out_mean", torch.zeros(K * D))
        self.register_buffer("out_std", torch.ones(K * D))
        self.register_buffer("gv_mean", torch.ones(D))
        self.register_buffer("gv_var", torch.ones(D))

    @property
    def static_scale(self) -> Tensor:
        """``(D,)`` standard deviations of the static features (the loss units)."""
        return self.out_std[: self.n_static]

    def encode(self, speech: Tensor, lf0: Tensor, voiced: Tensor, lengths: Tensor) -> Tensor:
        """Raw head output ``(B, T, 2·K·D)`` (mlpg) or ``(B, T, D)`` (regression), zero beyond ``lengths``."""
        x = normalize_inputs(speech, lf0, voiced, self.in_mean, self.in_std)
        pad = ~length_mask(lengths.to(x.device), x.shape[1])
        x = x.masked_fill(pad[..., None], 0.0)
        h = self.head(self.drop(self.encoder(x, lengths)))
        return h.masked_fill(pad[..., None], 0.0)

    def statistics(self, speech: Tensor, lf0: Tensor, voiced: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        """MLPG head: ``(mean, precision)`` ``(B, T, K·D)`` in the data's units."""
        if self.config.head != "mlpg":
            raise RuntimeError("statistics: the regression head predicts no means/precisions")
        h = self.encode(speech, lf0, voiced, lengths)
        KD = self.n_windows * self.n_static
        return head_statistics(h[..., :KD], h[..., KD:], self.out_mean, self.out_std, self.config.max_log_precision)

    def forward(self, speech: Tensor, lf0: Tensor, voiced: Tensor, lengths: Tensor, gv: bool = False) -> NeuralOutput:
        """``speech (B, T, 39)``, ``lf0 (B, T, 3)``, ``voiced (B, T, 3)`` bool, ``lengths (B,)`` → :class:`NeuralOutput`.

        ``gv=True`` (MLPG head, not differentiable): generate with global-variance compensation.
        """
        lengths = torch.as_tensor(lengths, dtype=torch.int64)
        if self.config.head == "regression":
            h = self.encode(speech, lf0, voiced, lengths)
            c = self.out_mean[: self.n_static] + self.static_scale * h
            c = c.masked_fill(~length_mask(lengths.to(c.device), c.shape[1])[..., None], 0.0)
            return NeuralOutput(c, None, None)
        mean, prec = self.statistics(speech, lf0, voiced, lengths)
        if gv:
            c = mlpg_gv(mean, prec, self.gv_mean, 1.0 / self.gv_var, self.windows, lengths=lengths,
                        gv_weight=self.config.gv_weight, iterations=self.config.gv_iterations)
        else:
            c = mlpg(mean, prec, self.windows, lengths=lengths, engine=MLPG_ENGINE)
        return NeuralOutput(c, mean, prec)

    def loss(self, speech: Tensor, lf0: Tensor, voiced: Tensor, lengths: Tensor, target: Tensor,
             valid: Tensor) -> Tensor:
        """Training loss (see the module docstring); ``target (B, T, D)`` statics, ``valid (B, T)`` bool."""
        lengths = torch.as_tensor(lengths, dtype=torch.int64)
        valid = valid & length_mask(lengths.to(valid.device), valid.shape[1])
        if self.config.head == "mlpg" and self.config.loss == "trajectory":
            mean, prec = self.statistics(speech, lf0, voiced, lengths)
            return trajectory_nll(target, mean, prec, valid, self.static_scale, self.windows)
        out = self(speech, lf0, voiced, lengths)
        loss = mge_loss(out.trajectory, target, valid, self.static_scale)
        if self.config.correlation_weight > 0:
            loss = loss + self.config.correlation_weight * correlation_loss(out.trajectory, target, valid)
        return loss

    @torch.no_grad()
    def fit_gv(self, statics: List[Tensor]) -> None:
        """Set ``gv_mean``/``gv_var`` from training utterances' static trajectories ``(T_i, D)`` (valid frames)."""
        mean, var = gv_statistics(statics)
        self.gv_mean.copy_(mean)
        self.gv_var.copy_(var)
