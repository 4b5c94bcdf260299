"""``[neural]``: the neural lip model and its training (read by :func:`torchlip.config.load_config`).

Every key has a default; the ``neural`` recipe (``torchlip/recipes/neural.toml``) documents each one. The config
loader (:meth:`torchlip.config.Section.from_dict`) checks the types against the defaults and rejects unknown keys;
:meth:`NeuralConfig.validate` checks the values.
"""

from __future__ import annotations

from dataclasses import dataclass

from torchlip.config import Section

__all__ = ["NeuralConfig", "ENCODERS", "STREAMING_ENCODERS", "HEADS", "LOSSES"]

ENCODERS = ("bigru", "bilstm", "conformer", "lstm", "gru")
STREAMING_ENCODERS = ("lstm", "gru")  # unidirectional: frame t's output reads the input up to t + lookahead
HEADS = ("mlpg", "regression")
LOSSES = ("mge", "trajectory")


@dataclass
class NeuralConfig(Section):
    # network
    encoder: str = "bilstm"  # bilstm | bigru | conformer | lstm | gru (unidirectional, bounded lookahead: streams)
    lookahead: int = 0  # lstm/gru: frames of future input read before a frame's output (its output read L steps later)
    hidden: int = 64  # recurrent units per direction; the conformer's model width
    layers: int = 2  # recurrent layers / conformer blocks
    dropout: float = 0.1
    conformer_heads: int = 4  # attention heads (hidden must be divisible by it)
    conformer_kernel: int = 15  # depthwise convolution kernel, frames (odd)
    conformer_ff: int = 2  # feed-forward expansion factor
    head: str = "mlpg"  # mlpg | regression
    loss: str = "mge"  # mge | trajectory (mlpg head only; the regression head uses MSE)
    correlation_weight: float = 0.0  # > 0: + this x mean(1 - r) of each utterance's statics (not with "trajectory")
    max_log_precision: float = 6.0  # predicted log-precisions (normalised units) are bounded to +-this
    # inference
    global_variance: bool = False  # MLPG head: generate with global-variance compensation (mlpg_gv)
    gv_weight: float = 1.0
    gv_iterations: int = 20
    # training
    epochs: int = 80  # maximum number of epochs
    batch_size: int = 8  # utterances per batch
    buckets: int = 4  # length buckets: batches are drawn within a bucket, bucket batches shuffled
    learning_rate: float = 0.003
    weight_decay: float = 0.0
    time_warp: float = 0.0  # > 0: each training utterance resampled in time by a factor in [1 - w, 1 + w] per batch
    grad_clip: float = 1.0  # max gradient norm (0: no clipping)
    validation_fraction: float = 0.1  # of the training split, for early stopping (never the test split)
    patience: int = 10  # epochs without a validation improvement before stopping (0: never stop early)
    seed: int = 0
    threads: int = 1  # torch intra-op threads while training and synthesising (0: leave as set)
    progress: bool = True  # a progress bar per epoch (on a terminal; plain lines in a log)

    def validate(self) -> None:
        def need(cond: bool, key: str, msg: str) -> None:
            if not cond:
                raise ValueError(f"{key} = {getattr(self, key)!r}: {msg}")

        need(self.encoder in ENCODERS, "encoder", f"expected one of {list(ENCODERS)}")
        need(self.lookahead >= 0, "lookahead", "must be >= 0 (frames)")
        need(self.lookahead == 0 or self.encoder in STREAMING_ENCODERS, "lookahead",
             f"only the unidirectional encoders {list(STREAMING_ENCODERS)} take a lookahead (the others read the "
             "whole utterance)")
        need(self.head in HEADS, "head", f"expected one of {list(HEADS)}")
        need(self.loss in LOSSES, "loss", f"expected one of {list(LOSSES)}")
        need(self.correlation_weight >= 0.0, "correlation_weight", "must be >= 0")
        need(self.correlation_weight == 0.0 or self.head == "regression" or self.loss == "mge", "correlation_weight",
             "the trajectory loss is a likelihood: add the correlation term to the MGE or regression loss")
        need(self.hidden >= 1, "hidden", "must be >= 1")
        need(self.layers >= 1, "layers", "must be >= 1")
        need(0.0 <= self.dropout < 1.0, "dropout", "must be in [0, 1)")
        need(self.conformer_heads >= 1, "conformer_heads", "must be >= 1")
        if self.encoder == "conformer":
            need(self.hidden % self.conformer_heads == 0, "hidden",
                 f"must be divisible by conformer_heads = {self.conformer_heads}")
        need(self.conformer_kernel >= 1 and self.conformer_kernel % 2 == 1, "conformer_kernel", "must be odd and >= 1")
        need(self.conformer_ff >= 1, "conformer_ff", "must be >= 1")
        need(0.0 < self.max_log_precision <= 20.0, "max_log_precision", "must be in (0, 20]")
        need(self.gv_weight >= 0.0, "gv_weight", "must be >= 0")
        need(self.gv_iterations >= 0, "gv_iterations", "must be >= 0")
        need(self.epochs >= 1, "epochs", "must be >= 1")
        need(self.batch_size >= 1, "batch_size", "must be >= 1")
        need(self.buckets >= 1, "buckets", "must be >= 1")
        need(self.learning_rate > 0.0, "learning_rate", "must be > 0")
        need(self.weight_decay >= 0.0, "weight_decay", "must be >= 0")
        need(0.0 <= self.time_warp < 0.5, "time_warp", "must be in [0, 0.5)")
        need(self.grad_clip >= 0.0, "grad_clip", "must be >= 0 (0: no clipping)")
        need(0.0 <= self.validation_fraction < 1.0, "validation_fraction", "must be in [0, 1)")
        need(self.patience >= 0, "patience", "must be >= 0 (0: no early stopping)")
        need(self.threads >= 0, "threads", "must be >= 0")
