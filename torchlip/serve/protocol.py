"""The wire protocol of ``torchlip serve``: one WebSocket per stream, JSON text messages and binary PCM.

Version ``torchlip.live/1``. A client opens ``ws://HOST:PORT/ws`` and the conversation is::

    client → {"type": "hello", "protocol": "torchlip.live/1", "sample_rate": 16000,
              "outputs": ["trajectory", "arkit", "visemes"], "token": "..."}       # token: when the server has one
    server → {"type": "ready", "protocol": "torchlip.live/1", "sample_rate": 16000, "frame_rate": 100.0,
              "latency": 0.105, "names": ["opening", "width"], "calibration": {...},
              "outputs": [...], "arkit_names": [...52], "viseme_names": [...15], "max_message_bytes": 65536}
    client → binary messages: mono 16-bit signed little-endian PCM at the hello's rate, any block size
             (an even number of bytes, at most max_message_bytes)
    server → {"type": "frame", "index": 0, "time": 0.0, "trajectory": [..D], "arkit": [..52], "visemes": [..15]}
             one message per lip frame, as soon as it is final: indices 0, 1, 2, ... without gaps, ``time`` the
             frame's centre in seconds of the stream's audio (sample 0 is time 0)
    client → {"type": "end"}                    # no more audio: the server flushes the last frames
    server → ... the last frames, then {"type": "end", "frames": N}, then closes with 1000

``trajectory`` holds the model's lip features (``names``, mm; ``calibration`` is the model's
``lip_calibration``: per feature its ``closed``/``rest``/``open`` values); ``arkit`` the 52 ARKit blendshape
weights in [0, 1] (``arkit_names``, :mod:`torchlip.animation.blendshapes`); ``visemes`` the 15 viseme weights
(``viseme_names``, :mod:`torchlip.animation.visemes`). Only the outputs the hello asks for are sent; values are
rounded to 4 decimals.

The server sends no keepalive pings: a stream that sends nothing for the server's idle timeout (30 s by
default) is closed with :attr:`Close.IDLE`; a client that sends audio faster than real time is slowed down
by TCP (the server stops reading while synthesis catches up), so it should not rely on its own pings either.

Every way a stream ends has a close code (:class:`Close`) and a reason, and the server logs one line for it.
This module is the pure part: parsing and checking messages, encoding frames; :mod:`torchlip.serve.server`
runs the connections.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Optional, Sequence

import numpy as np

__all__ = ["PROTOCOL", "OUTPUTS", "Close", "ProtocolError", "Hello", "parse_hello", "parse_control",
           "pcm_to_float", "float_to_pcm", "ready_message", "frame_messages", "end_message", "MIN_RATE", "MAX_RATE"]

PROTOCOL = "torchlip.live/1"
OUTPUTS = ("trajectory", "arkit", "visemes")
MIN_RATE, MAX_RATE = 8000, 48000


class Close(IntEnum):
    """The close codes of a stream (1xxx: RFC 6455; 4xxx: this protocol's own)."""

    NORMAL = 1000          # the client sent "end"; every frame was sent
    GOING_AWAY = 1001      # the server is shutting down
    ABNORMAL = 1006        # (observed, never sent) the client went away without a close frame
    TOO_BIG = 1009         # a message over max_message_bytes
    INTERNAL = 1011        # synthesis failed on the server
    BUSY = 1013            # "try again later": the server already runs its maximum number of streams
    MALFORMED = 4000       # not JSON, not an object, an unknown type, PCM before the hello, odd-length PCM
    BAD_HELLO = 4001       # wrong protocol, sample rate or outputs
    IDLE = 4002            # no hello within the hello timeout, or no message within the idle timeout
    FORBIDDEN = 4003       # missing or wrong token
    TOO_SLOW = 4008        # the client does not read its frames: the bounded send queue is full


class ProtocolError(Exception):
    """A message that ends the stream: ``code`` (:class:`Close`) and ``reason`` (at most 123 UTF-8 bytes, the
    WebSocket limit of a close reason)."""

    def __init__(self, code: int, reason: str):
        self.code = int(code)
        self.reason = _short(reason)
        super().__init__(f"{self.code}: {self.reason}")


def _short(text: str, limit: int = 123) -> str:
    raw = text.encode("utf-8")
    if len(raw) <= limit:
        return text
    return raw[: limit - 3].decode("utf-8", "ignore") + "..."


@dataclass(frozen=True)
class Hello:
    """A checked hello: the client's ``sample_rate`` (Hz) and the ``outputs`` it wants (in :data:`OUTPUTS`)."""

    sample_rate: int
    outputs: tuple


def _json_object(text) -> dict:
    if not isinstance(text, str):
        raise ProtocolError(Close.MALFORMED, "expected a JSON text message (the hello) before any audio")
    try:
        msg = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        raise ProtocolError(Close.MALFORMED, "malformed JSON") from None
    if not isinstance(msg, dict):
        raise ProtocolError(Close.MALFORMED, "a message must be a JSON object")
    return msg


def parse_hello(text, available: Sequence[str] = OUTPUTS, token: Optional[str] = None,
                rates: tuple = (MIN_RATE, MAX_RATE)) -> Hello:
    """Check the first message of a stream; :class:`ProtocolError` says what is wrong.

    ``available``: the outputs this server can compute; ``token``: the server's token (``None``: none asked);
    ``rates``: the accepted ``[min, max]`` sample rate, integral Hz."""
    import hmac

    msg = _json_object(text)
    if msg.get("type") != "hello":
        raise ProtocolError(Close.MALFORMED, f"the first message must be a hello, got type {msg.get('type')!r}")
    if token is not None:
        given = msg.get("token")
        if not isinstance(given, str) or not hmac.compare_digest(given.encode(), token.encode()):
            raise ProtocolError(Close.FORBIDDEN, "missing or wrong token")
    proto = msg.get("protocol", PROTOCOL)
    if proto != PROTOCOL:
        raise ProtocolError(Close.BAD_HELLO, f"protocol {proto!r} is not {PROTOCOL}")
    rate = msg.get("sample_rate")
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate != int(rate):
        raise ProtocolError(Close.BAD_HELLO, f"sample_rate must be an integer number of Hz, got {rate!r}")
    if not rates[0] <= rate <= rates[1]:
        raise ProtocolError(Close.BAD_HELLO, f"sample rate {int(rate)} Hz is outside {rates[0]}-{rates[1]} Hz")
    outputs = msg.get("outputs", ["trajectory"])
    if (not isinstance(outputs, list) or not outputs or not all(isinstance(o, str) for o in outputs)
            or len(set(outputs)) != len(outputs)):
        raise ProtocolError(Close.BAD_HELLO, "outputs must be a non-empty list of distinct names")
    unknown = [o for o in outputs if o not in available]
    if unknown:
        raise ProtocolError(Close.BAD_HELLO, f"outputs {unknown} not available; this server gives {list(available)}")
    return Hello(int(rate), tuple(outputs))


def parse_control(text) -> str:
    """A text message after the hello: only ``{"type": "end"}``; returns ``"end"``."""
    msg = _json_object(text)
    if msg.get("type") != "end":
        raise ProtocolError(Close.MALFORMED, f"unknown message type {msg.get('type')!r} (expected 'end' or PCM)")
    return "end"


def pcm_to_float(data) -> np.ndarray:
    """Binary 16-bit little-endian PCM → ``(n,) float32`` in [-1, 1) (``x / 32768``)."""
    if len(data) % 2:
        raise ProtocolError(Close.MALFORMED, f"a PCM block of {len(data)} bytes: 16-bit samples need an even count")
    return np.frombuffer(data, dtype="<i2").astype(np.float32) / np.float32(32768.0)


def float_to_pcm(x) -> bytes:
    """``(n,)`` floats in [-1, 1] → 16-bit little-endian PCM (clipped, rounded): what a client sends."""
    x = np.clip(np.asarray(x, dtype=np.float64) * 32768.0, -32768, 32767)
    return np.rint(x).astype("<i2").tobytes()


def ready_message(hello: Hello, frame_rate: float, latency: float, names: Sequence[str], calibration: dict,
                  arkit_names: Sequence[str] = (), viseme_names: Sequence[str] = (),
                  max_message_bytes: int = 0) -> str:
    """The server's answer to a good hello (see the module docstring)."""
    msg = {"type": "ready", "protocol": PROTOCOL, "sample_rate": hello.sample_rate, "frame_rate": float(frame_rate),
           "latency": float(latency), "names": list(names), "calibration": calibration or {},
           "outputs": list(hello.outputs), "max_message_bytes": int(max_message_bytes)}
    if "arkit" in hello.outputs:
        msg["arkit_names"] = list(arkit_names)
    if "visemes" in hello.outputs:
        msg["viseme_names"] = list(viseme_names)
    return json.dumps(msg)


def _rows(a) -> list:
    a = np.asarray(a, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ValueError("non-finite values in a frame")
    return np.round(a, 4).tolist()


def frame_messages(start: int, times, outputs: dict) -> list:
    """One ``frame`` message per row: ``start`` the first frame's index, ``times (n,)`` seconds, ``outputs``
    name → ``(n, K)`` array (the hello's outputs). A non-finite value raises ``ValueError`` (never sent)."""
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    cols = {k: _rows(v) for k, v in outputs.items()}
    for k, v in cols.items():
        if len(v) != len(times):
            raise ValueError(f"output {k!r} has {len(v)} rows for {len(times)} frames")
    out = []
    for i, t in enumerate(times.tolist()):
        msg = {"type": "frame", "index": int(start) + i, "time": round(t, 6)}
        for k, v in cols.items():
            msg[k] = v[i]
        out.append(json.dumps(msg))
    return out


def end_message(frames: int) -> str:
    return json.dumps({"type": "end", "frames": int(frames)})

