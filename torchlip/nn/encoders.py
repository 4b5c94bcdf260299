"""Sequence encoders of the neural lip model: a bidirectional GRU/LSTM over padded batches, a unidirectional
GRU/LSTM with a bounded lookahead (:class:`DelayedRecurrentEncoder`, the one that streams) and a small
conformer (convolution-augmented transformer), each ``(B, T, input_dim) -> (B, T, out_dim)``."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchlip.nn.functional import length_mask

__all__ = ["reverse_padded", "extend_last", "RecurrentEncoder", "DelayedRecurrentEncoder", "ConformerEncoder",
           "sinusoidal_positions"]


def reverse_padded(x: Tensor, lengths: Tensor) -> Tensor:
    """Reverse each sequence of ``x (B, T, F)`` within its length: ``out[b, t] = x[b, L_b - 1 - t]`` for
    ``t < L_b``; padding frames stay where they are. The map is its own inverse."""
    B, T = x.shape[:2]
    t = torch.arange(T, device=x.device)[None, :]
    L = lengths.to(x.device)[:, None]
    idx = torch.where(t < L, L - 1 - t, t)
    return x.gather(1, idx[..., None].expand_as(x))


def extend_last(x: Tensor, lengths: Tensor, extra: int) -> Tensor:
    """``x (B, T, F)`` → ``(B, T + extra, F)``: each sequence followed by ``extra`` copies of its last valid
    frame, ``out[b, t] = x[b, min(t, L_b - 1)]`` for ``t < L_b + extra`` (zero after)."""
    B, T, F = x.shape
    t = torch.arange(T + extra, device=x.device)[None, :]
    L = lengths.to(x.device)[:, None]
    idx = torch.minimum(t, (L - 1).clamp_min(0)).clamp_max(T - 1)
    out = x.gather(1, idx[..., None].expand(B, T + extra, F))
    return out.masked_fill((t >= L + extra)[..., None], 0.0)


class DelayedRecurrentEncoder(nn.Module):
    """Unidirectional GRU/LSTM with ``lookahead`` frames of future input: ``(B, T, F), lengths → (B, T, H)``.

    The stacked RNN reads ``x_0 … x_{T-1}`` followed by ``lookahead`` copies of the last frame
    (:func:`extend_last`, as the feature windows treat the end of an utterance), and the output of frame ``t``
    is its top layer's state after step ``t + L``: ``out_t = h_{t+L}``, a function of ``x_0 … x_{t+L}`` only.
    So a stream can give frame ``t`` once frame ``t + L`` is in, carrying the RNN's state from block to block
    (:mod:`torchlip.streaming.neural`). Padding follows the valid frames and cannot reach them.
    """

    def __init__(self, in_dim: int, hidden: int, layers: int, dropout: float, kind: str = "lstm", lookahead: int = 0):
        super().__init__()
        rnn = {"gru": nn.GRU, "lstm": nn.LSTM}[kind]
        self.rnn = rnn(in_dim, hidden, num_layers=layers, dropout=dropout if layers > 1 else 0.0, batch_first=True)
        self.lookahead = int(lookahead)
        self.out_dim = hidden

    def forward(self, x: Tensor, lengths: Tensor) -> Tensor:
        L, T = self.lookahead, x.shape[1]
        h, _ = self.rnn(extend_last(x, lengths, L) if L else x)
        pad = ~length_mask(lengths.to(x.device), T)[..., None]
        return h[:, L: L + T].masked_fill(pad, 0.0)


class RecurrentEncoder(nn.Module):
    """Bidirectional GRU/LSTM: ``(B, T, F), lengths (B,) → (B, T, 2H)`` (zero at padding frames).

    Each layer runs a forward and a backward unidirectional RNN on the padded batch, the backward one on the
    sequences reversed within their lengths (:func:`reverse_padded`), so padding only ever follows the valid
    frames and cannot reach them: the output of an utterance does not depend on what it is batched with.
    (The fused padded kernels are several times faster on CPU than packed sequences.)
    """

    def __init__(self, in_dim: int, hidden: int, layers: int, dropout: float, kind: str = "gru"):
        super().__init__()
        rnn = {"gru": nn.GRU, "lstm": nn.LSTM}[kind]
        dims = [in_dim] + [2 * hidden] * (layers - 1)
        self.fwd = nn.ModuleList(rnn(d, hidden, batch_first=True) for d in dims)
        self.bwd = nn.ModuleList(rnn(d, hidden, batch_first=True) for d in dims)
        self.drop = nn.Dropout(dropout)
        self.out_dim = 2 * hidden

    def forward(self, x: Tensor, lengths: Tensor) -> Tensor:
        pad = ~length_mask(lengths.to(x.device), x.shape[1])[..., None]
        h = x
        for i, (f, b) in enumerate(zip(self.fwd, self.bwd)):
            if i:
                h = self.drop(h)
            hf, _ = f(h)
            hb, _ = b(reverse_padded(h, lengths))
            h = torch.cat([hf, reverse_padded(hb, lengths)], dim=-1).masked_fill(pad, 0.0)
        return h


def sinusoidal_positions(T: int, d: int, device=None, dtype=torch.float32) -> Tensor:
    """``(T, d)`` sinusoidal position codes (Vaswani et al. 2017)."""
    pos = torch.arange(T, device=device, dtype=torch.float32)[:, None]
    i = torch.arange(0, d, 2, device=device, dtype=torch.float32)
    ang = pos * torch.exp(-math.log(10000.0) * i / d)
    pe = torch.zeros(T, d, device=device)
    pe[:, 0::2] = torch.sin(ang)
    pe[:, 1::2] = torch.cos(ang[:, : d // 2])
    return pe.to(dtype)


class _FeedForward(nn.Module):
    def __init__(self, d: int, mult: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, mult * d), nn.SiLU(), nn.Dropout(dropout),
                                 nn.Linear(mult * d, d), nn.Dropout(dropout))

    def forward(self, x):
        return self.net(x)


class _ConvModule(nn.Module):
    """Pointwise conv + GLU → depthwise conv (padding frames zeroed first) → LayerNorm → SiLU → pointwise."""

    def __init__(self, d: int, kernel: int, dropout: float):
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.pw1 = nn.Linear(d, 2 * d)
        self.dw = nn.Conv1d(d, d, kernel, padding=kernel // 2, groups=d)
        self.norm2 = nn.LayerNorm(d)
        self.pw2 = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, pad: Tensor) -> Tensor:
        h = nn.functional.glu(self.pw1(self.norm(x)), dim=-1)
        h = h.masked_fill(pad[..., None], 0.0)
        h = self.dw(h.transpose(1, 2)).transpose(1, 2)
        return self.drop(self.pw2(nn.functional.silu(self.norm2(h))))


class _ConformerBlock(nn.Module):
    """``x + ½FF → + MHSA → + Conv → + ½FF → LayerNorm`` (Gulati et al. 2020), with a key padding mask."""

    def __init__(self, d: int, heads: int, kernel: int, ff: int, dropout: float):
        super().__init__()
        self.ff1 = _FeedForward(d, ff, dropout)
        self.att_norm = nn.LayerNorm(d)
        self.att = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.att_drop = nn.Dropout(dropout)
        self.conv = _ConvModule(d, kernel, dropout)
        self.ff2 = _FeedForward(d, ff, dropout)
        self.norm = nn.LayerNorm(d)

    def forward(self, x: Tensor, pad: Tensor) -> Tensor:
        x = x + 0.5 * self.ff1(x)
        h = self.att_norm(x)
        h, _ = self.att(h, h, h, key_padding_mask=pad, need_weights=False)
        x = x + self.att_drop(h)
        x = x + self.conv(x, pad)
        x = x + 0.5 * self.ff2(x)
        return self.norm(x)


class ConformerEncoder(nn.Module):
    """Small conformer: ``(B, T, F), lengths → (B, T, d)``; linear input projection + sinusoidal positions."""

    def __init__(self, in_dim: int, d: int, layers: int, heads: int, kernel: int, ff: int, dropout: float):
        super().__init__()
        self.proj = nn.Linear(in_dim, d)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(_ConformerBlock(d, heads, kernel, ff, dropout) for _ in range(layers))
        self.out_dim = d

    def forward(self, x: Tensor, lengths: Tensor) -> Tensor:
        B, T, _ = x.shape
        pad = ~length_mask(lengths.to(x.device), T)
        h = self.drop(self.proj(x) + sinusoidal_positions(T, self.out_dim, x.device, x.dtype))
        for blk in self.blocks:
            h = blk(h, pad)
        return h.masked_fill(pad[..., None], 0.0)
