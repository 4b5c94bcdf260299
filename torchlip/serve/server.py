"""``torchlip serve``: live lip sync over WebSocket (asyncio and the ``websockets`` library), and its web page.

One HTTP port serves both: ``GET /`` the page in :mod:`torchlip.serve` ``static/`` (microphone or a file in,
a mouth animated live), ``GET /status`` a JSON line (streams running, capacity), and ``ws://HOST:PORT/ws``
the streams (protocol: :mod:`torchlip.serve.protocol`). Each stream runs three tasks on the event loop:

* a receiver, reading PCM blocks into a bounded queue (when synthesis falls behind, it stops reading, and TCP
  slows the client down: memory stays bounded);
* a worker, handing the queued audio (coalesced into one block) to the backend (:mod:`torchlip.serve.backends`:
  ``workers`` worker processes for a model folder, or threads), so synthesis never runs on the loop and one
  stream cannot stall the others; a push is at most 0.1 s of audio (smaller messages are joined up to that
  when synthesis is behind, bigger ones split), so a client's 2 s message does not hold a worker from its
  other streams;
* a sender, writing frame messages from a bounded queue (``send_queue`` seconds of frames) into a socket
  whose kernel buffer is kept small; a client that stops reading fills it and is closed with
  :attr:`Close.TOO_SLOW` instead of growing the server's memory.

Capacity: at most ``max_streams`` streams at once (default :func:`default_max_streams`); a connection past it
is closed at once with :attr:`Close.BUSY` ("try again later"), so the running streams keep their pace. Every
stream's end is one log line (logger ``torchlip.serve``) with its close code and reason.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence
from urllib.parse import urlsplit

from torchlip.serve.protocol import (MAX_RATE, MIN_RATE, Close, ProtocolError, parse_control, parse_hello,
                                     ready_message)
from torchlip.serve.session import available_outputs, output_names, warm_up

__all__ = ["ServeConfig", "LipServer", "default_max_streams", "warm_up", "STATIC"]

log = logging.getLogger("torchlip.serve")
STATIC = Path(__file__).with_name("static")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css"}
_END = object()
LOOPBACK = ("127.0.0.1", "localhost", "::1")


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def default_max_streams(cores: Optional[int] = None) -> int:
    """Four streams per usable core: a stream costs about a tenth of a core (``benchmarks/bench_stream.py``),
    so four per core leave headroom for the event loop, the JSON and bursts (``docs/serving.md``)."""
    return 4 * (cores or usable_cores())


@dataclass
class ServeConfig:
    """Settings of a :class:`LipServer` (the ``torchlip serve`` options).

    ``token``: a secret every hello must carry (``None``: none asked); ``max_streams``: concurrent streams
    (``None``: :func:`default_max_streams`); ``workers``: synthesis threads or worker processes (``None``: the
    usable cores);
    ``max_message_bytes``: the largest message accepted (a bigger one closes with 1009); ``send_queue``:
    seconds of frames queued for a client before it counts as not reading; ``input_queue``: PCM messages
    queued before the server stops reading a client; ``hello_timeout``: seconds to wait for the hello;
    ``idle_timeout``: seconds a stream may send nothing before it counts as gone (instead of keepalive pings,
    which a client sending faster than real time could not have answered while the server holds its audio back);
    ``socket_buffer``: the kernel send buffer of a stream's socket (bytes); ``allow_origins``: origins of pages
    besides the server's own that may open streams (a browser sends ``Origin``; other clients do not)."""

    host: str = "127.0.0.1"
    port: int = 8765
    token: Optional[str] = None
    max_streams: Optional[int] = None
    workers: Optional[int] = None
    max_message_bytes: int = 65536
    send_queue: float = 2.0
    input_queue: int = 64
    hello_timeout: float = 10.0
    idle_timeout: float = 30.0
    socket_buffer: int = 65536
    close_timeout: float = 2.0
    allow_origins: Sequence[str] = ()

    def __post_init__(self):
        if self.max_streams is None:
            self.max_streams = default_max_streams()
        if self.workers is None:
            self.workers = usable_cores()
        for name in ("max_streams", "workers", "max_message_bytes", "input_queue", "socket_buffer"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("send_queue", "hello_timeout", "idle_timeout", "close_timeout"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


class _Stats:
    def __init__(self, sid: int):
        self.sid = sid
        self.t0 = time.monotonic()
        self.samples = 0
        self.frames = 0
        self.rate = 0


def _closed(e) -> tuple:
    """``(code, reason)`` of a ``ConnectionClosed``: the side that closed first; 1006 with no close frame."""
    if e.rcvd is not None and (e.sent is None or e.rcvd_then_sent):
        return e.rcvd.code, f"client closed the stream mid-stream (its code {e.rcvd.code})"
    if e.sent is not None:
        return e.sent.code, e.sent.reason or "closed"
    return int(Close.ABNORMAL), "client disconnected without a close frame"


class LipServer:
    """The live lip-sync server.

    ``stream_factory(sample_rate) -> stream``: a new streaming synthesizer for one stream (``torchlip.stream``'s
    interface), run in ``config.workers`` threads (:class:`~torchlip.serve.backends.ThreadBackend`); or
    ``backend``: where the streams run (:meth:`for_model` of a model folder uses worker processes,
    :class:`~torchlip.serve.backends.ProcessBackend`). ``outputs``: what the server computes (default
    :func:`available_outputs`). Run it with :meth:`serve_forever` (the CLI) or :meth:`start` / :meth:`stop`
    (a background thread: embedding, tests)."""

    def __init__(self, stream_factory: Optional[Callable] = None, config: Optional[ServeConfig] = None,
                 outputs: Optional[Sequence[str]] = None, backend=None):
        from torchlip.serve.backends import ThreadBackend

        self.config = config or ServeConfig()
        if (stream_factory is None) == (backend is None):
            raise ValueError("give a stream_factory or a backend")
        self.backend = backend or ThreadBackend(stream_factory, self.config.workers)
        self.outputs = tuple(outputs) if outputs is not None else available_outputs()
        self.arkit_names, self.viseme_names = output_names()
        self.active = 0
        self.port: Optional[int] = None
        self._ids = itertools.count(1)
        self._thread: Optional[threading.Thread] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._stop: Optional[asyncio.Event] = None

    @classmethod
    def for_model(cls, model, lookahead: float = 0.1, config: Optional[ServeConfig] = None,
                  processes: Optional[bool] = None, **kw) -> "LipServer":
        """A server of ``model`` (a loaded synthesizer or a model folder): each stream is
        ``torchlip.stream(model, sample_rate=..., lookahead=lookahead)``. The model is loaded and one stream is
        opened and warmed up here (:func:`warm_up`), so a model that cannot stream fails now, not at the first
        client, and the first client does not wait for the kernels to compile. ``processes``: run the streams in
        ``config.workers`` worker processes, each loading the folder (default: for a folder, when there is more
        than one worker), else in threads of this process."""
        from torchlip.streaming import stream

        config = config or ServeConfig()
        folder = isinstance(model, (str, os.PathLike))
        if folder:
            from torchlip.synthesis import LipSynthesizer

            path, model = os.fspath(model), LipSynthesizer.load(model)
        warm_up(stream(model, sample_rate=16000, lookahead=lookahead))
        if processes is None:
            processes = folder and config.workers > 1
        if processes:
            if not folder:
                raise ValueError("processes=True needs the model's folder (each worker loads it)")
            from torchlip.serve.backends import ProcessBackend

            return cls(config=config, backend=ProcessBackend(path, lookahead, config.workers), **kw)
        return cls(lambda rate: stream(model, sample_rate=rate, lookahead=lookahead), config, **kw)

    # --- running -------------------------------------------------------------------------------------------

    async def run(self, on_ready: Optional[Callable[[], None]] = None) -> None:
        """Serve until :meth:`stop` (or cancellation); ``on_ready()`` once the port is bound (:attr:`port`)."""
        from websockets.asyncio.server import serve

        c = self.config
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(self._handler, c.host, c.port, process_request=self._http, max_size=c.max_message_bytes,
                         close_timeout=c.close_timeout, ping_interval=None, logger=logging.getLogger("torchlip.serve.websockets")) as srv:
            self.port = srv.sockets[0].getsockname()[1]
            if on_ready is not None:
                on_ready()
            await self._stop.wait()

    def serve_forever(self, on_ready: Optional[Callable[[], None]] = None) -> None:
        try:
            asyncio.run(self.run(on_ready))
        finally:
            self.backend.shutdown()

    def start(self, timeout: float = 30.0) -> int:
        """Run in a daemon thread; returns the bound port (``port=0`` in the config picks a free one)."""
        ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self.run(ready.set)), name="torchlip-serve",
                                        daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise RuntimeError(f"the server did not start on {self.config.host}:{self.config.port}")
        return self.port

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=30)
        self.backend.shutdown()

    # --- HTTP: the page, /status, and the origin check of /ws ------------------------------------------------

    def _http(self, connection, request):
        path = urlsplit(request.path).path
        if path == "/ws":
            origin = request.headers.get("Origin")
            if origin is not None and not self._origin_ok(origin, request.headers.get("Host", "")):
                log.warning("refused a WebSocket from origin %s (not this server's page; see --allow-origin)", origin)
                return connection.respond(403, f"origin {origin} may not open streams here\n")
            return None
        if path == "/status":
            body = json.dumps({"streams": self.active, "max_streams": self.config.max_streams,
                               "outputs": list(self.outputs), "token": self.config.token is not None})
            return self._file_response(connection, body.encode(), "application/json")
        name = "index.html" if path == "/" else path.lstrip("/")
        f = STATIC / name
        if "/" in name or name.startswith(".") or not f.is_file() or f.suffix not in _TYPES:
            return connection.respond(404, "not found\n")
        return self._file_response(connection, f.read_bytes(), _TYPES[f.suffix])

    def _origin_ok(self, origin: str, host: str) -> bool:
        return urlsplit(origin).netloc == host or origin in self.config.allow_origins

    @staticmethod
    def _file_response(connection, body: bytes, mime: str):
        r = connection.respond(200, "")
        r.body = body
        for key, value in (("Content-Type", mime), ("Content-Length", str(len(body))), ("Cache-Control", "no-store")):
            if key in r.headers:  # websockets' Headers is a multi-dict: assigning adds a second value
                del r.headers[key]
            r.headers[key] = value
        return r

    # --- one stream ------------------------------------------------------------------------------------------

    async def _handler(self, ws) -> None:
        sid = next(self._ids)
        peer = ":".join(str(p) for p in (ws.remote_address or ("?",))[:2])
        st = _Stats(sid)
        if self.active >= self.config.max_streams:
            reason = f"server full: {self.active} of {self.config.max_streams} streams running; try again later"
            self._log(sid, peer, st, int(Close.BUSY), reason)
            await ws.close(int(Close.BUSY), reason)
            return
        self.active += 1
        try:
            sock = ws.transport.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.config.socket_buffer)
            code, reason = await self._stream(ws, st)
        except ProtocolError as e:
            code, reason = e.code, e.reason
        except Exception as e:  # ConnectionClosed and anything unforeseen
            from websockets.exceptions import ConnectionClosed

            if not isinstance(e, ConnectionClosed):
                log.exception("stream %d: internal error", sid)
                code, reason = int(Close.INTERNAL), f"internal error: {type(e).__name__}"
            else:
                code, reason = _closed(e)
        finally:
            self.active -= 1
        self._log(sid, peer, st, code, reason)
        from websockets.protocol import State

        if ws.state is State.OPEN:
            await ws.close(code, reason)

    def _log(self, sid, peer, st: _Stats, code: int, reason: str) -> None:
        audio = st.samples / st.rate if st.rate else 0.0
        level = logging.INFO if code in (Close.NORMAL, Close.GOING_AWAY) else logging.WARNING
        log.log(level, "stream %d from %s: closed %d (%s) after %.2f s of audio, %d frames, %.2f s",
                sid, peer, code, reason, audio, st.frames, time.monotonic() - st.t0)

    async def _stream(self, ws, st: _Stats) -> tuple:
        c = self.config
        try:
            first = await asyncio.wait_for(ws.recv(), c.hello_timeout)
        except TimeoutError:
            raise ProtocolError(Close.IDLE, f"no hello within {c.hello_timeout:g} s") from None
        hello = parse_hello(first, self.outputs, c.token, (MIN_RATE, MAX_RATE))
        handle, info = await self.backend.open(st.sid, hello)
        try:
            return await self._frames(ws, st, hello, handle, info)
        finally:
            await self.backend.close(handle)

    async def _frames(self, ws, st: _Stats, hello, handle, info) -> tuple:
        c = self.config
        loop = asyncio.get_running_loop()
        st.rate = hello.sample_rate
        await ws.send(ready_message(hello, info.frame_rate, info.latency, info.names, info.calibration,
                                    self.arkit_names, self.viseme_names, c.max_message_bytes))
        limit = max(1, int(round(c.send_queue * info.frame_rate)))
        inq: asyncio.Queue = asyncio.Queue(maxsize=c.input_queue)
        outq: asyncio.Queue = asyncio.Queue()
        chunk = 2 * max(1, int(hello.sample_rate * 0.1))  # bytes of one push: 0.1 s of audio

        async def receive():
            while True:
                try:
                    msg = await asyncio.wait_for(ws.recv(), c.idle_timeout)
                except TimeoutError:
                    raise ProtocolError(Close.IDLE, f"no audio for {c.idle_timeout:g} s") from None
                if isinstance(msg, str):
                    parse_control(msg)
                    await inq.put(_END)
                    return "end"
                if len(msg) % 2:
                    raise ProtocolError(Close.MALFORMED, f"a PCM block of {len(msg)} bytes: 16-bit samples need an "
                                                         "even count")
                await inq.put(msg)

        async def work():
            while True:
                items = [await inq.get()]
                size = len(items[0]) if items[0] is not _END else 0
                while not inq.empty() and items[-1] is not _END and size < chunk:  # coalesce up to 0.1 s
                    items.append(inq.get_nowait())
                    size += len(items[-1]) if items[-1] is not _END else 0
                end = items[-1] is _END
                data = b"".join(i for i in items if i is not _END)
                msgs = []
                for k in range(0, len(data), chunk):  # a big message in 0.1 s pushes: the worker's other
                    msgs += await self.backend.push(handle, data[k:k + chunk])  # streams get their turns
                if end:
                    msgs += await self.backend.finish(handle)
                st.samples += len(data) // 2
                st.frames += len(msgs) - int(end)
                for m in msgs:
                    outq.put_nowait(m)
                # bounded: past `limit` frames waiting, the client has `send_queue` s to read them down, else it
                # is not reading (meanwhile no audio is taken in: its sender is slowed down by TCP)
                deadline = loop.time() + c.send_queue
                while outq.qsize() > limit:
                    if loop.time() > deadline:
                        raise ProtocolError(Close.TOO_SLOW, f"client is not reading: {outq.qsize()} frames "
                                                            f"waiting over {c.send_queue:g} s")
                    await asyncio.sleep(0.01)
                if end:
                    outq.put_nowait(None)
                    return

        async def send():
            while (m := await outq.get()) is not None:
                await ws.send(m)

        tasks = {asyncio.create_task(f()): f.__name__ for f in (receive, work, send)}
        try:
            pending = set(tasks)
            while pending:
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                for t in done:
                    if t.exception() is not None:
                        raise t.exception()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        return int(Close.NORMAL), f"stream ended: {st.frames} frames"
