"""Streaming synthesis: audio in blocks, lip frames out with a fixed, bounded latency.

``torchlip.stream(model, sample_rate=16000, lookahead=0.1)`` (:func:`~torchlip.streaming.stream.stream`) gives a
:class:`~torchlip.streaming.stream.LipStream`; its ``push(samples)`` and ``flush()`` return
:class:`~torchlip.streaming.stream.StreamFrames`. One module per idea:

* :mod:`~torchlip.streaming.resample`: the front end's resampler, block by block;
* :mod:`~torchlip.streaming.frontend`: mel-cepstra frame by frame;
* :mod:`~torchlip.streaming.pitch`: F0 with a bounded lag (fixed-lag Viterbi);
* :mod:`~torchlip.streaming.posteriors`: the ergodic HMM's state posteriors by fixed-lag forward-backward;
* :mod:`~torchlip.streaming.mlpg`: MLPG over a sliding window, global variance from running statistics;
* :mod:`~torchlip.streaming.adapters`: what each model kind does frame by frame, and why some cannot stream;
* :mod:`~torchlip.streaming.neural`: the neural kind's unidirectional encoder with its bounded lookahead;
* :mod:`~torchlip.streaming.stream`: the stream itself and the split of the lookahead over the stages.
"""

from torchlip.streaming.adapters import NotStreamableError, StageLags
from torchlip.streaming.stream import LipStream, StreamFrames, StreamLags, allocate_lags, stream

__all__ = ["stream", "LipStream", "StreamFrames", "StreamLags", "StageLags", "NotStreamableError", "allocate_lags"]
