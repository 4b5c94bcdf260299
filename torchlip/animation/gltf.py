"""glTF 2.0 export: the face as a skinned mesh with one animation, written with pygltflib.

Layout of the file:

* node 0: the mesh (``skin 0``); node 1: the ``head`` joint at the origin (the skeleton root); nodes 2–5:
  the joints ``upper_lip, lower_lip, left_corner, right_corner``, children of the head, at their
  control points' rest positions;
* skin 0: ``joints = [2, 3, 4, 5, 1]`` (the rig's bone order, :data:`~torchlip.animation.rig.BONES`),
  inverse bind matrices ``T(−p_i)`` (identity for the head); ≤ 4 influences per vertex in
  ``JOINTS_0``/``WEIGHTS_0``;
* animation 0: a ``translation`` channel per control joint, LINEAR, one key per frame at ``k / fps`` s.

A joint at ``p_i + t_i`` with inverse bind ``T(−p_i)`` has joint matrix ``T(t_i)``, so a viewer's skinning
is exactly :func:`torchlip.functional.skin` with the rig's transforms. Units and axes: the mesh's
(glTF expects metres, +Y up, the model facing +Z, which the built-in face uses).
"""

from __future__ import annotations

import base64
import os
from pathlib import Path

import numpy as np

from torchlip.io import atomic_path
from torchlip.animation.rig import BONES

__all__ = ["write_gltf", "read_gltf"]

_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_NP = {_FLOAT: np.float32, _UBYTE: np.uint8, _USHORT: np.uint16, _UINT: np.uint32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _pygltflib():
    try:
        import pygltflib
    except ImportError as e:
        raise ImportError("glTF export needs pygltflib: pip install pygltflib") from e
    return pygltflib


def _vertex_normals(vertices, faces):
    n = np.zeros_like(vertices)
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 0, n / np.maximum(length, 1e-30), np.array([0.0, 0.0, 1.0]))
    return n.astype(np.float32)


def _srgb_to_linear(rgba: np.ndarray) -> np.ndarray:
    c = np.asarray(rgba, dtype=np.float64) / 255.0
    rgb = np.where(c[:, :3] <= 0.04045, c[:, :3] / 12.92, ((c[:, :3] + 0.055) / 1.055) ** 2.4)
    return np.concatenate([rgb, c[:, 3:]], axis=1).astype(np.float32)


def _linear_to_srgb(rgba: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(rgba, dtype=np.float64), 0, 1)
    rgb = np.where(c[:, :3] <= 0.0031308, 12.92 * c[:, :3], 1.055 * c[:, :3] ** (1 / 2.4) - 0.055)
    return np.round(np.concatenate([rgb, c[:, 3:]], axis=1) * 255).astype(np.uint8)


def _influences(weights: np.ndarray, k: int = 4):
    """Top-``k`` (joint, weight) pairs per vertex, weights summing to 1 in float32."""
    idx = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, idx, axis=1).astype(np.float64)
    w = np.where(w > 0, w, 0.0)
    w /= w.sum(1, keepdims=True)
    idx = np.where(w > 0, idx, 0)
    w = w.astype(np.float32)
    w[:, 0] += 1.0 - w.sum(1)  # exact float32 unit sum for validators
    if weights.shape[1] < k:
        pad = k - weights.shape[1]
        idx = np.pad(idx, ((0, 0), (0, pad)))
        w = np.pad(w, ((0, 0), (0, pad)))
    return idx.astype(np.uint8 if weights.shape[1] <= 256 else np.uint16), w


def write_gltf(
    path: str | os.PathLike,
    mesh,
    weights: np.ndarray,
    control_points: np.ndarray,
    tracks: np.ndarray,
    fps: float,
    extras: dict | None = None,
) -> None:
    """Write a skinned, animated face as ``.glb`` (binary) or ``.gltf`` (JSON with an embedded buffer).

    Args:
        mesh: :class:`~torchlip.animation.mesh.Mesh` at rest (mesh units).
        weights: ``(V, 5)`` skinning weights over :data:`~torchlip.animation.rig.BONES` (≤ 4 non-zero used).
        control_points: ``(4, 3)`` rest positions of the control points.
        tracks: ``(T, 4, 3)`` control-point positions per frame.
        fps: frames per second of ``tracks``.
        extras: JSON-able metadata stored in ``asset.extras``.
    """
    g = _pygltflib()
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".glb", ".gltf"):
        raise ValueError(f"{path}: glTF output must end in .glb or .gltf")
    V = len(mesh.vertices)
    weights = np.asarray(weights, dtype=np.float64)
    control_points = np.asarray(control_points, dtype=np.float64)
    tracks = np.asarray(tracks, dtype=np.float64)
    if weights.shape != (V, len(BONES)):
        raise ValueError(f"write_gltf: weights must be ({V}, {len(BONES)}), got {weights.shape}")
    if control_points.shape != (4, 3) or tracks.ndim != 3 or tracks.shape[1:] != (4, 3) or len(tracks) == 0:
        raise ValueError("write_gltf: control_points must be (4, 3) and tracks (T, 4, 3) with T >= 1")
    if not fps > 0:
        raise ValueError("write_gltf: fps must be > 0")

    blob = bytearray()
    views, accessors = [], []

    def add(array: np.ndarray, ctype: int, atype: str, target: int | None = None, minmax: bool = False, normalized=False):
        data = np.ascontiguousarray(array, dtype=_NP[ctype])
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=data.nbytes, target=target))
        blob.extend(data.tobytes())
        flat = data.reshape(len(data), -1)
        acc = g.Accessor(
            bufferView=len(views) - 1, componentType=ctype, count=len(data), type=atype, normalized=normalized or None
        )
        if minmax:
            acc.min = flat.min(0).tolist()
            acc.max = flat.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    verts = mesh.vertices.astype(np.float32)
    attrs = g.Attributes(
        POSITION=add(verts, _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True),
        NORMAL=add(_vertex_normals(mesh.vertices, mesh.faces), _FLOAT, "VEC3", _ARRAY_BUFFER),
    )
    if mesh.colors is not None:  # glTF vertex colours are linear; meshes hold sRGB bytes
        attrs.COLOR_0 = add(_srgb_to_linear(mesh.colors), _FLOAT, "VEC4", _ARRAY_BUFFER)
    joints, w4 = _influences(weights)
    attrs.JOINTS_0 = add(joints, _UBYTE if joints.dtype == np.uint8 else _USHORT, "VEC4", _ARRAY_BUFFER)
    attrs.WEIGHTS_0 = add(w4, _FLOAT, "VEC4", _ARRAY_BUFFER)
    indices = add(mesh.faces.reshape(-1).astype(np.uint32), _UINT, "SCALAR", _ELEMENT_ARRAY_BUFFER, minmax=True)

    ibm = np.tile(np.eye(4), (len(BONES), 1, 1))
    ibm[:4, :3, 3] = -control_points
    ibm_acc = add(ibm.transpose(0, 2, 1).reshape(len(BONES), 16), _FLOAT, "MAT4")  # column-major

    times = add(np.arange(len(tracks), dtype=np.float64) / fps, _FLOAT, "SCALAR", minmax=True)
    samplers, channels = [], []
    for i in range(4):
        out = add(tracks[:, i, :], _FLOAT, "VEC3")
        samplers.append(g.AnimationSampler(input=times, output=out, interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=i, target=g.AnimationChannelTarget(node=2 + i, path="translation")))

    nodes = [
        g.Node(name="face", mesh=0, skin=0),
        g.Node(name="head", translation=[0.0, 0.0, 0.0], children=[2, 3, 4, 5]),
    ] + [g.Node(name=name, translation=control_points[i].tolist()) for i, name in enumerate(BONES[:4])]
    doc = g.GLTF2(
        asset=g.Asset(version="2.0", generator="torchlip", extras=extras),
        scene=0,
        scenes=[g.Scene(name="torchlip", nodes=[0, 1])],
        nodes=nodes,
        meshes=[g.Mesh(name="face", primitives=[g.Primitive(attributes=attrs, indices=indices, material=0, mode=4)])],
        materials=[
            g.Material(
                name="skin",
                pbrMetallicRoughness=g.PbrMetallicRoughness(baseColorFactor=[1, 1, 1, 1], metallicFactor=0.0, roughnessFactor=0.7),
                doubleSided=True,
            )
        ],
        skins=[g.Skin(name="lips", joints=[2, 3, 4, 5, 1], skeleton=1, inverseBindMatrices=ibm_acc)],
        animations=[g.Animation(name="speech", samplers=samplers, channels=channels)],
        accessors=accessors,
        bufferViews=views,
    )
    while len(blob) % 4:
        blob.append(0)
    if suffix == ".glb":
        doc.buffers = [g.Buffer(byteLength=len(blob))]
        doc.set_binary_blob(bytes(blob))
        with atomic_path(path) as tmp:
            doc.save_binary(str(tmp))
    else:
        uri = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode("ascii")
        doc.buffers = [g.Buffer(byteLength=len(blob), uri=uri)]
        with atomic_path(path) as tmp:
            doc.save_json(str(tmp))


def _colors(values: np.ndarray, accessor) -> np.ndarray:
    """COLOR_0 (linear; float or normalised integers) → sRGB RGBA bytes."""
    v = values.astype(np.float64)
    if accessor.componentType != _FLOAT:
        v = v / np.iinfo(_NP[accessor.componentType]).max
    if v.shape[1] == 3:
        v = np.concatenate([v, np.ones((len(v), 1))], axis=1)
    return _linear_to_srgb(v)


def read_gltf(path: str | os.PathLike) -> dict:
    """Decode what :func:`write_gltf` wrote (or any one-skin, one-primitive glTF) into NumPy arrays.

    Returns a dict: ``positions (V, 3)``, ``faces (F, 3)``, ``colors`` (sRGB RGBA bytes), ``joints (V, 4)``, ``weights
    (V, 4)``, ``skin_joints`` (node indices), ``inverse_bind (J, 4, 4)``, ``nodes`` (pygltflib nodes),
    ``times (T,)`` and ``translations {node: (T, 3)}`` from the first animation, and ``doc``.
    """
    g = _pygltflib()
    path = Path(path)
    try:
        doc = g.GLTF2().load(str(path))
    except Exception as e:
        raise ValueError(f"{path}: not a readable glTF file ({e})") from e
    if doc is None:
        raise ValueError(f"{path}: not a readable glTF file")
    if path.suffix.lower() == ".glb":
        blob = doc.binary_blob()
    else:
        uri = doc.buffers[0].uri
        blob = base64.b64decode(uri.split(",", 1)[1]) if uri.startswith("data:") else (path.parent / uri).read_bytes()

    def read(i):
        a = doc.accessors[i]
        bv = doc.bufferViews[a.bufferView]
        n = _NCOMP[a.type]
        start = (bv.byteOffset or 0) + (a.byteOffset or 0)
        arr = np.frombuffer(blob, dtype=_NP[a.componentType], count=a.count * n, offset=start)
        return arr.reshape(a.count, n) if n > 1 else arr

    prim = doc.meshes[0].primitives[0]
    skin = doc.skins[0]
    out = {
        "doc": doc,
        "positions": read(prim.attributes.POSITION).astype(np.float64),
        "faces": read(prim.indices).reshape(-1, 3).astype(np.int64),
        "colors": _colors(read(prim.attributes.COLOR_0), doc.accessors[prim.attributes.COLOR_0]) if prim.attributes.COLOR_0 is not None else None,
        "joints": read(prim.attributes.JOINTS_0).astype(np.int64),
        "weights": read(prim.attributes.WEIGHTS_0).astype(np.float64),
        "skin_joints": list(skin.joints),
        "inverse_bind": read(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1).astype(np.float64),
        "nodes": doc.nodes,
        "times": None,
        "translations": {},
    }
    if doc.animations:
        anim = doc.animations[0]
        for ch in anim.channels:
            s = anim.samplers[ch.sampler]
            out["times"] = read(s.input).astype(np.float64)
            if ch.target.path == "translation":
                out["translations"][ch.target.node] = read(s.output).astype(np.float64)
    return out
