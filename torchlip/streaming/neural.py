r"""The ``neural`` kind frame by frame: a unidirectional GRU/LSTM with a bounded lookahead
(``[neural] encoder = "lstm"`` or ``"gru"``, ``lookahead = L``; :class:`~torchlip.nn.encoders.DelayedRecurrentEncoder`).

Stages, each frame-deterministic (frame ``t`` from the frames up to ``t`` plus the stage's lag, or at the flush
from all of them):

1. **Network input** (:func:`network_inputs`): the front end's statics (cepstra + energy, F0, voicing) through
   the feature windows (Δ, Δ²: ``h`` = 1 frame each side) and the multi-space log-F0 streams, normalised as
   :func:`torchlip.nn.functional.normalize_inputs` does: ``waveform_features`` followed by the model's
   normalisation, frame by frame. Frame ``t`` reads frames ``t - h … t + h``, edge-replicated at the start;
   with a lag ``w < h`` the frames past ``t + w`` are the last one in (as at the end of an utterance).
2. **Encoder**: the RNN's state is carried from block to block; frame ``t``'s output is the top layer's state
   after step ``t + L``, so it is final once input frame ``t + L`` is. With a lag ``e < L``, frame ``t`` is given
   once frame ``t + e`` is in: the carried state after step ``t + e`` runs on, in a copy, over ``L - e`` repeats
   of that frame (the offline end of an utterance: :func:`~torchlip.nn.encoders.extend_last`). At the flush
   the carried state runs over ``L`` repeats of the last frame: the offline network exactly.
3. **Head**: the regression head's statics straight out; the MLPG head's means and precisions
   (:func:`~torchlip.nn.functional.head_statistics`) through :class:`~torchlip.streaming.mlpg.SlidingMLPG`
   (global variance from running statistics, when the model generates with it).

Lags: the stream's ``StageLags.context`` goes to stages 1 then 2 (``w = min(h, context)``,
``e = min(L, context - w)``); the MLPG head's window gets ``StageLags.mlpg``; the regression head has no window,
so stages 1 and 2 get ``context + mlpg`` instead.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from torchlip.streaming.adapters import NotStreamableError, StageLags
from torchlip.streaming.frontend import StaticFrames
from torchlip.streaming.mlpg import SlidingMLPG
from torchlip.windows import as_windows, window_halfwidth

__all__ = ["NeuralAdapter", "network_inputs", "model_reach", "rnn_weights", "rnn_steps"]


def model_reach(synth) -> int:
    """The future frames a streaming-capable neural model reads at most: the feature windows' half-width plus
    its encoder's lookahead."""
    return window_halfwidth(as_windows(synth.feature_config.windows)) + int(synth.model.config.lookahead)


def network_inputs(ceps: np.ndarray, lf0: np.ndarray, voiced: np.ndarray, t: np.ndarray, hi: np.ndarray,
                   windows, in_mean: np.ndarray, in_std: np.ndarray) -> np.ndarray:
    """The normalised network input ``(n, S + 2K)`` of frames ``t (n,)`` from statics ``ceps (N, C)`` float32,
    ``lf0 (N,)`` float32 (log F0, 0 where unvoiced), ``voiced (N,)`` bool, frame ``t`` reading frames
    ``clip(t + j, 0, hi_t)`` (``hi (n,)``: the last frame each may read).

    Window ``k`` with coefficients ``a_j``: ``speech_k = Σ_j a_j ceps[t + j]`` (the order and float32 arithmetic
    of :func:`torchlip.windows.apply_windows`); ``lf0_k`` likewise, voiced iff every frame with ``a_j ≠ 0`` is
    (:func:`torchlip.features.f0.f0_msd_streams`); then ``[(speech - m) / s | voiced ? (lf0 - m) / s : 0 | voiced]``
    (:func:`torchlip.nn.functional.normalize_inputs`)."""
    sp, f0, vo = [], [], []
    for w in windows:
        y = np.zeros((len(t), ceps.shape[1]), np.float32)
        g = np.zeros(len(t), np.float32)
        v = np.ones(len(t), bool)
        for j, c in enumerate(w.coefficients):
            if c != 0.0:
                idx = np.minimum(np.maximum(t + (j - w.left), 0), hi)
                y = y + np.float32(c) * ceps[idx]
                g = g + np.float32(c) * lf0[idx]
                v = v & voiced[idx]
        sp.append(y)
        f0.append(np.where(v, g, np.float32(0.0)))
        vo.append(v)
    S = len(windows) * ceps.shape[1]
    speech = (np.concatenate(sp, 1) - in_mean[:S]) / in_std[:S]
    lf = np.stack(f0, 1)
    mask = np.stack(vo, 1)
    lf = np.where(mask, (lf - in_mean[S:]) / in_std[S:], np.float32(0.0))
    return np.concatenate([speech, lf, mask.astype(np.float32)], 1).astype(np.float32)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def rnn_weights(rnn) -> list:
    """The per-layer float32 ``(W_ih, W_hh, b_ih, b_hh)`` of an ``nn.LSTM`` / ``nn.GRU`` (batch-first, one direction)."""
    g = lambda name: getattr(rnn, name).detach().float().numpy().copy()  # noqa: E731
    return [(g(f"weight_ih_l{k}"), g(f"weight_hh_l{k}"), g(f"bias_ih_l{k}"), g(f"bias_hh_l{k}"))
            for k in range(rnn.num_layers)]


def rnn_steps(weights: list, lstm: bool, x: np.ndarray, state):
    """The stacked RNN of :func:`rnn_weights` over ``x (B, n, F)`` float32 from ``state`` (``None``: zeros;
    LSTM ``(h, c)``, GRU ``h``, each ``(layers, B, H)``): ``(top layer's outputs (B, n, H), new state)``. The
    recursions of ``torch.nn.LSTM`` (gates ``i, f, g, o``: ``c' = σ(f) c + σ(i) tanh(g)``, ``h' = σ(o) tanh(c')``)
    and ``torch.nn.GRU`` (``r, z, n``: ``n = tanh(W_in x + b_in + σ(r) (W_hn h + b_hn))``, ``h' = (1 - σ(z)) n + σ(z) h``),
    in NumPy: one step of this small network costs a few matrix-vector products, less than a torch call."""
    B, n, _ = x.shape
    H = weights[0][1].shape[1]
    Lr = len(weights)
    if state is None:
        z = np.zeros((Lr, B, H), np.float32)
        state = (z, z.copy()) if lstm else z
    hs = [s.copy() for s in (state[0] if lstm else state)]
    cs = [s.copy() for s in state[1]] if lstm else None
    inp = x
    for k, (Wi, Wh, bi, bh) in enumerate(weights):
        xi = inp @ Wi.T + bi  # (B, n, G·H)
        out = np.empty((B, n, H), np.float32)
        h = hs[k]
        for t in range(n):
            hh = h @ Wh.T + bh
            if lstm:
                gi = xi[:, t] + hh
                i, f, g, o = _sigmoid(gi[:, :H]), _sigmoid(gi[:, H:2 * H]), np.tanh(gi[:, 2 * H:3 * H]), _sigmoid(gi[:, 3 * H:])
                cs[k] = f * cs[k] + i * g
                h = o * np.tanh(cs[k])
            else:
                r = _sigmoid(xi[:, t, :H] + hh[:, :H])
                zg = _sigmoid(xi[:, t, H:2 * H] + hh[:, H:2 * H])
                nn_ = np.tanh(xi[:, t, 2 * H:] + r * hh[:, 2 * H:])
                h = (1.0 - zg) * nn_ + zg * h
            out[:, t] = h
        hs[k] = h
        inp = out
    new = (np.stack(hs), np.stack(cs)) if lstm else np.stack(hs)
    return inp, new


class NeuralAdapter:
    """The ``neural`` kind frame by frame (module docstring): ``push(StaticFrames) → (m, D)`` float64,
    ``flush()``, ``lag_frames``, ``statistics()``."""

    kind = "neural"

    @staticmethod
    def check(synth) -> None:
        from torchlip.nn.config import STREAMING_ENCODERS

        enc = synth.model.config.encoder
        if enc not in STREAMING_ENCODERS:
            raise NotStreamableError(
                f"a neural model with encoder {enc!r} cannot stream: its bidirectional (or full-attention) encoder "
                f"reads the whole utterance for every output frame (train one with [neural] encoder = \"lstm\" and "
                f"a lookahead to stream)")

    def __init__(self, synth, lags: StageLags, carry: Optional[dict] = None):
        from torchlip.nn.functional import head_statistics

        self.check(synth)
        self.synth, self.model = synth, synth.model
        m, cfg = self.model, self.model.config
        self.windows = as_windows(synth.feature_config.windows)
        self.hw = window_halfwidth(self.windows)
        self.L = int(cfg.lookahead)
        self.mlpg_head = cfg.head == "mlpg"
        budget = lags.context if self.mlpg_head else lags.context + lags.mlpg
        self.w_lag = min(self.hw, budget)
        self.e_lag = min(self.L, budget - self.w_lag)
        npy = lambda t: np.asarray(t.detach().float()).copy()  # noqa: E731
        self.in_mean, self.in_std = npy(m.in_mean), npy(m.in_std)
        self.rnn, self.head = m.encoder.rnn, m.head
        self._lstm = cfg.encoder == "lstm"
        self._weights = rnn_weights(self.rnn)
        self._head_w = m.head.weight.detach().float().numpy().T.copy()
        self._head_b = m.head.bias.detach().float().numpy().copy()
        self._reg = ((m.out_mean[: m.n_static]).detach().float().numpy(), m.static_scale.detach().float().numpy())
        self.D = m.n_static
        self._head_stats = lambda h: head_statistics(h[..., : self.KD], h[..., self.KD:], m.out_mean, m.out_std,  # noqa: E731
                                                     cfg.max_log_precision)
        self.KD = m.n_windows * m.n_static
        self._mlpg = None
        if self.mlpg_head:
            gv = None
            if synth.global_variance and cfg.gv_weight > 0:
                gv = (m.gv_mean.double(), 1.0 / m.gv_var.double(), cfg.gv_weight, cfg.gv_iterations)
            self._mlpg = SlidingMLPG(self.D, m.windows, lags.mlpg, gv, scale=(carry or {}).get("gv"))
        self.mlpg_lag = lags.mlpg if self.mlpg_head else 0
        # stage 1: statics from frame _s_start
        C = synth.feature_config.n_ceps + 1
        self._ceps = np.zeros((0, C), np.float32)
        self._lf0 = np.zeros(0, np.float32)
        self._voiced = np.zeros(0, bool)
        self._s_start = 0
        self._n_in = 0
        self._n_x = 0  # network inputs made
        # stage 2: the carried RNN state after step _n_x - 1, the last input, the top layer's outputs from _h_start
        self._state = None
        self._x_last = None
        self._h = np.zeros((0, m.encoder.out_dim), np.float32)
        self._h_start = 0
        self._n_enc = 0  # encoder frames given out

    @property
    def lag_frames(self) -> int:
        return self.w_lag + self.e_lag + self.mlpg_lag

    def statistics(self) -> dict:
        """The running statistics a new utterance of the same session carries on with."""
        return {"gv": self._mlpg.scale} if self._mlpg is not None and self._mlpg.scale is not None else {}

    # ------------------------------------------------------------------------------------------------ stages

    def _inputs(self, f: StaticFrames, final: bool) -> np.ndarray:
        if len(f):
            v = f.voiced.astype(bool)
            lf0 = np.where(v, np.log(np.maximum(np.where(v, f.f0, np.float32(1.0)), np.float32(1e-6))), np.float32(0.0))
            self._ceps = np.concatenate([self._ceps, f.ceps.astype(np.float32)])
            self._lf0 = np.concatenate([self._lf0, lf0.astype(np.float32)])
            self._voiced = np.concatenate([self._voiced, v])
            self._n_in += len(f)
        n = self._n_in
        t1 = n if final else max(self._n_x, n - self.w_lag)
        if t1 <= self._n_x:
            return np.zeros((0, self.in_mean.shape[0] + len(self.windows)), np.float32)
        t = np.arange(self._n_x, t1)
        hi = np.minimum(t + self.w_lag, n - 1) - self._s_start
        x = network_inputs(self._ceps, self._lf0, self._voiced, t - self._s_start, hi, self.windows,
                           self.in_mean, self.in_std)
        self._n_x = t1
        drop = max(0, t1 - self.hw) - self._s_start
        if drop > 256:
            self._ceps, self._lf0, self._voiced = self._ceps[drop:], self._lf0[drop:], self._voiced[drop:]
            self._s_start += drop
        return x

    def _step(self, x: np.ndarray, state):
        """The RNN over ``x (n, F)`` from ``state``: the top layer's outputs ``(n, H)`` and the new state."""
        h, st = rnn_steps(self._weights, self._lstm, np.ascontiguousarray(x, np.float32)[None], state)
        return h[0], st

    def _encode(self, x: np.ndarray, final: bool) -> np.ndarray:
        L, e = self.L, self.e_lag
        out = []
        if e == L or final:  # the new inputs in one call; frame t is h_{t+L}
            if len(x):
                h, self._state = self._step(x, self._state)
                self._h = np.concatenate([self._h, h])
                self._x_last = x[-1:]
            if final and self._x_last is not None and L:  # the end of the utterance: L repeats of the last input
                h, self._state = self._step(np.repeat(self._x_last, L, 0), self._state)
                self._h = np.concatenate([self._h, h])
            last = self._h_start + len(self._h) - 1  # the last step whose output is in
            t1 = (last - L + 1) if not final else self._n_x
            if t1 > self._n_enc:
                out.append(self._h[self._n_enc + L - self._h_start: t1 + L - self._h_start])
        else:  # e < L: frame by frame, frame j - e from a copy of the state run over L - e repeats of x_j
            starts, xs = [], []
            for i in range(len(x)):
                h, self._state = self._step(x[i: i + 1], self._state)
                self._h = np.concatenate([self._h, h])
                self._x_last = x[i: i + 1]
                j = self._h_start + len(self._h) - 1
                if j - e >= self._n_enc + len(starts):
                    starts.append(self._state)
                    xs.append(x[i])
            if starts:  # every pending frame's continuation as one batch
                if self._lstm:
                    st = tuple(np.concatenate([s[k] for s in starts], 1) for k in range(2))
                else:
                    st = np.concatenate(starts, 1)
                seq = np.repeat(np.stack(xs)[:, None, :], L - e, 1)
                h, _ = rnn_steps(self._weights, self._lstm, np.ascontiguousarray(seq, np.float32), st)
                out.append(h[:, -1])
        h = np.concatenate(out) if out else np.zeros((0, self._h.shape[1]), np.float32)
        self._n_enc += len(h)
        drop = max(0, self._n_enc + L - 1) - self._h_start
        if drop > 256:
            self._h = self._h[drop:]
            self._h_start += drop
        return h

    def _heads(self, h: np.ndarray, final: bool) -> np.ndarray:
        m = self.model
        if not len(h) and not (final and self._mlpg is not None):
            return np.zeros((0, self.D))
        z = (h @ self._head_w + self._head_b).astype(np.float32) if len(h) else None
        if not self.mlpg_head:
            return (self._reg[0] + self._reg[1] * z).astype(np.float64)
        c = np.zeros((0, self.D))
        if z is not None:
            mean, prec = self._head_stats(torch.from_numpy(z))
            c = self._mlpg.push(mean.double().numpy(), prec.double().numpy())
        if final:
            c = np.concatenate([c, self._mlpg.flush()])
        return c

    def _run(self, f: StaticFrames, final: bool) -> np.ndarray:
        return self._heads(self._encode(self._inputs(f, final), final), final)

    def push(self, f: StaticFrames) -> np.ndarray:
        return self._run(f, False)

    def flush(self) -> np.ndarray:
        from torchlip.streaming.adapters import _EMPTY

        return self._run(_EMPTY, True)
