"""Run-time settings shared by every model kind's training and synthesis."""

from __future__ import annotations

import contextlib

import torch

__all__ = ["torch_threads"]


@contextlib.contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch intra-op threads (``n <= 0``: unchanged), restored afterwards.

    The recurrent encoders and the per-utterance solves here are small: one thread is as fast as two on an idle
    machine, and on a busy one a second OpenMP thread that waits for a core slows every operation down several-fold.
    """
    old = torch.get_num_threads()
    if n <= 0 or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
