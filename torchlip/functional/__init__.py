"""Pure tensor functions: the maths of torchlip, with shapes and equations in each docstring.

Modules in :mod:`torchlip` hold configuration and parameters and call these functions.
"""

from torchlip.windows import DELTA_WINDOWS, Window, apply_windows
from torchlip.functional.paramgen import (
    global_variance,
    mlpg,
    mlpg_em,
    mlpg_gv,
    mlpg_variance,
    trajectory_log_likelihood,
)

__all__ = [
    "DELTA_WINDOWS",
    "Window",
    "apply_windows",
    "mlpg",
    "mlpg_em",
    "mlpg_gv",
    "mlpg_variance",
    "global_variance",
    "trajectory_log_likelihood",
]

from torchlip.functional.hmm import (
    ForwardBackward,
    Viterbi,
    diag_gmm_log_likelihood,
    forward_backward,
    log_partition,
    msd_log_likelihood,
    viterbi,
)

__all__ += [
    "ForwardBackward",
    "Viterbi",
    "diag_gmm_log_likelihood",
    "forward_backward",
    "log_partition",
    "msd_log_likelihood",
    "viterbi",
]

from torchlip.functional.skinning import (
    control_point_weights,
    falloff,
    skin,
    skin_loop,
    top_k_weights,
    translations_to_transforms,
)

__all__ += [
    "control_point_weights",
    "falloff",
    "skin",
    "skin_loop",
    "top_k_weights",
    "translations_to_transforms",
]

from torchlip.features.speech import frame_energy, mel_cepstrum, speech_features
from torchlip.features.f0 import f0_msd_streams, track_pitch, yin_difference
from torchlip.features.lips import fill_gaps, lip_features, lip_geometry, resample_motion, window_mask
from torchlip.features.normalise import mean_variance_normalise

__all__ += [
    "frame_energy", "mel_cepstrum", "speech_features",
    "f0_msd_streams", "track_pitch", "yin_difference",
    "fill_gaps", "lip_features", "lip_geometry", "resample_motion", "window_mask",
    "mean_variance_normalise",
]

from torchlip.functional.decode import Decoded, bigram_matrix, unit_loop_viterbi

__all__ += ["Decoded", "bigram_matrix", "unit_loop_viterbi"]
