"""Multi-stream HMMs: state pools per stream, unit HMMs with entry/exit states, composite sentence HMMs,
and HTK-style training (HCompV flat start, HInit, HERest, HHEd ``MU``).
"""

from torchlip.hmm.emissions import GaussianMixturePool
from torchlip.hmm.msd import MSDPool, split_voicing
from torchlip.hmm.topology import Composite, HMMSet
from torchlip.hmm.model import MultiStreamHMM
from torchlip.hmm.stats import HMMStats, StreamStats, accumulate, accumulate_alignment, zero_stats
from torchlip.hmm.training import (
    flat_start,
    global_statistics,
    herest,
    hinit,
    hrest,
    split_mixtures,
    uniform_segmentation,
    update,
)

__all__ = [
    "GaussianMixturePool",
    "MSDPool",
    "split_voicing",
    "Composite",
    "HMMSet",
    "MultiStreamHMM",
    "HMMStats",
    "StreamStats",
    "accumulate",
    "accumulate_alignment",
    "zero_stats",
    "flat_start",
    "global_statistics",
    "herest",
    "hinit",
    "hrest",
    "split_mixtures",
    "uniform_segmentation",
    "update",
]
