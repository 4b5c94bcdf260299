"""A Python client of ``torchlip serve``: send audio, read the frames, measure their delay.

    import asyncio, soundfile
    from torchlip.serve.client import send_audio

    x, rate = soundfile.read("speech.wav", dtype="float32")
    r = asyncio.run(send_audio("ws://127.0.0.1:8765/ws", x, rate, paced=True))
    r.ready["latency"], r.frames[0]["trajectory"], r.delays()

Built on the ``websockets`` client; the protocol is :mod:`torchlip.serve.protocol`.
"""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from torchlip.serve.protocol import PROTOCOL, OUTPUTS, float_to_pcm

__all__ = ["ClientResult", "send_audio"]


@dataclass
class ClientResult:
    """One stream as a client saw it: the server's ``ready`` message, the ``frames`` (messages, in order), each
    frame's ``arrival`` (s after the first block was due), the ``end`` message, the close ``code``, and the
    audio's ``seconds``."""

    ready: dict
    frames: list
    arrival: np.ndarray
    end: dict
    code: Optional[int]
    seconds: float

    def delays(self) -> np.ndarray:
        """Each live frame's delay (s): arrival less its audio time. With ``paced`` sending the audio at ``t`` was
        sent at ``t`` (plus the block's wait); the frames of the final flush (the last ``latency`` s) are left
        out."""
        t = np.array([f["time"] for f in self.frames])
        live = t + self.ready["latency"] < self.seconds
        return self.arrival[live] - t[live]


async def send_audio(url: str, samples, sample_rate: int, block: float = 0.02, paced: bool = True,
                     outputs: Sequence[str] = OUTPUTS, token: Optional[str] = None,
                     on_progress: Optional[Callable[[int], None]] = None, timeout: float = 120.0) -> ClientResult:
    """Stream ``samples (n,)`` (floats in [-1, 1] at ``sample_rate``) to the server at ``url`` in ``block``-second
    blocks, block ``k`` sent when the clock reaches its end (``paced``) or as fast as the server takes them;
    then ``end``, and every frame until the server closes. ``on_progress(samples_sent)`` after each block.

    No keepalive pings: a client sending faster than real time is held back by the server, which then reads
    (and answers) nothing until synthesis catches up; the server's idle timeout stands in for them."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    x = np.asarray(samples, dtype=np.float32).reshape(-1)
    hello = {"type": "hello", "protocol": PROTOCOL, "sample_rate": int(sample_rate), "outputs": list(outputs)}
    if token is not None:
        hello["token"] = token
    async with connect(url, max_size=None, ping_interval=None) as ws:
        await ws.send(json.dumps(hello))
        ready = json.loads(await ws.recv())
        if ready.get("type") != "ready":
            raise RuntimeError(f"{url}: expected the ready message, got {ready}")
        frames, arrival = [], []
        t0 = time.monotonic()

        async def read():
            async for m in ws:
                msg = json.loads(m)
                if msg["type"] == "end":
                    return msg
                frames.append(msg)
                arrival.append(time.monotonic() - t0)
            raise RuntimeError(f"{url}: closed before the end message ({ws.close_code} {ws.close_reason})")

        reader = asyncio.create_task(read())
        n = max(1, int(round(block * sample_rate)))
        for k in range(0, len(x), n):
            if paced:
                await asyncio.sleep(max(0.0, t0 + (k + n) / sample_rate - time.monotonic()))
            await ws.send(float_to_pcm(x[k:k + n]))
            if on_progress is not None:
                on_progress(k + n)
        await ws.send(json.dumps({"type": "end"}))
        end = await asyncio.wait_for(reader, timeout)
        try:
            await asyncio.wait_for(ws.recv(), timeout)
        except ConnectionClosed:
            pass
    return ClientResult(ready, frames, np.array(arrival), end, ws.close_code, len(x) / sample_rate)
