"""The library's ``reduce`` hook over ``torch.distributed``: summing accumulators in place over processes.

Distributed training (HERest ``-p``: parallel accumulators) gives each process a share of the data and a
hook ``reduce(tensors)`` that sums a list of tensors in place over the processes, so that every process
ends with the same totals (a process without data passes zeros). :data:`Reduce` is the hook's type and
:func:`all_reduce` the hook for ``torch.distributed``: one float64 all-reduce of all the tensors
concatenated, written back in each tensor's own shape and dtype.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import Tensor

__all__ = ["Reduce", "all_reduce"]

Reduce = Callable[[Sequence[Tensor]], None]
"""``reduce(tensors)``: sum every tensor of the list in place over the processes (see the module docstring)."""


def all_reduce(tensors: Sequence[Tensor], group=None) -> None:
    """Sum ``tensors`` in place over the processes of ``group`` (``torch.distributed``, e.g. gloo).

    One float64 all-reduce of all of them concatenated; the ``reduce`` hook of distributed training is
    ``functools.partial(all_reduce, group=group)``.
    """
    import torch.distributed as dist

    if not dist.is_available() or not dist.is_initialized():
        raise ValueError("group: torch.distributed is not initialised")
    ts = list(tensors)
    if not ts:
        return
    flat = torch.cat([t.reshape(-1).to(torch.float64) for t in ts])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM, group=group)
    i = 0
    for t in ts:
        n = t.numel()
        t.copy_(flat[i : i + n].reshape(t.shape).to(t.dtype))
        i += n
