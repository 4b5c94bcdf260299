"""The library's ``reduce`` hook over ``torch.distributed``, and the process group of ``torchrun`` training.

Distributed training (HERest ``-p``: parallel accumulators) gives each process a share of the data and a
hook ``reduce(tensors)`` that sums a list of tensors in place over the processes, so that every process
ends with the same totals (a process without data passes zeros). :data:`Reduce` is the hook's type and
:func:`all_reduce` the hook for ``torch.distributed``: one float64 all-reduce of all the tensors
concatenated, written back in each tensor's own shape and dtype.

The rest is what every kind's trainer needs under ``torchrun`` (the PyTorch conventions: ``RANK``,
``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT`` from the environment, rank 0 for I/O):

* :func:`init_from_env` joins the process group (gloo) and fails within ``TORCHLIP_RENDEZVOUS_TIMEOUT``
  seconds (default 120), naming the address, when the other processes cannot be reached;
* :func:`rank`, :func:`world`, :func:`is_main`, :func:`barrier` (no-ops in one process);
* :func:`block` (this process's contiguous share of a list, balanced by a size), :func:`broadcast_object`;
* :func:`share_features` computes the features of every utterance once over all processes (each process its
  share into the :class:`~torchlip.corpus.FeatureCache`, then a barrier; the cache folder must be one folder
  that every process sees, e.g. on shared storage across machines).
"""

from __future__ import annotations

import contextlib
import datetime
import os
from typing import Callable, List, Sequence

import torch
from torch import Tensor

__all__ = ["Reduce", "all_reduce", "RendezvousError", "init_from_env", "group", "rank", "world", "is_main",
           "barrier", "block", "broadcast_object", "share_features", "rendezvous_timeout", "reduce_hook", "alone"]

_ALONE = [0]  # > 0: inside alone(): this process trains by itself although a group exists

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


# --------------------------------------------------------------------------------------------- process group


class RendezvousError(RuntimeError):
    """The processes of a ``torchrun`` job could not reach each other (the message names the address)."""


def rendezvous_timeout() -> float:
    """Seconds a process waits for the others when joining the group: ``TORCHLIP_RENDEZVOUS_TIMEOUT`` (120)."""
    try:
        return max(1.0, float(os.environ.get("TORCHLIP_RENDEZVOUS_TIMEOUT", "120")))
    except ValueError:
        return 120.0


def init_from_env(backend: str = "gloo"):
    """Join the process group that the environment describes (``torchrun`` sets ``RANK``, ``WORLD_SIZE``,
    ``MASTER_ADDR``, ``MASTER_PORT``); returns ``torch.distributed``, or ``None`` in one process.

    The store (the group's meeting point at ``MASTER_ADDR:MASTER_PORT``: ``torchrun``'s own, or one that rank 0
    serves) must be reached within :func:`rendezvous_timeout` seconds, else :class:`RendezvousError` naming
    the address; the collectives afterwards keep torch's default timeout (30 min: rank 0 may score the model
    while the others wait for it)."""
    if world() <= 1:
        return None
    import torch.distributed as dist

    if dist.is_initialized():
        return dist
    r, w = rank(), world()
    addr = os.environ.get("MASTER_ADDR", "127.0.0.1")
    port = os.environ.get("MASTER_PORT", "29500")
    wait = rendezvous_timeout()
    agent = os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True"  # torchrun's agent serves the store
    if r != 0 or agent:  # a client: wait for the store's address to answer (plain sockets: one clear error)
        _wait_for(addr, int(port), wait, r, w)
    try:
        store = dist.TCPStore(addr, int(port), w, is_master=(r == 0 and not agent),
                              timeout=datetime.timedelta(seconds=wait), multi_tenant=True)
        dist.init_process_group(backend, store=store, rank=r, world_size=w)
    except (RuntimeError, ValueError) as e:  # DistStoreError and friends are RuntimeErrors
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RendezvousError(f"process {r} of {w}: could not reach the other processes at {addr}:{port} within "
                              f"{wait:.0f} s ({first[:200]}); check MASTER_ADDR/MASTER_PORT (torchrun "
                              "--rdzv-endpoint) and that every node was started (TORCHLIP_RENDEZVOUS_TIMEOUT "
                              "sets the wait)") from None
    return dist


def _wait_for(addr: str, port: int, wait: float, r: int, w: int) -> None:
    import socket
    import time

    deadline = time.monotonic() + wait
    last = None
    while True:
        try:
            with socket.create_connection((addr, port), timeout=min(5.0, wait)):
                return
        except OSError as e:
            last = e
        if time.monotonic() >= deadline:
            break
        time.sleep(0.2)
    raise RendezvousError(f"process {r} of {w}: could not reach the other processes at {addr}:{port} within "
                          f"{wait:.0f} s ({last.strerror or last}); check MASTER_ADDR/MASTER_PORT (torchrun "
                          "--rdzv-endpoint) and that every node was started (TORCHLIP_RENDEZVOUS_TIMEOUT sets the "
                          "wait)")


def group():
    """``torch.distributed`` when a process group is initialised (and not inside :func:`alone`), else ``None``."""
    import torch.distributed as dist

    if _ALONE[0]:
        return None
    return dist if dist.is_available() and dist.is_initialized() else None


@contextlib.contextmanager
def alone():
    """Within the block this process trains by itself: :func:`group` is ``None``, :func:`rank` 0 and
    :func:`world` 1 (an ensemble under ``torchrun`` gives each process whole member models to train)."""
    _ALONE[0] += 1
    try:
        yield
    finally:
        _ALONE[0] -= 1


def rank() -> int:
    """This process's rank (the group's, else ``RANK``, else 0)."""
    d = group()
    if d is not None:
        return d.get_rank()
    if _ALONE[0]:
        return 0
    try:
        return int(os.environ.get("RANK", "0"))
    except ValueError:
        return 0


def world() -> int:
    """The number of processes (the group's, else ``WORLD_SIZE``, else 1)."""
    d = group()
    if d is not None:
        return d.get_world_size()
    if _ALONE[0]:
        return 1
    try:
        return max(1, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError:
        return 1


def is_main() -> bool:
    """Rank 0: the process that logs and writes checkpoints and models."""
    return rank() == 0


def barrier() -> None:
    """Wait for every process (nothing in one process)."""
    d = group()
    if d is not None:
        d.barrier()


def reduce_hook():
    """:func:`all_reduce` when a process group is initialised, else ``None`` (one process: nothing to sum)."""
    return all_reduce if group() is not None else None


def block(sizes: Sequence[float], part: int, parts: int) -> range:
    """The contiguous indices of ``sizes`` that part ``part`` of ``parts`` takes: the list is cut where the
    running total of ``sizes`` crosses ``k / parts`` of the whole, so every part has about the same total
    (frames, say) and the parts in rank order are the list in order. Every part gets at least one index when
    there are at least ``parts`` of them."""
    if not 0 <= part < parts:
        raise ValueError(f"part: expected 0 <= part < {parts}, got {part}")
    total = float(sum(sizes))
    cuts = [0]
    run, i = 0.0, 0
    for k in range(1, parts):
        target = total * k / parts
        while i < len(sizes) and run + 0.5 * float(sizes[i]) < target:
            run += float(sizes[i])
            i += 1
        if len(sizes) >= parts:  # leave one for every part before and after this cut
            i = min(max(i, cuts[-1] + 1), len(sizes) - (parts - k))
            run = float(sum(sizes[:i]))
        cuts.append(i)
    cuts.append(len(sizes))
    return range(cuts[part], cuts[part + 1])


def broadcast_object(obj, src: int = 0):
    """``obj`` of rank ``src`` on every process (``torch.distributed.broadcast_object_list``); ``obj`` itself in
    one process. For small control values (decisions, file lists), not for models."""
    d = group()
    if d is None:
        return obj
    box = [obj]
    d.broadcast_object_list(box, src=src)
    return box[0]


def share_features(cfg, log: Callable[[str], None] = print) -> None:
    """Compute the features of the config's training and test utterances once over all the processes: every
    process computes its share (every ``world``-th utterance) into the feature cache, then all wait for each
    other; afterwards every process reads any utterance from the cache. Nothing to do in one process.
    Errors are left for the screening that follows (which names every unusable utterance once)."""
    if world() <= 1:
        return
    from torchlip.corpus.cache import FeatureCache
    from torchlip.corpus.readers import open_corpora

    try:
        corpus = open_corpora(cfg.corpus.roots or [cfg.corpus.root], cfg.corpus.layout or None)
        train, test = corpus.split(cfg.corpus.test_glob) if cfg.corpus.test_glob else (corpus, corpus.select([]))
        if cfg.corpus.max_utterances > 0:
            train = train[: cfg.corpus.max_utterances]
        utts: List = list(train) + list(test)
        cache = FeatureCache(cfg.features.cache, cfg.features.feature_config())
    except Exception:  # noqa: BLE001 - the trainer opens the corpus again and names the problem
        utts, cache = [], None
    for u in utts[rank():: world()]:
        try:
            if not cache.path(u).exists():
                cache.get(u)
        except Exception:  # noqa: BLE001 - screened (and named) by the trainer, in one pass over every utterance
            pass
    barrier()
    counts = torch.tensor([float(cache.misses if cache is not None else 0)])
    all_reduce([counts])
    if is_main() and counts.item():
        log(f"features: {int(counts.item())} of {len(utts)} utterances computed, each by one of {world()} processes")
