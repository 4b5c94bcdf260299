"""Pure tensor functions: the maths of torchlip, with shapes and equations in each docstring.

Modules in :mod:`torchlip` hold configuration and parameters and call these functions.
"""

from torchlip.windows import DELTA_WINDOWS, Window, apply_windows
from torchlip.functional.paramgen import (
    global_variance,
    gv_statistics,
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
    "gv_statistics",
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

from torchlip.windows import window_mask
from torchlip.functional.decode import Decoded, unit_loop_viterbi

__all__ += ["window_mask", "Decoded", "unit_loop_viterbi"]
