"""Unit HMMs with HTK entry/exit states and composite sentence HMMs built from unit sequences.

An :class:`HMMSet` (HTK: the MMF) holds ``U`` left-to-right unit models; unit ``u`` has ``E_u`` emitting
states plus a non-emitting entry and exit state. Emitting states are numbered globally, ``0..N-1``
(``N = sum_u E_u``). Transitions are stored per state in the banded layout

* ``log_transitions (N, K)``: ``[g, k] = log a(i -> i + k)`` for the state ``g`` at position ``i`` of its unit,
  where position ``i + k == E_u`` is the exit state (``k = 0`` self-loop, ``1`` next, ``2`` skip, ...);
* ``log_entry (N,)``: ``log a(entry -> i)`` of the state's unit.

A composite sentence HMM joins unit ``u``'s exit to the entry of the next unit, so
``a(i -> j') = a_u(i -> exit) a_{u'}(entry -> j')``; it is a vector of global state ids plus banded transitions
*gathered* from the set (gradients and statistics flow back to the shared parameters).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import torch
from torch import Tensor, nn

__all__ = ["HMMSet", "Composite"]

_NEG_INF = float("-inf")


class Composite(NamedTuple):
    """A batch of composite sentence HMMs.

    ``states (B, S)``: global emitting-state ids (padding: 0); ``num_states (B,)``;
    ``log_transitions (B, S, K)`` banded; ``log_initial (B, S)``; ``log_final (B, S)`` (only the last unit's
    states may exit, so every unit of the sequence is traversed).
    """

    states: Tensor
    num_states: Tensor
    log_transitions: Tensor
    log_initial: Tensor
    log_final: Tensor


class HMMSet(nn.Module):
    """``U`` left-to-right unit HMMs with entry/exit states (see the module docstring for the layout).

    Args:
        num_states: emitting states per unit, ``(U,)``.
        max_skip: largest forward jump ``k - 1`` beyond "next" (0: self-loop + next; 1: also skip one state).
        entry_width: how many first states the entry state may reach (1: always the first state).
        self_loop: initial self-loop probability (the rest goes forward, evenly split).
        names: optional unit names, ``names[u]``.
    """

    def __init__(
        self,
        num_states: Sequence[int],
        *,
        max_skip: int = 0,
        entry_width: int = 1,
        self_loop: float = 0.6,
        names: Optional[Sequence[str]] = None,
        dtype=None,
        device=None,
    ):
        super().__init__()
        E = torch.as_tensor(list(num_states), dtype=torch.long, device=device)
        if E.dim() != 1 or E.numel() == 0:
            raise ValueError("num_states: expected a non-empty sequence of positive integers")
        if int(E.min()) < 1:
            raise ValueError(f"num_states: every unit needs >= 1 emitting state, got {E.tolist()}")
        if max_skip < 0 or entry_width < 1:
            raise ValueError(f"max_skip >= 0 and entry_width >= 1 required, got {max_skip}, {entry_width}")
        if not 0.0 < self_loop < 1.0:
            raise ValueError(f"self_loop: must be in (0, 1), got {self_loop}")
        if names is not None and len(names) != E.numel():
            raise ValueError(f"names: expected {E.numel()} names, got {len(names)}")
        self.names = list(names) if names is not None else None
        N = int(E.sum())
        K = max_skip + 2
        offsets = torch.cumsum(E, 0) - E
        unit = torch.repeat_interleave(torch.arange(E.numel(), device=device), E)
        pos = torch.arange(N, device=device) - offsets[unit]
        self.register_buffer("unit_num_states", E)
        self.register_buffer("unit_offset", offsets)
        self.register_buffer("state_unit", unit)
        self.register_buffer("state_position", pos)
        self.entry_width = int(entry_width)
        # structural mask: a(i -> i + k) exists iff i + k <= E_u; entry(i) iff i < entry_width
        k = torch.arange(K, device=device)
        allowed = (pos[:, None] + k[None, :]) <= E[unit][:, None]
        fwd = (1.0 - self_loop) / torch.clamp(allowed[:, 1:].sum(-1, keepdim=True), min=1)
        p = torch.cat([torch.full((N, 1), self_loop, dtype=torch.float64, device=device), fwd.expand(N, K - 1)], 1)
        p = torch.where(allowed, p.to(torch.float64), torch.zeros((), dtype=torch.float64))
        p = p / p.sum(-1, keepdim=True)
        dtype = dtype or torch.get_default_dtype()
        self.log_transitions = nn.Parameter(torch.log(p).to(dtype))
        entry_ok = pos < torch.clamp(torch.tensor(entry_width, device=device), max=E[unit])
        e = torch.where(entry_ok, 1.0, 0.0).to(torch.float64)
        e = e / torch.zeros(E.numel(), dtype=torch.float64, device=device).index_add_(0, unit, e)[unit]
        self.log_entry = nn.Parameter(torch.log(e).to(dtype))
        self.register_buffer("transition_mask", allowed)
        self.register_buffer("entry_mask", entry_ok)

    @property
    def num_units(self) -> int:
        return self.unit_num_states.numel()

    @property
    def num_states(self) -> int:
        return self.state_unit.numel()

    @property
    def band_width(self) -> int:
        return self.log_transitions.shape[-1]

    def check_units(self, units: Tensor, unit_lengths=None):
        """Validate ``units (B, L)`` (long ids) and ``unit_lengths (B,)``; returns both as long tensors."""
        units = torch.as_tensor(units, device=self.unit_offset.device)
        if units.dim() != 2 or units.dtype.is_floating_point or units.dtype == torch.bool:
            raise ValueError(f"units: expected an integer tensor of shape (B, L), got {tuple(units.shape)} {units.dtype}")
        B, L = units.shape
        if B == 0:
            raise ValueError("units: empty batch (B = 0)")
        if L == 0:
            raise ValueError("units: zero-length unit sequences (L = 0)")
        units = units.long()
        if unit_lengths is None:
            unit_lengths = torch.full((B,), L, dtype=torch.long, device=units.device)
        else:
            unit_lengths = torch.as_tensor(unit_lengths, device=units.device)
            if unit_lengths.shape != (B,) or unit_lengths.dtype.is_floating_point:
                raise ValueError(f"unit_lengths: expected integers of shape ({B},), got {tuple(unit_lengths.shape)}")
            unit_lengths = unit_lengths.long()
            if int(unit_lengths.min()) < 1 or int(unit_lengths.max()) > L:
                raise ValueError(f"unit_lengths: must be in [1, {L}], got {unit_lengths.tolist()}")
        inside = torch.arange(L, device=units.device)[None, :] < unit_lengths[:, None]
        used = units[inside]
        if int(used.min()) < 0 or int(used.max()) >= self.num_units:
            raise ValueError(f"units: ids must be in [0, {self.num_units}), got range [{int(used.min())}, {int(used.max())}]")
        return torch.where(inside, units, torch.zeros((), dtype=torch.long, device=units.device)), unit_lengths

    def composite(
        self,
        units: Tensor,
        unit_lengths: Optional[Tensor] = None,
        *,
        log_transitions: Optional[Tensor] = None,
        log_entry: Optional[Tensor] = None,
    ) -> Composite:
        """Composite sentence HMMs for ``units (B, L)`` (``unit_lengths (B,)``), vectorised over the batch.

        ``log_transitions (N, K)`` / ``log_entry (N,)`` default to this set's parameters (pass other tensors,
        e.g. leaves requiring grad, to map composite statistics back by a vector-Jacobian product).
        Banded width of the result: ``K + entry_width - 1``.
        """
        units, unit_lengths = self.check_units(units, unit_lengths)
        band = self.log_transitions if log_transitions is None else log_transitions
        entry = self.log_entry if log_entry is None else log_entry
        device = units.device
        B, L = units.shape
        K = band.shape[-1]
        Kc = K + self.entry_width - 1
        slot_ok = torch.arange(L, device=device)[None, :] < unit_lengths[:, None]
        E = torch.where(slot_ok, self.unit_num_states[units], torch.zeros((), dtype=torch.long, device=device))
        ends = torch.cumsum(E, 1)
        starts = ends - E
        total = ends[:, -1]
        S = int(total.max())
        p = torch.arange(S, device=device).expand(B, S).contiguous()
        valid = p < total[:, None]
        slot = torch.clamp(torch.searchsorted(ends, p, right=True), max=L - 1)
        unit = units.gather(1, slot)
        pos = p - starts.gather(1, slot)
        g = torch.where(valid, self.unit_offset[unit] + pos, torch.zeros((), dtype=torch.long, device=device))
        pos = torch.where(valid, pos, torch.zeros((), dtype=torch.long, device=device))
        x = self.unit_num_states[unit] - pos  # offset to the exit state
        nslot = torch.clamp(slot + 1, max=L - 1)
        has_next = (slot + 1) < unit_lengths[:, None]
        nunit = units.gather(1, nslot)
        noff = self.unit_offset[nunit]
        nE = self.unit_num_states[nunit]
        k = torch.arange(Kc, device=device)[None, None, :]
        x3, g3 = x[..., None], g[..., None]
        within = (k < x3) & (k < K)
        j = k - x3
        cross = (k >= x3) & (x3 < K) & (j < torch.clamp(nE[..., None], max=self.entry_width)) & has_next[..., None]
        val_within = band[g3.expand(B, S, Kc), torch.clamp(k, max=K - 1).expand(B, S, Kc)]
        exit_lp = band[g, torch.clamp(x, max=K - 1)]  # (B, S)
        val_cross = exit_lp[..., None] + entry[torch.clamp(noff[..., None] + j.clamp(min=0), max=self.num_states - 1)]
        neg = band.new_full((), _NEG_INF)
        ok = valid[..., None]
        W = torch.where(within & ok, val_within, torch.where(cross & ok, val_cross, neg))
        init = torch.where(valid & (slot == 0), entry[g], neg)
        last = slot == (unit_lengths[:, None] - 1)
        final = torch.where(valid & last & (x < K), exit_lp, neg)
        return Composite(g, total, W, init, final)

    @torch.no_grad()
    def set_transitions(self, probabilities: Tensor, entry: Optional[Tensor] = None) -> None:
        """Set ``a(i -> i+k)`` from probabilities ``(N, K)`` (and entry ``(N,)``); disallowed entries must be 0."""
        P = torch.as_tensor(probabilities, dtype=torch.float64, device=self.log_transitions.device)
        if P.shape != self.log_transitions.shape:
            raise ValueError(f"probabilities: expected shape {tuple(self.log_transitions.shape)}, got {tuple(P.shape)}")
        if (P < 0).any() or ((P > 0) & ~self.transition_mask).any():
            raise ValueError("probabilities: negative, or non-zero where the topology has no transition")
        self.log_transitions.copy_(torch.log(P).to(self.log_transitions.dtype))
        if entry is not None:
            e = torch.as_tensor(entry, dtype=torch.float64, device=self.log_entry.device)
            if e.shape != self.log_entry.shape or (e < 0).any() or ((e > 0) & ~self.entry_mask).any():
                raise ValueError("entry: wrong shape, negative, or non-zero outside entry_width")
            self.log_entry.copy_(torch.log(e).to(self.log_entry.dtype))

    # -- HTK transition matrices ----------------------------------------------------------------

    @classmethod
    def from_htk(cls, matrices: Sequence[Tensor], *, names: Optional[Sequence[str]] = None, dtype=None, device=None,
                 atol: float = 1e-6) -> "HMMSet":
        """Build from HTK ``<TransP>`` matrices, one ``(E+2, E+2)`` per unit (row 0: entry, last row: exit).

        Each must be left-to-right (no backward transitions), without an entry->exit (tee) transition, and
        rows ``0..E`` must sum to 1. The band width and entry width are the largest used by any unit.
        """
        if len(matrices) == 0:
            raise ValueError("matrices: expected at least one transition matrix")
        mats = []
        for u, m in enumerate(matrices):
            m = torch.as_tensor(m, dtype=torch.float64)
            if m.dim() != 2 or m.shape[0] != m.shape[1] or m.shape[0] < 3:
                raise ValueError(f"matrices[{u}]: expected a square (E+2, E+2) matrix with E >= 1, got {tuple(m.shape)}")
            if not torch.isfinite(m).all() or (m < 0).any():
                raise ValueError(f"matrices[{u}]: probabilities must be finite and >= 0")
            if m[0, -1] != 0:
                raise ValueError(f"matrices[{u}]: entry->exit (tee) transitions are not supported")
            if (torch.tril(m, -1) != 0).any() or m[0, 0] != 0:
                raise ValueError(f"matrices[{u}]: not left-to-right (non-zero below the diagonal or entry self-loop)")
            if (m[-1] != 0).any():
                raise ValueError(f"matrices[{u}]: the exit row must be zero")
            if ((m[:-1].sum(-1) - 1).abs() > atol).any():
                raise ValueError(f"matrices[{u}]: rows 0..E must sum to 1")
            mats.append(m)
        E = [m.shape[0] - 2 for m in mats]
        skip, width = 0, 1
        for m in mats:
            nz = torch.nonzero(m[1:-1] > 0)  # (row i, column j) in emitting-row coordinates: i -> j - 1
            if nz.numel():
                skip = max(skip, int((nz[:, 1] - 1 - nz[:, 0]).max()) - 1)
            width = max(width, int(torch.nonzero(m[0] > 0).max()))
        hs = cls(E, max_skip=skip, entry_width=width, names=names, dtype=dtype, device=device)
        K = hs.band_width
        P = torch.zeros(hs.num_states, K, dtype=torch.float64)
        e = torch.zeros(hs.num_states, dtype=torch.float64)
        for u, m in enumerate(mats):
            off, n = int(hs.unit_offset[u]), E[u]
            e[off : off + n] = m[0, 1 : n + 1]
            for k in range(K):
                i = torch.arange(max(0, n + 1 - k))
                i = i[i < n]
                P[off + i, k] = m[i + 1, i + 1 + k]
        hs.set_transitions(P.to(hs.log_transitions.device), e.to(hs.log_entry.device))
        return hs

    def to_htk(self, unit: int) -> Tensor:
        """The ``(E+2, E+2)`` HTK ``<TransP>`` matrix of ``unit`` (float64 probabilities)."""
        if not 0 <= unit < self.num_units:
            raise ValueError(f"unit: must be in [0, {self.num_units}), got {unit}")
        n, off = int(self.unit_num_states[unit]), int(self.unit_offset[unit])
        m = torch.zeros(n + 2, n + 2, dtype=torch.float64)
        P = self.log_transitions.detach().double().exp().cpu()
        m[0, 1 : n + 1] = self.log_entry.detach().double().exp().cpu()[off : off + n]
        for k in range(self.band_width):
            i = torch.arange(n)
            ok = i + k <= n
            m[i[ok] + 1, i[ok] + 1 + k] = P[off + i[ok], k]
        return m
