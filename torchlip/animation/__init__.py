"""Animation: linear blend skinning of a face mesh from lip trajectories, and exports.

Conventions (units, axes) are documented in :mod:`torchlip.animation.rig`.
"""

from torchlip.animation.mesh import Mesh, default_face, load_face, load_mesh, save_mesh
from torchlip.animation.rig import BONES, CONTROL_POINTS, FEATURES, LipRig, RigSpec, feature_translations, load_rig, resample
from torchlip.animation.skinning import Skinning

__all__ = [
    "BONES",
    "CONTROL_POINTS",
    "FEATURES",
    "LipRig",
    "Mesh",
    "RigSpec",
    "Skinning",
    "default_face",
    "feature_translations",
    "load_face",
    "load_mesh",
    "load_rig",
    "resample",
    "save_mesh",
]
