"""``torchlip live``: a speech file (in simulated real time) or the microphone through the streaming synthesizer,
and the latency it gives.

The *frame delay* of a frame centred at audio time ``t`` is the wall-clock time from the moment the sample at
``t`` was captured to the moment the frame came out of ``push``: the stream's algorithmic latency, plus the
wait for the end of the block that holds ``t + latency``, plus the compute. :func:`simulate` replays a file
in blocks of ``block`` seconds, block ``k`` becoming available at ``(k + 1) · block`` s after the start
(really waiting, or on a virtual clock with ``realtime=False``: ``now = max(now, available) + compute``).
Frames that only the final ``flush`` gives (the last ``latency`` s of the file) are counted apart: they have
no live delay.
"""

from __future__ import annotations

import math
import queue
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

__all__ = ["LiveReport", "simulate", "run_microphone", "MicrophoneUnavailable", "percentiles"]


class MicrophoneUnavailable(RuntimeError):
    """``--mic`` without the ``sounddevice`` package or its PortAudio library."""


def percentiles(x) -> tuple:
    """``(p50, p95, max)`` of ``x`` (NaNs when empty)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return (math.nan,) * 3
    return float(np.percentile(x, 50)), float(np.percentile(x, 95)), float(x.max())


@dataclass
class LiveReport:
    """What a live run measured: ``delays (n,)`` s per frame given by ``push``; ``compute (k,)`` s per pushed
    block; ``trajectory (T, D)`` all frames (``names``, ``frame_rate``); ``flushed`` frames given by the flush;
    ``audio_seconds``; ``latency`` (the stream's algorithmic latency, s); ``block`` (s)."""

    delays: np.ndarray
    compute: np.ndarray
    trajectory: np.ndarray
    names: tuple
    frame_rate: float
    latency: float
    block: float
    audio_seconds: float
    flushed: int = 0
    gaps: list = field(default_factory=list)

    def lines(self) -> list:
        d50, d95, dmax = (1000 * v for v in percentiles(self.delays))
        c50, c95, cmax = (1000 * v for v in percentiles(self.compute))
        rtf = float(self.compute.sum()) / self.audio_seconds if self.audio_seconds else math.nan
        return [
            f"{self.trajectory.shape[0]} frames at {self.frame_rate:g} fps from {self.audio_seconds:.2f} s of audio "
            f"in {1000 * self.block:g} ms blocks; stream latency {1000 * self.latency:.1f} ms",
            f"frame delay (audio captured -> frame out), {len(self.delays)} frames: p50 {d50:.1f} ms, "
            f"p95 {d95:.1f} ms, max {dmax:.1f} ms ({self.flushed} more from the final flush)",
            f"compute per block: p50 {c50:.2f} ms, p95 {c95:.2f} ms, max {cmax:.2f} ms ({rtf:.3f} x real time)",
        ]


def _traj(f) -> np.ndarray:
    t = f.trajectory
    return (t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)).astype(np.float64)


def _times(f) -> np.ndarray:
    t = f.times
    return (t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)).astype(np.float64)


def simulate(stream, audio, block: float = 0.01, realtime: bool = True,
             clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> LiveReport:
    """Replay ``audio (n,)`` (floats at the stream's rate) through ``stream`` in ``block``-second blocks."""
    x = np.asarray(audio, dtype=np.float32).reshape(-1)
    rate = int(stream.sample_rate)
    n = max(1, int(round(block * rate)))
    delays, compute, parts, gaps = [], [], [], []
    expect = 0
    t0 = clock()
    virtual = 0.0

    def take(f, now_rel):
        nonlocal expect
        if len(f) == 0:
            return
        if int(f.start) != expect:
            gaps.append((expect, int(f.start)))
        expect = int(f.start) + len(f)
        parts.append(_traj(f))
        if now_rel is not None:
            delays.extend((now_rel - _times(f)).tolist())

    for k in range(0, len(x), n):
        avail = (k + min(n, len(x) - k)) / rate  # the block's end, s after the start
        if realtime:
            wait = t0 + avail - clock()
            if wait > 0:
                sleep(wait)
        c0 = clock()
        f = stream.push(x[k:k + n])
        c1 = clock()
        compute.append(c1 - c0)
        if realtime:
            take(f, c1 - t0)
        else:
            virtual = max(virtual, avail) + (c1 - c0)
            take(f, virtual)
    before = expect
    take(stream.flush(), None)
    traj = np.concatenate(parts) if parts else np.zeros((0, len(stream.names)))
    return LiveReport(np.asarray(delays), np.asarray(compute), traj, tuple(stream.names), float(stream.frame_rate),
                      float(stream.latency), n / rate, len(x) / rate, flushed=expect - before, gaps=gaps)


def _sounddevice():
    try:
        import sounddevice
    except (ImportError, OSError) as e:  # OSError: the package is there, the PortAudio library is not
        raise MicrophoneUnavailable(
            f"--mic needs the sounddevice package and the PortAudio library: pip install 'torchlip[mic]' "
            f"(on Debian/Ubuntu also apt-get install libportaudio2); here: {e}") from None
    return sounddevice


def run_microphone(open_stream: Callable[[int], object], seconds: Optional[float] = None, device=None,
                   block: float = 0.01, out=sys.stdout) -> LiveReport:
    """Stream the microphone (``device``: a sounddevice device, default the system's) for ``seconds`` (``None``:
    until Ctrl-C); ``open_stream(sample_rate)`` makes the stream at the device's rate. Prints a level meter of
    the first lip feature; the delay of a frame is measured from its sample's capture (the block's arrival
    less the samples after it)."""
    sd = _sounddevice()
    try:
        rate = int(sd.query_devices(device, "input")["default_samplerate"])
    except Exception as e:  # no input device: PortAudio's error
        raise MicrophoneUnavailable(f"--mic: no microphone ({e})") from None
    stream = open_stream(rate)
    q: queue.Queue = queue.Queue()
    n = max(1, int(round(block * rate)))
    delays, compute, parts = [], [], []
    samples = 0

    def callback(indata, frames, time_info, status):
        q.put((indata[:, 0].copy(), time.monotonic()))

    t_end = None if seconds is None else time.monotonic() + seconds
    try:
        with sd.InputStream(samplerate=rate, channels=1, dtype="float32", blocksize=n, device=device,
                            callback=callback):
            while t_end is None or time.monotonic() < t_end:
                try:
                    x, wall = q.get(timeout=1.0)
                except queue.Empty:
                    continue
                samples += len(x)
                c0 = time.monotonic()
                f = stream.push(x)
                c1 = time.monotonic()
                compute.append(c1 - c0)
                if len(f):
                    traj = _traj(f)
                    parts.append(traj)
                    captured = wall - (samples - _times(f) * rate) / rate
                    delays.extend((c1 - captured).tolist())
                    v = float(traj[-1, 0])
                    out.write(f"\r{stream.names[0]} {v:7.2f}  " + "#" * max(0, min(60, int(v * 2))) + " " * 10)
                    out.flush()
    except KeyboardInterrupt:
        pass
    out.write("\n")
    if samples:
        stream.flush()
    traj = np.concatenate(parts) if parts else np.zeros((0, len(stream.names)))
    return LiveReport(np.asarray(delays), np.asarray(compute), traj, tuple(stream.names), float(stream.frame_rate),
                      float(stream.latency), n / rate, samples / rate)
