"""Multi-stream HMMs: state pools per stream, unit HMMs with entry/exit states, composite sentence HMMs,
and HTK-style training (HCompV flat start, HInit, HRest, HERest, HHEd ``CL``/``TI``/``MU``; a ``reduce`` hook
for distributed accumulators).

Example (speech + MSD F0 streams, 3-state units, embedded training)::

    hs = HMMSet([3] * num_units, max_skip=1)
    model = MultiStreamHMM(hs, {
        "speech": GaussianMixturePool(hs.num_states, 1, 39),
        "f0": MSDPool(hs.num_states, 1, 1),
    })
    batches = [{"features": {"speech": x, "f0": f0}, "units": units, "lengths": lengths,
                "unit_lengths": unit_lengths}, ...]     # f0: NaN on unvoiced frames
    flat_start(model, batches, floor_fraction=0.01)    # HCompV -f 0.01
    herest(model, batches, iterations=4)               # HERest
    split_mixtures(model.streams["speech"], 2)         # HHEd MU 2
    herest(model, batches, iterations=4)
    model.set_stream_weights(f0=0.0)                   # recognition with the speech stream only
    best, states = model.align({"speech": x}, units, lengths, unit_lengths)
"""

from torchlip.hmm.emissions import GaussianMixturePool
from torchlip.hmm.msd import MSDPool, split_voicing
from torchlip.hmm.topology import Composite, HMMSet
from torchlip.hmm.multistream import MultiStreamHMM
from torchlip.hmm.tree import ClusterStats, Question, Tree, articulatory_questions, build_tree
from torchlip.hmm.stats import HMMStats, StreamStats, accumulate, accumulate_alignment, zero_stats
from torchlip.distributed import all_reduce
from torchlip.hmm.training import (
    Reestimation,
    clone_statistics,
    flat_start,
    global_statistics,
    herest,
    hinit,
    hrest,
    reestimate,
    split_mixtures,
    stream_log_likelihoods,
    tie_transitions,
    uniform_segmentation,
    update,
    update_pool,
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
    "Reestimation",
    "all_reduce",
    "clone_statistics",
    "flat_start",
    "global_statistics",
    "herest",
    "hinit",
    "hrest",
    "reestimate",
    "split_mixtures",
    "stream_log_likelihoods",
    "tie_transitions",
    "uniform_segmentation",
    "update",
    "update_pool",
    "ClusterStats",
    "Question",
    "Tree",
    "articulatory_questions",
    "build_tree",
]
