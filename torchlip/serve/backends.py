"""Where a server's streams are synthesised: threads of the server's process, or worker processes.

Both give the server the same four coroutines: ``open(sid, hello) -> (handle, StreamInfo)``,
``push(handle, pcm) -> messages``, ``finish(handle) -> messages``, ``close(handle)``; none runs synthesis on
the event loop.

* :class:`ThreadBackend`: a thread pool over a stream factory (any object with ``torchlip.stream``'s interface).
  Synthesis holds the GIL for much of its time (small tensor operations), so the threads of one process share
  about one core between them.
* :class:`ProcessBackend`: ``processes`` worker processes (``spawn``), each loading the model folder once and
  holding its streams' state; a stream stays on the worker that opened it (the least loaded one), and each
  worker's requests go through one pipe in order. This is what lets a server use every core.

Errors come back as :class:`~torchlip.serve.protocol.ProtocolError` (a worker that dies ends its streams with
1011).
"""

from __future__ import annotations

import asyncio
import multiprocessing
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

from torchlip.serve.protocol import Close, Hello, ProtocolError
from torchlip.serve.session import LiveSession

__all__ = ["StreamInfo", "ThreadBackend", "ProcessBackend"]


@dataclass(frozen=True)
class StreamInfo:
    """What the ``ready`` message tells of a new stream."""

    frame_rate: float
    latency: float
    names: tuple
    calibration: dict


def _info(session: LiveSession) -> StreamInfo:
    return StreamInfo(session.frame_rate, float(session.stream.latency), session.names, session.calibration)


def _open_session(factory, hello: Hello) -> LiveSession:
    try:
        return LiveSession(factory(hello.sample_rate), hello)
    except ValueError as e:  # a rate or setting the stream refuses
        raise ProtocolError(Close.BAD_HELLO, str(e)) from None


class ThreadBackend:
    """Streams in a pool of ``workers`` threads; ``factory(sample_rate)`` makes a stream."""

    def __init__(self, factory: Callable, workers: int):
        self.factory = factory
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="torchlip-serve")

    async def _run(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)

    async def open(self, sid: int, hello: Hello):
        session = await self._run(_open_session, self.factory, hello)
        return session, _info(session)

    async def push(self, handle: LiveSession, data: bytes) -> list:
        return await self._run(handle.push_pcm, data)

    async def finish(self, handle: LiveSession) -> list:
        return await self._run(handle.finish)

    async def close(self, handle) -> None:
        return None

    def shutdown(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)


def _worker(conn, model_dir: str, lookahead) -> None:
    """A worker process: load the model, warm it up, then serve ``(op, sid, arg)`` requests until the pipe closes."""
    import torch

    from torchlip.serve.session import warm_up
    from torchlip.streaming import stream
    from torchlip.synthesis import LipSynthesizer

    torch.set_num_threads(1)
    try:
        synth = LipSynthesizer.load(model_dir)
        warm_up(stream(synth, sample_rate=16000, lookahead=lookahead))
    except Exception as e:  # noqa: BLE001 - reported to the server, which refuses to start
        conn.send(("error", (int(Close.INTERNAL), f"{model_dir}: {e}")))
        return
    conn.send(("ok", None))
    sessions = {}
    while True:
        try:
            op, sid, arg = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if op == "open":
                sessions[sid] = s = _open_session(lambda rate: stream(synth, sample_rate=rate, lookahead=lookahead),
                                                  arg)
                result = _info(s)
            elif op == "push":
                result = sessions[sid].push_pcm(arg)
            elif op == "finish":
                result = sessions.pop(sid).finish()
            else:  # close
                sessions.pop(sid, None)
                result = None
            conn.send(("ok", result))
        except ProtocolError as e:
            sessions.pop(sid, None)
            conn.send(("error", (e.code, e.reason)))
        except Exception as e:  # noqa: BLE001 - one stream's failure, not the worker's
            sessions.pop(sid, None)
            conn.send(("error", (int(Close.INTERNAL), f"synthesis failed: {type(e).__name__}: {e}")))


class _Worker:
    def __init__(self, ctx, model_dir: str, lookahead):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(child, model_dir, lookahead), daemon=True,
                                name="torchlip-serve-worker")
        self.proc.start()
        child.close()
        self.io = ThreadPoolExecutor(max_workers=1)  # one request at a time on this worker's pipe
        self.streams = 0

    def call(self, op, sid, arg=None):
        try:
            self.conn.send((op, sid, arg))
            status, result = self.conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            raise ProtocolError(Close.INTERNAL, f"the synthesis worker (pid {self.proc.pid}) died") from None
        if status == "error":
            raise ProtocolError(*result)
        return result


class ProcessBackend:
    """Streams in ``processes`` worker processes, each with its own copy of the model in ``model_dir``."""

    def __init__(self, model_dir: str, lookahead, processes: int):
        ctx = multiprocessing.get_context("spawn")
        self.workers = [_Worker(ctx, str(model_dir), lookahead) for _ in range(processes)]
        for w in self.workers:  # each loads and warms up; a failure stops the server from starting
            status, result = w.conn.recv()
            if status == "error":
                self.shutdown()
                raise RuntimeError(result[1])

    async def _call(self, w: _Worker, op, sid, arg=None):
        return await asyncio.get_running_loop().run_in_executor(w.io, w.call, op, sid, arg)

    async def open(self, sid: int, hello: Hello):
        w = min(self.workers, key=lambda w: w.streams)
        w.streams += 1
        try:
            info = await self._call(w, "open", sid, hello)
        except BaseException:
            w.streams -= 1
            raise
        return (w, sid), info

    async def push(self, handle, data: bytes) -> list:
        return await self._call(handle[0], "push", handle[1], data)

    async def finish(self, handle) -> list:
        return await self._call(handle[0], "finish", handle[1])

    async def close(self, handle) -> None:
        w, sid = handle
        w.streams -= 1
        try:
            await self._call(w, "close", sid)
        except ProtocolError:
            pass

    def shutdown(self) -> None:
        for w in self.workers:
            w.conn.close()
            w.io.shutdown(wait=False, cancel_futures=True)
        for w in self.workers:
            w.proc.join(timeout=5)
            if w.proc.is_alive():
                w.proc.terminate()
