"""One live stream's synchronous work: PCM bytes in, encoded JSON frame messages out.

A :class:`LiveSession` wraps a streaming synthesizer (``torchlip.stream(...)``: ``push(samples) ->
StreamFrames``, ``flush()``, ``latency``, ``frame_rate``, ``names``, ``calibration``) and adds what the
protocol asks for: decoding the PCM, the ARKit blendshape and viseme weights of each new frame (frame-local
functions of the trajectory, :mod:`torchlip.animation.blendshapes` and :mod:`torchlip.animation.visemes`) and
the JSON encoding (:func:`torchlip.serve.protocol.frame_messages`). The server runs :meth:`LiveSession.push_pcm`
in a worker thread, so none of this runs on its event loop.
"""

from __future__ import annotations

import importlib
from typing import Callable, Optional

import numpy as np

from torchlip.serve.protocol import Close, Hello, ProtocolError, end_message, frame_messages, pcm_to_float

__all__ = ["LiveSession", "available_outputs", "output_names"]


def _optional(module: str, *names):
    try:
        mod = importlib.import_module(module)
    except ImportError:
        return None
    try:
        return tuple(getattr(mod, n) for n in names)
    except AttributeError:
        return None


def _arkit():
    return _optional("torchlip.animation.blendshapes", "ARKIT_NAMES", "arkit_weights")


def _visemes():
    return _optional("torchlip.animation.visemes", "VISEMES", "viseme_weights")


def available_outputs() -> tuple:
    """The outputs this installation computes: ``trajectory``, and ``arkit`` / ``visemes`` where their modules
    are present."""
    return ("trajectory",) + (("arkit",) if _arkit() else ()) + (("visemes",) if _visemes() else ())


def output_names() -> tuple:
    """``(arkit_names, viseme_names)`` (empty tuples where absent)."""
    a, v = _arkit(), _visemes()
    return (tuple(a[0]) if a else (), tuple(v[0]) if v else ())


def _array(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


class LiveSession:
    """The synchronous half of one stream (not thread-safe: one call at a time, which the server guarantees).

    ``stream``: a streaming synthesizer; ``hello``: the checked hello (its outputs are computed)."""

    def __init__(self, stream, hello: Hello):
        self.stream = stream
        self.hello = hello
        self.names = tuple(stream.names)
        self.calibration = dict(getattr(stream, "calibration", None) or {})
        self.frame_rate = float(stream.frame_rate)
        self.frames = 0          # frames sent so far (the next frame's index)
        self.samples = 0         # samples received so far
        self._arkit: Optional[Callable] = None
        self._visemes: Optional[Callable] = None
        if "arkit" in hello.outputs:
            self._arkit = _arkit()[1]
        if "visemes" in hello.outputs:
            self._visemes = _visemes()[1]

    def push_pcm(self, data: bytes) -> list:
        """Decode a PCM block, push it, return the encoded messages of the frames that became final."""
        x = pcm_to_float(data)
        self.samples += len(x)
        if len(x) == 0:
            return []
        return self._encode(self._call(self.stream.push, x))

    def finish(self) -> list:
        """Flush the stream: the last frames' messages, then the ``end`` message."""
        return self._encode(self._call(self.stream.flush)) + [end_message(self.frames)]

    def _call(self, fn, *args):
        try:
            return fn(*args)
        except (ValueError, RuntimeError) as e:
            raise ProtocolError(Close.INTERNAL, f"synthesis failed: {e}") from e

    def _encode(self, f) -> list:
        traj = _array(f.trajectory)
        n = traj.shape[0] if traj.ndim == 2 else 0
        if n == 0:
            return []
        start = int(f.start)
        if start != self.frames:  # the stream's own contract; a gap would be a lost frame
            raise ProtocolError(Close.INTERNAL, f"the stream gave frame {start} after {self.frames - 1}")
        outputs = {}
        if "trajectory" in self.hello.outputs:
            outputs["trajectory"] = traj
        if self._arkit is not None or self._visemes is not None:
            import torch

            t = torch.as_tensor(traj, dtype=torch.float32)
            if self._arkit is not None:
                outputs["arkit"] = _array(self._arkit(t, self.names, self.calibration))
            if self._visemes is not None:
                outputs["visemes"] = _array(self._visemes(t, self.names, self.frame_rate, self.calibration))
        try:
            msgs = frame_messages(start, _array(f.times), outputs)
        except ValueError as e:
            raise ProtocolError(Close.INTERNAL, f"synthesis failed: {e}") from None
        self.frames += n
        return msgs
