"""Input checking for the HMM recursions of :mod:`torchlip.functional.hmm`, and the prepared chain of the tensor
recursion.

Shapes (see :mod:`torchlip.functional.hmm`): ``log_emissions (B, T, S)``, ``log_transitions`` ``(S, S)`` /
``(B, S, S)`` dense or ``(S, K)`` / ``(B, S, K)`` banded, ``log_initial`` and ``log_final`` ``(S,)`` / ``(B, S)``,
``lengths (B,)`` with ``1 <= L <= T``. Log probabilities may be ``-inf`` (an impossible event) but never NaN or
``+inf``. :func:`_prepare` turns checked inputs into a :class:`_Chain`: time-major emissions with padding
frames zeroed and every frame shifted by its maximum over states, the shifts summed into ``offset`` (added
back to ``log p(O)``).
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Sequence, Union

import torch
from torch import Tensor

__all__ = ["check_lengths"]

_NEG_INF = float("-inf")


def check_lengths(lengths: Union[None, Tensor, Sequence[int]], batch: int, frames: int, device=None) -> Tensor:
    """Validate ``lengths`` against a ``(batch, frames, ...)`` tensor; ``None`` means all ``frames``.

    Returns a ``(batch,)`` long tensor; raises ``ValueError`` for wrong shape, zero or too long lengths.
    """
    if lengths is None:
        return torch.full((batch,), frames, dtype=torch.long, device=device)
    lengths = torch.as_tensor(lengths, device=device)
    if lengths.dtype.is_floating_point or lengths.dtype == torch.bool or lengths.is_complex():
        raise ValueError(f"lengths: expected integers, got dtype {lengths.dtype}")
    if lengths.shape != (batch,):
        raise ValueError(f"lengths: expected shape ({batch},), got {tuple(lengths.shape)}")
    lengths = lengths.long()
    if batch and int(lengths.min()) < 1:
        raise ValueError(f"lengths: zero-length sequence (lengths must be >= 1, got min {int(lengths.min())})")
    if batch and int(lengths.max()) > frames:
        raise ValueError(f"lengths: {int(lengths.max())} exceeds the padded length {frames}")
    return lengths


def _check_finite_or_neg_inf(name: str, x: Tensor) -> None:
    total = x.detach().sum()  # NaN or +inf anywhere make the sum NaN or +inf (overflow: checked in full below)
    if bool(torch.isfinite(total)) or float(total) == _NEG_INF:
        return
    if torch.isnan(x).any():
        raise ValueError(f"{name}: contains NaN")
    if (x == float("inf")).any():
        raise ValueError(f"{name}: contains +inf (log probabilities must be <= 0 or finite)")


class _Chain(NamedTuple):
    emissions: Tensor  # (T, B, S) time-major, shifted by the per-frame max; padding frames 0
    initial: Tensor  # (B, S)
    final: Tensor  # (B, S)
    transitions: Tensor  # (B, S, S) dense or (B, S, K) banded (outgoing layout)
    lengths: Tensor  # (B,)
    mask: Optional[Tensor]  # (T, B, 1) bool, None when no padding
    banded: bool
    offset: Tensor  # (B,) sum over frames of the per-frame shifts (no gradient)


def _check_emissions(log_emissions) -> None:
    if not isinstance(log_emissions, Tensor):
        raise ValueError("log_emissions: expected a tensor of shape (B, T, S)")
    if log_emissions.dim() != 3:
        raise ValueError(f"log_emissions: expected shape (B, T, S), got {tuple(log_emissions.shape)}")
    if not log_emissions.dtype.is_floating_point:
        raise ValueError(f"log_emissions: expected a floating dtype, got {log_emissions.dtype}")
    B, T, S = log_emissions.shape
    if B == 0:
        raise ValueError("log_emissions: empty batch (B = 0)")
    if T == 0:
        raise ValueError("log_emissions: zero-length sequences (T = 0)")
    if S == 0:
        raise ValueError("log_emissions: no states (S = 0)")


def _check_vector(name, x, B, S, dtype, device, finite=True) -> Tensor:
    """``log_initial`` / ``log_final``: ``(S,)`` or ``(B, S)``, converted to ``dtype`` (not expanded); values
    checked unless ``finite=False``."""
    x = torch.as_tensor(x, device=device)
    if not x.dtype.is_floating_point:
        raise ValueError(f"{name}: expected a floating dtype, got {x.dtype}")
    x = x.to(dtype)
    if x.shape not in ((S,), (B, S)):
        raise ValueError(f"{name}: expected shape ({S},) or ({B}, {S}), got {tuple(x.shape)}")
    if finite:
        _check_finite_or_neg_inf(name, x)
    return x


def _check_transitions(log_transitions, B, S, dtype, device, banded, finite=True) -> Tensor:
    """``log_transitions`` in ``dtype``, ``(S, S)``/``(B, S, S)`` or, banded, ``(S, K)``/``(B, S, K)`` with the
    entries leaving the chain (``i + k >= S``) set to ``-inf`` (not expanded). With ``finite=False`` only the
    shape is checked (and nothing is masked)."""
    A = torch.as_tensor(log_transitions, device=device)
    if not A.dtype.is_floating_point:
        raise ValueError(f"log_transitions: expected a floating dtype, got {A.dtype}")
    A = A.to(dtype)
    if banded:
        if A.dim() not in (2, 3) or A.shape[-2] != S or (A.dim() == 3 and A.shape[0] != B) or A.shape[-1] < 1:
            raise ValueError(
                f"log_transitions: banded layout expects shape ({S}, K) or ({B}, {S}, K), got {tuple(A.shape)}"
            )
        K = A.shape[-1]
        # entries leaving the chain (i + k >= S) are not transitions
        if K > 1 and finite:
            inside = (torch.arange(S, device=device)[:, None] + torch.arange(K, device=device)[None, :]) < S
            A = torch.where(inside, A, A.new_full((), _NEG_INF))
    else:
        if A.dim() not in (2, 3) or A.shape[-2:] != (S, S) or (A.dim() == 3 and A.shape[0] != B):
            raise ValueError(
                f"log_transitions: dense layout expects shape ({S}, {S}) or ({B}, {S}, {S}), got {tuple(A.shape)}"
            )
    if finite:
        _check_finite_or_neg_inf("log_transitions", A)
    return A


def _prepare(log_emissions, log_transitions, log_initial, lengths, log_final, banded) -> _Chain:
    _check_emissions(log_emissions)
    B, T, S = log_emissions.shape
    dtype, device = log_emissions.dtype, log_emissions.device
    lengths = check_lengths(lengths, B, T, device)

    emissions = log_emissions
    mask = None
    if bool((lengths != T).any()):
        frame_mask = torch.arange(T, device=device)[None, :] < lengths[:, None]  # (B, T)
        emissions = torch.where(frame_mask[..., None], emissions, emissions.new_zeros(()))
        mask = frame_mask.t()[..., None]
    _check_finite_or_neg_inf("log_emissions", emissions)

    initial = _check_vector("log_initial", log_initial, B, S, dtype, device).expand(B, S)
    if log_final is None:
        final = emissions.new_zeros(B, S)
    else:
        final = _check_vector("log_final", log_final, B, S, dtype, device).expand(B, S)
    A = _check_transitions(log_transitions, B, S, dtype, device, banded)
    A = A.expand(B, *A.shape[-2:])
    # Shift every frame by its max over states: the recursions then work on values near 0, which keeps
    # float32 accurate on long sequences; the shifts (constants) are added back to log p(O).
    em = emissions.transpose(0, 1)
    with torch.no_grad():
        shift = em.amax(-1)  # (T, B)
        shift = torch.where(torch.isfinite(shift), shift, shift.new_zeros(()))
        offset = shift.to(torch.float64).sum(0).to(dtype)
    em = em - shift[..., None]
    return _Chain(em, initial, final, A, lengths, mask, banded, offset)
