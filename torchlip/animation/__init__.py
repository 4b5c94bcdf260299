"""Animation: linear blend skinning of a face mesh from lip trajectories, and exports.

    import torch
    from torchlip.animation import LipRig, default_face

    mesh, spec = default_face()                      # built-in face (metres) and its four control points
    rig = LipRig(mesh.vertices, mesh.faces, spec)    # weights from geodesic distance, head bone, top-4
    traj = torch.tensor([[2.0, 50.0], [12.0, 46.0]]) # (T, 2): mouth opening, mouth width in mm
    vertices = rig(traj)                             # (T, V, 3), v' = Σ_i w_i M_i v (the seed's eq. 12)

Modules: :mod:`.rig` (control points, feature → transform mapping, conventions: units and axes),
:mod:`.skinning` (the ``Skinning`` Module over :func:`torchlip.functional.skin`), :mod:`.mesh` (trimesh
I/O that keeps vertex order, the procedural face), :mod:`.gltf` (skinned, animated glTF 2.0),
:mod:`.export` (trajectory npz/csv, OBJ frames), :mod:`.rhubarb` (Rhubarb Lip Sync formats),
:mod:`.video` (MP4/GIF previews), :mod:`.viewer` (the HTML viewer page), :mod:`.avatar` (a user's glTF avatar:
morph targets, lip landmarks), :mod:`.retargeting` (trajectory → its morph-target weights, written back into
its file: :func:`retarget`), :mod:`.procedural_avatars` (test heads with ARKit, Ready Player Me and VRM
targets), :mod:`.blendshapes` (ARKit's 52 from a trajectory: :func:`arkit_weights`), :mod:`.visemes` (OVR's
15, VRM's five, Azure's ids: :func:`viseme_weights`), :mod:`.engine_formats` (the engines' file layouts),
:mod:`.batch` (a folder of audio files with a manifest). ``torchlip animate`` and ``torchlip view`` (:mod:`torchlip.cli`) drive them from the command line.
"""

from torchlip.animation.mesh import Mesh, default_face, load_face, load_mesh, save_mesh
from torchlip.animation.rig import BONES, CONTROL_POINTS, FEATURES, LipRig, RigSpec, feature_translations, load_rig, resample
from torchlip.animation.skinning import Skinning

from torchlip.animation.retargeting import retarget
from torchlip.animation.blendshapes import ARKIT_NAMES, arkit_weights
from torchlip.animation.visemes import VISEMES, viseme_weights

__all__ = [
    "ARKIT_NAMES",
    "BONES",
    "CONTROL_POINTS",
    "FEATURES",
    "LipRig",
    "Mesh",
    "RigSpec",
    "Skinning",
    "VISEMES",
    "arkit_weights",
    "default_face",
    "feature_translations",
    "load_face",
    "load_mesh",
    "load_rig",
    "resample",
    "retarget",
    "save_mesh",
    "viseme_weights",
]
