"""One live stream's synchronous work: PCM bytes in, encoded JSON frame messages out.

A :class:`LiveSession` wraps a streaming synthesizer (``torchlip.stream(...)``: ``push(samples) ->
StreamFrames``, ``flush()``, ``latency``, ``frame_rate``, ``names``, ``calibration``) and adds what the
protocol asks for: decoding the PCM, the ARKit blendshape and viseme weights of each new frame (frame-local
functions of the trajectory, :mod:`torchlip.animation.blendshapes` and :mod:`torchlip.animation.visemes`) and
the JSON encoding (:func:`torchlip.serve.protocol.frame_messages`). The server runs :meth:`LiveSession.push_pcm`
in a worker thread, so none of this runs on its event loop.
"""

from __future__ import annotations

import functools
import importlib
import json
from typing import Callable, Optional

import numpy as np

from torchlip.serve.protocol import Close, Hello, ProtocolError, end_message, frame_messages, pcm_to_float

__all__ = ["LiveSession", "available_outputs", "output_names", "warm_up"]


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


@functools.lru_cache(maxsize=16)
def _weights(names: tuple, calibration_json: str, frame_rate: float, arkit: bool, visemes: bool):
    """``(T, D) tensor -> {"arkit": (T, 52), "visemes": (T, 15)}`` for one model's names and calibration.

    Both mappings are frame-local chains of small tensor operations, which a live stream calls on one or two
    frames at a time: traced once (TorchScript) they cost about a third of the eager calls (0.55 against
    1.5 ms per push on the 2-core sandbox). The trace is checked against the eager functions on 1, 2 and 7
    frames; where it differs (or cannot be made) the eager functions are used."""
    import json
    import warnings

    import torch

    cal = json.loads(calibration_json)
    fns = {}
    if arkit:
        fns["arkit"] = lambda t, f=_arkit()[1]: f(t, names, cal)
    if visemes:
        fns["visemes"] = lambda t, f=_visemes()[1]: f(t, names, frame_rate, cal)
    keys = tuple(fns)

    def eager(t):
        return tuple(fns[k](t) for k in keys)

    g = torch.Generator().manual_seed(0)
    probes = []
    for n in (1, 2, 7):  # values about the calibrated range: closed, open and between
        lo = torch.tensor([float((cal.get(m) or {}).get("closed", 0.0)) for m in names])
        hi = torch.tensor([float((cal.get(m) or {}).get("open", 20.0)) for m in names])
        probes.append(lo + (hi - lo) * (torch.rand(n, len(names), generator=g) * 1.4 - 0.2))
    fast = eager
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            traced = torch.jit.trace(eager, probes[1], check_trace=False)
            if all(torch.allclose(a, b, atol=1e-6) for p in probes for a, b in zip(traced(p), eager(p))):
                fast = traced
    except Exception:  # noqa: BLE001 - a mapping that does not trace runs eagerly
        fast = eager

    def run(t):
        with torch.no_grad():
            return dict(zip(keys, fast(t)))

    return run


def _array(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def warm_up(stream) -> None:
    """Push half a second of quiet noise through a throwaway stream in 20 ms blocks, as live clients send it,
    and flush it: the first pushes compile the kernels (one to a few seconds), which would otherwise hold up
    the first client's first frames."""
    x = np.random.default_rng(0).normal(0, 0.01, int(stream.sample_rate) // 2).astype(np.float32)
    n = max(1, int(stream.sample_rate) // 50)
    for k in range(0, len(x), n):
        stream.push(x[k:k + n])
    stream.flush()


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
        self._weights: Optional[Callable] = None
        if "arkit" in hello.outputs or "visemes" in hello.outputs:
            self._weights = _weights(self.names, json.dumps(self.calibration, sort_keys=True), self.frame_rate,
                                     "arkit" in hello.outputs, "visemes" in hello.outputs)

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
        if self._weights is not None:
            import torch

            for k, v in self._weights(torch.as_tensor(traj, dtype=torch.float32)).items():
                outputs[k] = _array(v)
        try:
            msgs = frame_messages(start, _array(f.times), outputs)
        except ValueError as e:
            raise ProtocolError(Close.INTERNAL, f"synthesis failed: {e}") from None
        self.frames += n
        return msgs
