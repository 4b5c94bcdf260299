r"""The streaming synthesizer: audio in blocks of any size, lip frames out as soon as they are final.

::

    s = torchlip.stream(model, sample_rate=16000, lookahead=0.1)   # a loaded synthesizer or a model folder
    f = s.push(samples)          # (n,) float in [-1, 1], any n (0 and 1 included) -> StreamFrames
    f = s.flush()                # end of input: the remaining frames
    f.start, f.trajectory, f.times, f.names, len(f)

**Latency.** Frame ``t`` (centred at ``t / frame_rate`` s) comes out of the :meth:`LipStream.push` that
brings the audio up to ``t / frame_rate + s.latency`` s. ``lookahead`` is the most future audio the stream
may wait for; ``s.latency <= lookahead`` is what it does wait for (the sum of the stages' lags, below).
``lookahead=None`` waits for the end of the input, and the stream's output is then the offline
synthesizer's (a test compares them).

**Where the lookahead goes** (:func:`allocate_lags`): the pitch analysis reads 25 ms past a frame's centre
(``W + W/2`` samples at ``f_min`` = 60 Hz; the cepstra 12.5 ms) — with less, it reads zeros past the
budget; what is left, in whole frames ``R``, goes to the joint model's ``±context`` frames (up to
``ceil(R / 2)``) and the rest to the sliding-window MLPG, whose window ends in 10 frames of the statistics the
ergodic HMM predicts (``StageLags.tail``); the pitch path decides each frame greedily, the ergodic HMM's
posteriors are forward-filtered (lag 0). That split was the best of those measured on training
texts of STEM-E2VA (docs/streaming.md); ``lags=`` (:class:`StreamLags`) sets any other. A neural model's
future frames (the feature windows' frame and its encoder's ``lookahead``) count as its context; its
regression head has no MLPG window and takes both shares (:mod:`~torchlip.streaming.neural`).

Frame-determinism: every stage gives frame ``t`` from the frames up to ``t`` + its lag (or, at the flush,
from all of them), so the frames do not depend on the block sizes (a test pushes 1, 160, 4096 and random
block sizes). Input at another rate than the model's is resampled by
:class:`~torchlip.streaming.resample.StreamingResampler`, whose own latency is added.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from torchlip.streaming.adapters import StageLags, adapter_for, check_streamable
from torchlip.streaming.frontend import StreamingFrontEnd

__all__ = ["StreamFrames", "LipStream", "StreamLags", "allocate_lags", "stream"]

_NEVER = 1 << 40  # a lag no utterance reaches: "wait for the end"


@dataclass(frozen=True)
class StreamLags:
    """Where the lookahead goes: ``analysis`` samples of future audio read by the pitch analysis, the pitch
    path's ``loudness`` and ``path`` lags, then the model's stages (:class:`~torchlip.streaming.adapters.StageLags`),
    all in frames."""

    analysis: int
    loudness: int = 0
    path: int = 0
    stages: StageLags = field(default_factory=StageLags)


def _model_shape(synth):
    """``(context frames, ergodic)`` the lag allocation needs: the largest over an ensemble's members."""
    if getattr(synth, "kind", "") == "ensemble":
        shapes = [_model_shape(m) for m in synth.members]
        return max(c for c, _ in shapes), any(e for _, e in shapes)
    if getattr(synth, "kind", "") == "joint":
        cfg = synth.model.config
        return cfg.context * cfg.context_stride, synth.transitions == "ergodic"
    if getattr(synth, "kind", "") == "neural":
        from torchlip.streaming.neural import model_reach

        return model_reach(synth), False
    return 0, False


def allocate_lags(lookahead: Optional[float], synth, sample_rate: Optional[int] = None) -> StreamLags:
    """The default split of ``lookahead`` seconds over the stages (module docstring); ``None``: every lag
    waits for the end of the input. ``sample_rate``: the input's, when it is not the model's (the resampler's
    latency is taken from the lookahead first)."""
    fc = synth.feature_config
    sr = fc.model_rate
    hop = int(round(fc.frame_shift * sr))
    if lookahead is None or (isinstance(lookahead, float) and math.isinf(lookahead)):
        return StreamLags(analysis=_NEVER, loudness=_NEVER, path=_NEVER,
                          stages=StageLags(interp=_NEVER, context=_NEVER, smoothing=_NEVER, mlpg=_NEVER))
    if not isinstance(lookahead, (int, float)) or not lookahead >= 0:
        raise ValueError(f"lookahead: expected seconds >= 0 or None, got {lookahead!r}")
    need = int(math.ceil(sr / fc.f0_min))
    need = 2 * need - need // 2  # the pitch analysis frame past its centre
    win = int(round(fc.frame_length * sr))
    n_fft = 1 << (win - 1).bit_length()
    minimum = n_fft // 2 + 1  # the cepstra's first frame waits for the reflected start (n_fft / 2 + 1 samples)
    if sample_rate is not None and int(sample_rate) != sr:  # the resampler's own latency comes first
        from torchlip.streaming.resample import StreamingResampler

        lookahead = lookahead - StreamingResampler(int(sample_rate), sr).latency
    L = int(math.floor(lookahead * sr + 1e-9))
    if L < minimum:
        raise ValueError(f"lookahead: {lookahead} s is shorter than the front end's shortest window "
                         f"({minimum / sr * 1000:.1f} ms)")
    analysis = min(L, need)
    R = (L - analysis) // hop
    context, ergodic = _model_shape(synth)
    ctx = min(context, (R + 1) // 2)
    return StreamLags(analysis=analysis, loudness=0, path=0,
                      stages=StageLags(interp=0, context=ctx, smoothing=0, mlpg=R - ctx, tail=10 if ergodic else 0))


@dataclass
class StreamFrames:
    """Consecutive lip frames of a stream: ``start`` (the index of the first), ``trajectory (n, D)`` float32 in
    the model's units (mm), ``times (n,)`` float64 seconds (frame centres), ``names`` the lip features."""

    start: int
    trajectory: Tensor
    times: Tensor
    names: tuple

    def __len__(self) -> int:
        return int(self.trajectory.shape[0])

    def arkit(self, calibration: Optional[dict] = None) -> Tensor:
        """``(n, 52)`` ARKit blendshape weights of these frames (:func:`torchlip.animation.blendshapes.arkit_weights`,
        frame-local)."""
        from torchlip.animation.blendshapes import arkit_weights

        return arkit_weights(self.trajectory, self.names, calibration)

    def visemes(self, frame_rate: float = 100.0, calibration: Optional[dict] = None) -> Tensor:
        """``(n, 15)`` OVR viseme weights of these frames (:func:`torchlip.animation.visemes.viseme_weights`
        from the trajectory alone, frame-local)."""
        from torchlip.animation.visemes import viseme_weights

        return viseme_weights(self.trajectory, self.names, frame_rate, calibration)


def _load(model):
    from torchlip.synthesis import LipSynthesizer

    if isinstance(model, (str, os.PathLike)):
        return LipSynthesizer.load(model)
    if isinstance(model, LipSynthesizer):
        return model
    raise TypeError(f"model: expected a LipSynthesizer or a model folder, got {type(model).__name__}")


class LipStream:
    """One stream (module docstring). ``push``/``flush`` as :func:`stream`; after ``flush`` the stream is
    finished (``reset()`` starts a new one with the same model and settings)."""

    def __init__(self, model, sample_rate: int = 16000, lookahead: Optional[float] = 0.1,
                 lags: Optional[StreamLags] = None, threads: int = 1):
        self.synth = _load(model)
        check_streamable(self.synth)
        if not isinstance(sample_rate, int) or isinstance(sample_rate, bool) or sample_rate <= 0:
            raise ValueError(f"sample_rate: expected a positive integer, got {sample_rate!r}")
        self.sample_rate = sample_rate
        self.lookahead = lookahead
        self.lags = lags if lags is not None else allocate_lags(lookahead, self.synth, sample_rate)
        self.threads = int(threads)
        fc = self.synth.feature_config
        self.frame_rate = float(self.synth.frame_rate)
        self.names = tuple(self.synth.lip_names)
        self.calibration = dict((getattr(self.synth, "meta", None) or {}).get("lip_calibration") or {})
        self._model_rate = fc.model_rate
        self._hop = int(round(fc.frame_shift * fc.model_rate))
        self._adapter = None
        self.reset()
        fe, ad = self._frontend, self._adapter
        if self.lags.analysis >= _NEVER:
            self.latency = math.inf
        else:
            samples = fe.lag_samples + ad.lag_frames * self._hop
            self.latency = samples / self._model_rate + (self._resampler.latency if self._resampler else 0.0)

    def reset(self, keep_statistics: bool = True) -> None:
        """Start a new utterance: the next ``push`` is its first audio. With ``keep_statistics`` the running
        statistics of global variance and of the ensemble's spread go on from the utterances so far (one
        session, one speaker); without, they start again."""
        from torchlip.streaming.resample import StreamingResampler

        carry = self._adapter.statistics() if keep_statistics and getattr(self, "_adapter", None) is not None else None
        lg = self.lags
        fc = self.synth.feature_config
        self._frontend = StreamingFrontEnd(fc, analysis=min(lg.analysis, 1 << 30), loud_lag=lg.loudness, path_lag=lg.path)
        self._adapter = adapter_for(self.synth, lg.stages, carry)
        self._resampler = (StreamingResampler(self.sample_rate, fc.model_rate)
                           if self.sample_rate != fc.model_rate else None)
        self._emitted = 0
        self._samples = 0
        self._finished = False

    def _frames(self, c) -> StreamFrames:
        c = np.ascontiguousarray(c, dtype=np.float32).reshape(-1, len(self.names))
        n = c.shape[0]
        start = self._emitted
        self._emitted += n
        times = np.arange(start, start + n, dtype=np.float64) / self.frame_rate
        return StreamFrames(start, torch.from_numpy(c), torch.from_numpy(times), self.names)

    def push(self, samples) -> StreamFrames:
        """Take the next block of audio (``(n,)`` float in [-1, 1]); return the frames it makes final."""
        from torchlip.runtime import torch_threads

        if self._finished:
            raise ValueError("push: the stream was flushed; call reset() to start a new one")
        x = samples.detach().cpu().numpy() if isinstance(samples, Tensor) else np.asarray(samples)
        if not np.issubdtype(x.dtype, np.floating):
            raise ValueError(f"samples: expected floating-point samples in [-1, 1], got {x.dtype}")
        if x.ndim != 1:
            raise ValueError(f"samples: expected a 1-D block, got shape {tuple(x.shape)}")
        x = x.astype(np.float32, copy=False)
        if x.size and not np.isfinite(x).all():
            raise ValueError("samples: contains NaN or inf")
        self._samples += x.size
        with torch_threads(self.threads), torch.no_grad():
            if self._resampler is not None:
                x = self._resampler.push(x)
            return self._frames(self._adapter.push(self._frontend.push(x)))

    def flush(self) -> StreamFrames:
        """End of input: the remaining frames (``1 + samples // hop`` at the model rate in all)."""
        from torchlip.runtime import torch_threads

        if self._finished:
            raise ValueError("flush: the stream was flushed already; call reset() to start a new one")
        if self._samples == 0:
            raise ValueError("flush: no audio was pushed")
        self._finished = True
        with torch_threads(self.threads), torch.no_grad():
            c = []
            if self._resampler is not None:
                c.append(self._adapter.push(self._frontend.push(self._resampler.flush())))
            c.append(self._adapter.push(self._frontend.flush()))
            c.append(self._adapter.flush())
            return self._frames(np.concatenate(c))


def stream(model, sample_rate: int = 16000, lookahead: Optional[float] = 0.1, *,
           lags: Optional[StreamLags] = None, threads: int = 1) -> LipStream:
    """A :class:`LipStream` of ``model`` (a loaded :class:`~torchlip.synthesis.LipSynthesizer` or a model
    folder) for audio at ``sample_rate``, waiting for at most ``lookahead`` seconds of future audio
    (``None``: the whole input; see :mod:`torchlip.streaming.stream`). ``threads``: torch threads while it
    computes (1: one core per stream). A kind that cannot stream raises
    :class:`~torchlip.streaming.adapters.NotStreamableError` saying why."""
    return LipStream(model, sample_rate, lookahead, lags, threads)
