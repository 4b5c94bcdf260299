"""Procedural test avatars: a head with a mouth and morph targets, in the three naming schemes engines use.

No third-party avatar may ship with torchlip, so these stand in for one. Each is a face (the built-in mouth
:func:`~torchlip.animation.mesh.default_face`, its lips closed at rest) in front of a skull, written as a GLB:

* ``"arkit"``: ARKit blendshape names (``jawOpen``, ``mouthClose``, ``mouthFunnel``, ``mouthPucker``,
  ``mouthStretchLeft``, ... and a few outside the mouth: ``browInnerUp``, ``cheekPuff``); the targets are stored
  as **sparse** accessors (only the vertices they move), as many exporters write them;
* ``"rpm"``: Ready Player Me's Oculus viseme names ``viseme_sil ... viseme_U`` plus ``mouthOpen``,
  ``mouthSmile``, on a ``Wolf3D_Head`` mesh and on ``Wolf3D_Teeth`` (the lower teeth follow the jaw), in
  centimetres under a node scaled by 0.01 (as FBX-born avatars are);
* ``"vrm"``: VRM 1.0 style: the targets carry no names, the ``VRMC_vrm`` extension's expression table binds them
  (``aa ih ou ee oh``, ``blink``, ``happy``).

Every target is a displacement field written in closed form over the face (millimetres): a jaw that lowers the
lower lip and chin, lips parting or closing, protrusion, widening, smiles, rolls, presses; the names say what
each does, and the geometry does what the name says. ``write_procedural_avatar(path, kind)``, or
``python -m torchlip.animation.procedural_avatars FOLDER`` for all three (``FOLDER/arkit.glb`` ...).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from torchlip.animation.avatar import append_accessor, encode_glb
from torchlip.io import atomic_write_bytes

__all__ = ["KINDS", "procedural_avatar", "write_procedural_avatar", "ARKIT_TARGETS", "RPM_TARGETS", "VRM_EXPRESSIONS"]

KINDS = ("arkit", "rpm", "vrm")
_FLOAT, _USHORT, _UINT = 5126, 5123, 5125
_ARRAY, _ELEMENT = 34962, 34963


class _Fields:
    """Displacement fields (mm) over the face's vertices, from their rest coordinates before the lips closed."""

    def __init__(self, v: np.ndarray, cavity: np.ndarray):
        x, y, _ = v.T
        ax = np.abs(x)
        face = (~cavity).astype(np.float64)
        inside = np.clip((27.0 - ax) / 7.0, 0, 1)
        low, up = face * (y < 0), face * (y > 0)
        self.sign = np.sign(x)
        self.jaw_w = low * np.maximum(np.clip((25.0 - ax) / 5.0, 0, 1), np.clip(-y / 10.0, 0, 1)) * np.clip(1 - (ax - 25) / 30, 0.15, 1)
        self.wl = low * inside * np.clip(1 + y / 12.0, 0, 1)
        self.wu = up * inside * np.clip(1 - y / 12.0, 0, 1)
        self.band = face * np.exp(-(y**2) / (2 * 9.0**2)) * np.clip(1 - (ax - 25) / 18.0, 0, 1)
        self.ratio = np.minimum(ax / 25.0, 1.0)
        self.corner = face * np.exp(-((ax - 24) ** 2 + y**2) / (2 * 7.0**2))
        self.left = np.clip(0.5 + x / 16.0, 0, 1)
        self.brow_w = face * np.clip((y - 18) / 10.0, 0, 1)
        self.cheek_w = face * np.exp(-((ax - 38) ** 2 + (y - 8) ** 2) / (2 * 5.0**2))
        self.n = len(v)

    def _v(self, dx=0.0, dy=0.0, dz=0.0):
        return np.stack([np.broadcast_to(dx, (self.n,)), np.broadcast_to(dy, (self.n,)), np.broadcast_to(dz, (self.n,))], 1)

    def field(self, jaw=0.0, apart=0.0, close=0.0, protrude=0.0, widen=0.0, smile=0.0, roll_lower=0.0, roll_upper=0.0,
              press=0.0, lower=0.0, upper=0.0, shift=0.0, ff=0.0, brow=0.0, cheek=0.0, side=None):
        """The sum of the named components (mm); ``side``: ``"left"``/``"right"`` keeps one half of the face."""
        d = self._v(0.0, -jaw * self.jaw_w, -0.2 * jaw * self.jaw_w)
        d += self._v(0.0, 0.5 * apart * self.wu - 0.5 * apart * self.wl)
        d += self._v(0.0, close * self.wl - 0.12 * close * self.wu)
        d += self._v(0.0, 0.0, protrude * (self.wl + self.wu))
        d += self._v(widen * self.sign * self.ratio * self.band)
        d += self._v(0.5 * smile * self.sign * self.corner, smile * self.corner, -0.3 * smile * self.corner)
        d += self._v(0.0, 0.2 * roll_lower * self.wl, -roll_lower * self.wl)
        d += self._v(0.0, -0.2 * roll_upper * self.wu, -roll_upper * self.wu)
        d += self._v(0.0, 0.5 * press * (self.wl - self.wu), -0.5 * press * (self.wl + self.wu))
        d += self._v(0.0, -lower * self.wl + upper * self.wu)
        d += self._v(shift * (self.wl + self.wu + self.corner).clip(0, 1))
        d += self._v(0.0, 0.25 * ff * self.wl, -ff * self.wl)
        d += self._v(0.0, brow * self.brow_w)
        d += self._v(0.0, 0.0, cheek * self.cheek_w)
        if side is not None:
            d *= (self.left if side == "left" else 1 - self.left)[:, None]
        return d


ARKIT_TARGETS = {
    "jawOpen": dict(jaw=16),
    "mouthClose": dict(close=14),
    "mouthFunnel": dict(protrude=6, widen=-4, apart=4),
    "mouthPucker": dict(protrude=8, widen=-7),
    "mouthStretchLeft": dict(widen=5, lower=1, side="left"),
    "mouthStretchRight": dict(widen=5, lower=1, side="right"),
    "mouthSmileLeft": dict(smile=5, side="left"),
    "mouthSmileRight": dict(smile=5, side="right"),
    "mouthFrownLeft": dict(smile=-4, side="left"),
    "mouthFrownRight": dict(smile=-4, side="right"),
    "mouthLowerDownLeft": dict(lower=5, side="left"),
    "mouthLowerDownRight": dict(lower=5, side="right"),
    "mouthUpperUpLeft": dict(upper=4, side="left"),
    "mouthUpperUpRight": dict(upper=4, side="right"),
    "mouthRollLower": dict(roll_lower=4),
    "mouthRollUpper": dict(roll_upper=3),
    "mouthShrugLower": dict(close=2, protrude=1),
    "mouthShrugUpper": dict(upper=1.5),
    "mouthPressLeft": dict(press=2, side="left"),
    "mouthPressRight": dict(press=2, side="right"),
    "mouthLeft": dict(shift=3),
    "mouthRight": dict(shift=-3),
    "browInnerUp": dict(brow=4),
    "cheekPuff": dict(cheek=4),
}

# Ready Player Me's visemes (Oculus OVR LipSync's 15) as jaw, width, protrusion and lip gestures.
RPM_TARGETS = {
    "viseme_sil": dict(),
    "viseme_PP": dict(press=1.5),
    "viseme_FF": dict(jaw=3, ff=4),
    "viseme_TH": dict(jaw=4),
    "viseme_DD": dict(jaw=5, widen=2),
    "viseme_kk": dict(jaw=6, widen=1),
    "viseme_CH": dict(jaw=4, protrude=5, widen=-4),
    "viseme_SS": dict(jaw=2, widen=4),
    "viseme_nn": dict(jaw=4, widen=1),
    "viseme_RR": dict(jaw=4, protrude=3, widen=-5),
    "viseme_aa": dict(jaw=16),
    "viseme_E": dict(jaw=8, widen=5),
    "viseme_I": dict(jaw=5, widen=7),
    "viseme_O": dict(jaw=11, protrude=4, widen=-7),
    "viseme_U": dict(jaw=4, protrude=8, widen=-10),
    "mouthOpen": dict(jaw=12),
    "mouthSmile": dict(smile=5),
}

# VRM 1.0 preset expressions, each bound to one unnamed target.
VRM_EXPRESSIONS = {
    "aa": dict(jaw=16),
    "ih": dict(jaw=6, widen=6),
    "ou": dict(jaw=5, protrude=7, widen=-9),
    "ee": dict(jaw=8, widen=4),
    "oh": dict(jaw=11, protrude=4, widen=-6),
    "blink": dict(brow=-3),
    "happy": dict(smile=5, cheek=2),
}


def _head():
    """Face (mm, lips closed at rest), its colours (sRGB bytes), faces, cavity mask and component fields."""
    from torchlip.animation.mesh import default_face

    mesh, _ = default_face(columns=61, rows=18)
    v = mesh.vertices * 1000.0
    cavity = np.all(mesh.colors == np.array([52, 14, 20, 255], dtype=np.uint8), axis=1)
    fields = _Fields(v, cavity)
    x, y = v[:, 0], v[:, 1]
    g = 2.0 * np.clip(1 - (x / 25.0) ** 2, 0, None)  # the built-in face's rest gap at x
    shift = np.where(cavity, 0.0, -np.sign(y) * 0.5 * g * np.clip(1 - (np.abs(y) - 0.5 * g) / 10.0, 0, 1))
    v = v.copy()
    v[:, 1] += shift
    return v, mesh.faces, mesh.colors, fields


def _skull():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4)
    v = s.vertices * np.array([72.0, 95.0, 80.0]) + np.array([0.0, 12.0, -76.0])
    c = v[s.faces].mean(1)
    keep = ~((c[:, 2] > -40) & ((c[:, 0] / 41.0) ** 2 + ((c[:, 1] + 6.0) / 33.0) ** 2 < 1))  # the face shows through
    faces = s.faces[keep]
    used, faces = np.unique(faces, return_inverse=True)
    return v[used], faces.reshape(-1, 3)


def _teeth():
    """Upper and lower teeth: two arcs of quads behind the lips; returns (vertices mm, faces, lower-teeth mask)."""
    xs = np.linspace(-17, 17, 13)
    verts, faces, lower = [], [], []
    for top, bottom, is_low in ((4.5, 0.3, False), (-0.3, -4.0, True)):
        base = len(verts)
        for x in xs:
            z = -5.0 - x**2 / 40.0
            verts += [(x, top, z), (x, bottom, z)]
            lower += [is_low, is_low]
        for i in range(len(xs) - 1):
            a = base + 2 * i
            faces += [(a, a + 1, a + 3), (a, a + 3, a + 2)]
    return np.asarray(verts), np.asarray(faces), np.asarray(lower)


def procedural_avatar(kind: str) -> tuple[dict, bytes]:
    """``(gltf JSON, BIN chunk)`` of the procedural avatar ``kind`` (one of :data:`KINDS`)."""
    from torchlip.animation.gltf import _srgb_to_linear, _vertex_normals

    if kind not in KINDS:
        raise ValueError(f"unknown procedural avatar {kind!r}; one of {', '.join(KINDS)}")
    v, faces, colors, fields = _head()
    table = {"arkit": ARKIT_TARGETS, "rpm": RPM_TARGETS, "vrm": VRM_EXPRESSIONS}[kind]
    deltas = np.stack([fields.field(**spec) for spec in table.values()])  # (K, V, 3) mm
    unit = 0.1 if kind == "rpm" else 0.001  # centimetres under a 0.01 node, or metres
    gltf: dict = {"asset": {"version": "2.0", "generator": f"torchlip procedural avatar ({kind})"}, "scene": 0,
                  "materials": [{"name": "skin", "pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0.0,
                                                                         "roughnessFactor": 0.7}, "doubleSided": True},
                                {"name": "plain", "pbrMetallicRoughness": {"baseColorFactor": [0.745, 0.402, 0.305, 1.0],
                                                                          "metallicFactor": 0.0, "roughnessFactor": 0.8}},
                                ],
                  "meshes": [], "nodes": []}
    blob = bytearray()

    def primitive(vertices, tris, material, targets=(), color=None, sparse=False):
        p = {"attributes": {"POSITION": append_accessor(gltf, blob, vertices * unit, _FLOAT, "VEC3", target=_ARRAY, minmax=True),
                            "NORMAL": append_accessor(gltf, blob, _vertex_normals(vertices, tris), _FLOAT, "VEC3", target=_ARRAY)},
             "indices": append_accessor(gltf, blob, tris.reshape(-1).astype(np.uint32), _UINT, "SCALAR", target=_ELEMENT, minmax=True),
             "material": material, "mode": 4}
        if color is not None:
            p["attributes"]["COLOR_0"] = append_accessor(gltf, blob, _srgb_to_linear(color), _FLOAT, "VEC4", target=_ARRAY)
        if len(targets):
            p["targets"] = [{"POSITION": _sparse(d * unit) if sparse else append_accessor(gltf, blob, d * unit, _FLOAT, "VEC3", target=_ARRAY, minmax=True)}
                            for d in targets]
        return p

    def _sparse(d):
        idx = np.flatnonzero(np.abs(d).max(1) > 0).astype(np.uint32)
        if len(idx) == 0:
            idx = np.array([0], dtype=np.uint32)
        i_acc = append_accessor(gltf, blob, idx, _UINT, "SCALAR")
        v_acc = append_accessor(gltf, blob, d[idx], _FLOAT, "VEC3")
        i_view, v_view = gltf["accessors"][i_acc]["bufferView"], gltf["accessors"][v_acc]["bufferView"]
        del gltf["accessors"][v_acc], gltf["accessors"][i_acc]  # only their bufferViews are used
        full = d.astype(np.float32)
        gltf["accessors"].append({"componentType": _FLOAT, "count": len(d), "type": "VEC3",
                                  "min": full.min(0).tolist(), "max": full.max(0).tolist(),
                                  "sparse": {"count": len(idx), "indices": {"bufferView": i_view, "componentType": _UINT},
                                             "values": {"bufferView": v_view}}})
        return len(gltf["accessors"]) - 1

    names = list(table)
    head = {"name": "Wolf3D_Head" if kind == "rpm" else "Head",
            "primitives": [primitive(v, faces, 0, deltas, colors, sparse=kind == "arkit")], "weights": [0.0] * len(names)}
    if kind != "vrm":
        head["extras"] = {"targetNames": names}
    gltf["meshes"].append(head)
    sv, sf = _skull()
    gltf["meshes"].append({"name": "Skull", "primitives": [primitive(sv, sf, 1)]})
    children = [1, 2]
    gltf["nodes"] += [{"name": "Avatar", "children": children, "translation": [0.0, 1.6, 0.0]},
                      {"name": head["name"], "mesh": 0}, {"name": "Skull", "mesh": 1}]
    if kind == "rpm":
        gltf["nodes"][0]["scale"] = [0.01, 0.01, 0.01]
        gltf["materials"].append({"name": "teeth", "pbrMetallicRoughness": {"baseColorFactor": [0.95, 0.94, 0.9, 1.0],
                                  "metallicFactor": 0.0, "roughnessFactor": 0.4}, "doubleSided": True})
        tv, tf, lower = _teeth()
        td = np.stack([np.where(lower[:, None], [0.0, -spec.get("jaw", 0.0), -0.2 * spec.get("jaw", 0.0)], 0.0) for spec in table.values()])
        gltf["meshes"].append({"name": "Wolf3D_Teeth", "primitives": [primitive(tv, tf, 2, td)], "weights": [0.0] * len(names),
                               "extras": {"targetNames": names}})
        gltf["nodes"].append({"name": "Wolf3D_Teeth", "mesh": 2})
        children.append(3)
    gltf["scenes"] = [{"name": "avatar", "nodes": [0]}]
    if kind == "vrm":
        gltf["extensionsUsed"] = ["VRMC_vrm"]
        gltf["extensions"] = {"VRMC_vrm": {
            "specVersion": "1.0",
            "meta": {"name": "torchlip procedural head", "version": "1", "authors": ["torchlip"],
                     "licenseUrl": "https://vrm.dev/licenses/1.0/", "avatarPermission": "everyone",
                     "commercialUsage": "corporation", "allowRedistribution": True, "modification": "allowModification"},
            "expressions": {"preset": {name: {"morphTargetBinds": [{"node": 1, "index": k, "weight": 1.0}], "isBinary": False}
                                       for k, name in enumerate(names)}}}}
    blob.extend(b"\x00" * (-len(blob) % 4))
    gltf["buffers"] = [{"byteLength": len(blob)}]
    return gltf, bytes(blob)


def write_procedural_avatar(path: str | os.PathLike, kind: str) -> Path:
    """Write the procedural avatar ``kind`` as a ``.glb`` (atomically); returns the path."""
    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise ValueError(f"{path}: the procedural avatars are written as .glb")
    gltf, blob = procedural_avatar(kind)
    atomic_write_bytes(path, encode_glb(gltf, blob))
    return path


if __name__ == "__main__":  # python -m torchlip.animation.procedural_avatars FOLDER
    import sys

    if len(sys.argv) != 2:
        raise SystemExit("usage: python -m torchlip.animation.procedural_avatars FOLDER")
    for k in KINDS:
        print(write_procedural_avatar(Path(sys.argv[1]) / f"{k}.glb", k))
