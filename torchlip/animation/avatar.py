"""A user's glTF/GLB avatar as torchlip reads it: its morph-target meshes, their names and the lip landmarks.

:func:`load_avatar` reads the file with pygltflib and decodes, for every mesh with morph targets, the rest
positions and each target's displacements in the avatar's world frame (node transforms, and for a skinned mesh
its skeleton's rest pose, applied), concatenated over the mesh's primitives in order. Target names come from
``mesh.extras.targetNames`` (how three.js, Blender and most exporters write them; a primitive's
``extras.targetNames`` too), else from the VRM expression table (VRM 0.x ``extensions.VRM.blendShapeMaster``,
VRM 1.0 ``extensions.VRMC_vrm.expressions``: the expression binding that target), else ``target<k>``.

Frame and units: glTF's, +Y up, +X the avatar's left, the face looking along +Z (VRM 0.x avatars look along −Z
and are turned round), metres in the file and **millimetres** here (``positions`` and ``deltas`` are in mm).

The **mouth mesh** is the morph-target mesh whose targets displace the most (a head, not its teeth). Its lip
**landmarks** — upper- and lower-lip midpoints, left and right corners, as vertex ids of that mesh — are found
from the displacements alone (:func:`detect_landmarks`), whatever the targets are called, or given by the user.
"""

from __future__ import annotations

import base64
import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Avatar", "MorphMesh", "AvatarError", "LANDMARKS", "load_avatar", "detect_landmarks", "read_gltf_raw",
           "decode_accessor", "node_world_matrices", "append_accessor", "encode_glb"]

LANDMARKS = ("upper_lip", "lower_lip", "left_corner", "right_corner")
_NP = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


class AvatarError(ValueError):
    """An avatar file torchlip cannot drive; the message names the file and the problem."""


@dataclass
class MorphMesh:
    """One glTF mesh with morph targets, as placed in the avatar (mm, the avatar's frame).

    ``positions (V, 3)``, ``deltas (K, V, 3)`` (target ``k``'s displacement at weight 1), ``faces (F, 3)``
    (triangles into the concatenated vertices), ``target_names`` (K), ``default_weights (K,)`` (``mesh.weights``),
    ``nodes``: the nodes that show it; ``named``: whether the names come from the file.
    """

    index: int
    name: str
    nodes: list[int]
    positions: np.ndarray
    deltas: np.ndarray
    faces: np.ndarray
    target_names: list[str]
    default_weights: np.ndarray
    named: bool = True  # names from the file (extras or a VRM table), not made up

    def deform(self, weights: np.ndarray) -> np.ndarray:
        """glTF's morphing rule: ``p = p_0 + Σ_k w_k Δ_k``; ``weights (..., K) -> (..., V, 3)``."""
        return self.positions + np.einsum("...k,kvc->...vc", np.asarray(weights, dtype=np.float64), self.deltas)


@dataclass
class Avatar:
    """What :func:`load_avatar` read: ``meshes`` (with morph targets), ``mouth`` (index into them), ``landmarks``
    (vertex ids of the mouth mesh, in :data:`LANDMARKS` order), ``expressions`` (VRM: name → ``[(mesh, k,
    weight)]``) and the file's ``path``."""

    path: Path
    meshes: list[MorphMesh]
    mouth: int
    landmarks: tuple[int, int, int, int]
    expressions: dict[str, list[tuple[int, int, float]]] = field(default_factory=dict)
    vrm: str | None = None

    @property
    def mouth_mesh(self) -> MorphMesh:
        return self.meshes[self.mouth]

    @property
    def target_names(self) -> list[str]:
        """Names of the mouth mesh's targets: the columns of :func:`torchlip.animation.retargeting.retarget`'s weights."""
        return self.mouth_mesh.target_names

    def landmark_positions(self, weights: np.ndarray | None = None) -> np.ndarray:
        """``(..., 4, 3)`` mm: the landmarks at rest, or deformed by the mouth mesh's ``weights (..., K)``."""
        m = self.mouth_mesh
        ids = list(self.landmarks)
        if weights is None:
            return m.positions[ids]
        return m.positions[ids] + np.einsum("...k,kvc->...vc", np.asarray(weights, dtype=np.float64), m.deltas[:, ids])


# --- raw glTF: JSON and buffers, as in the file -----------------------------------------------------------------


def read_gltf_raw(path: str | os.PathLike) -> tuple[dict, list[bytes], bytes | None]:
    """``(json, buffers, bin_chunk)`` of a ``.glb`` or ``.gltf`` file; errors name the file.

    ``buffers[i]`` holds buffer ``i``'s bytes (a GLB's BIN chunk, a data URI, or a file beside the glTF);
    ``bin_chunk`` is the GLB's BIN chunk as stored (``None`` for ``.gltf``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: avatar file not found")
    data = path.read_bytes()
    bin_chunk = None
    if data[:4] == b"glTF":
        if len(data) < 20:
            raise AvatarError(f"{path}: truncated GLB file")
        version, length = struct.unpack_from("<II", data, 4)
        if version != 2:
            raise AvatarError(f"{path}: GLB version {version}; only glTF 2.0 is supported")
        off, doc = 12, None
        while off + 8 <= min(length, len(data)):
            n, kind = struct.unpack_from("<II", data, off)
            chunk = data[off + 8 : off + 8 + n]
            if kind == 0x4E4F534A:  # JSON
                doc = chunk
            elif kind == 0x004E4942 and bin_chunk is None:  # BIN
                bin_chunk = chunk
            off += 8 + n + (-n % 4)
        if doc is None:
            raise AvatarError(f"{path}: GLB file without a JSON chunk")
        text = doc
    else:
        text = data
    try:
        gltf = json.loads(text.decode("utf-8").rstrip(" \x00"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise AvatarError(f"{path}: not a glTF file (neither a GLB nor glTF JSON: {e})") from None
    if not isinstance(gltf, dict) or not str((gltf.get("asset") or {}).get("version", "")).startswith("2"):
        raise AvatarError(f"{path}: not a glTF 2.0 file (no asset.version 2.0)")
    buffers = []
    for i, b in enumerate(gltf.get("buffers", [])):
        uri = b.get("uri")
        if uri is None:
            if bin_chunk is None:
                raise AvatarError(f"{path}: buffer {i} has no uri and the file has no BIN chunk")
            buffers.append(bin_chunk)
        elif uri.startswith("data:"):
            buffers.append(base64.b64decode(uri.split(",", 1)[1]))
        else:
            from urllib.parse import unquote

            f = path.parent / unquote(uri)
            if not f.is_file():
                raise AvatarError(f"{path}: buffer {i} refers to {uri!r}, which is not beside it")
            buffers.append(f.read_bytes())
    return gltf, buffers, bin_chunk


def decode_accessor(gltf: dict, buffers: list[bytes], i: int) -> np.ndarray:
    """Accessor ``i`` as float64 ``(count, n)`` (``n`` components): strides, normalised integers and sparse
    substitution as glTF 2.0 §3.6 defines them; an accessor without a bufferView is zeros."""
    a = gltf["accessors"][i]
    n, count, ctype = _NCOMP[a["type"]], a["count"], a["componentType"]
    dtype = np.dtype(_NP[ctype]).newbyteorder("<")
    if a.get("bufferView") is None:
        out = np.zeros((count, n))
    else:
        bv = gltf["bufferViews"][a["bufferView"]]
        buf = buffers[bv["buffer"]]
        start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
        stride = bv.get("byteStride") or n * dtype.itemsize
        rows = np.lib.stride_tricks.as_strided(
            np.frombuffer(buf, dtype=np.uint8, count=(count - 1) * stride + n * dtype.itemsize, offset=start),
            shape=(count, n * dtype.itemsize), strides=(stride, 1)) if count else np.zeros((0, n * dtype.itemsize), np.uint8)
        out = np.ascontiguousarray(rows).view(dtype).reshape(count, n).astype(np.float64)
    if a.get("normalized") and ctype != 5126:
        info = np.iinfo(_NP[ctype])
        out = np.maximum(out / info.max, -1.0)
    sp = a.get("sparse")
    if sp:
        idx_bv = gltf["bufferViews"][sp["indices"]["bufferView"]]
        idx = np.frombuffer(buffers[idx_bv["buffer"]], dtype=np.dtype(_NP[sp["indices"]["componentType"]]).newbyteorder("<"),
                            count=sp["count"], offset=idx_bv.get("byteOffset", 0) + sp["indices"].get("byteOffset", 0))
        val_bv = gltf["bufferViews"][sp["values"]["bufferView"]]
        vals = np.frombuffer(buffers[val_bv["buffer"]], dtype=dtype, count=sp["count"] * n,
                             offset=val_bv.get("byteOffset", 0) + sp["values"].get("byteOffset", 0)).reshape(-1, n).astype(np.float64)
        if a.get("normalized") and ctype != 5126:
            vals = np.maximum(vals / np.iinfo(_NP[ctype]).max, -1.0)
        out = out.copy()
        out[idx.astype(np.int64)] = vals
    return out


def _local(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
    M = np.eye(4)
    x, y, z, w = node.get("rotation", [0, 0, 0, 1])
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    M[:3, :3] = R * np.asarray(node.get("scale", [1, 1, 1]), dtype=np.float64)
    M[:3, 3] = node.get("translation", [0, 0, 0])
    return M


def node_world_matrices(gltf: dict) -> list[np.ndarray]:
    """``(4, 4)`` world matrix of every node (parents' transforms applied; a node outside every tree: its own)."""
    nodes = gltf.get("nodes", [])
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    cache: dict[int, np.ndarray] = {}

    def world(i, depth=0):
        if i not in cache:
            if depth > len(nodes):
                raise AvatarError("node hierarchy has a cycle")
            cache[i] = (world(parent[i], depth + 1) if i in parent else np.eye(4)) @ _local(nodes[i])
        return cache[i]

    return [world(i) for i in range(len(nodes))]


# --- the avatar -------------------------------------------------------------------------------------------------


def _names_from_extras(mesh: dict, K: int) -> list[str] | None:
    for holder in [mesh] + list(mesh.get("primitives", [])):
        names = (holder.get("extras") or {}).get("targetNames")
        if isinstance(names, list) and len(names) == K and all(isinstance(s, str) for s in names):
            return list(names)
    return None


def _vrm_expressions(gltf: dict) -> tuple[str | None, dict[str, list[tuple[int, int, float]]]]:
    """VRM expressions → ``[(mesh, target, weight 0–1)]`` (VRM 0.x binds name meshes, 1.0 binds name nodes)."""
    ext = gltf.get("extensions") or {}
    out: dict[str, list[tuple[int, int, float]]] = {}
    if "VRMC_vrm" in ext:
        nodes = gltf.get("nodes", [])
        table = ext["VRMC_vrm"].get("expressions") or {}
        for group in ("preset", "custom"):
            for name, e in (table.get(group) or {}).items():
                binds = [(nodes[b["node"]].get("mesh"), int(b["index"]), float(b.get("weight", 1.0)))
                         for b in e.get("morphTargetBinds", []) if 0 <= b.get("node", -1) < len(nodes)]
                out[name] = [b for b in binds if b[0] is not None]
        return "1.0", out
    if "VRM" in ext:
        for g in ((ext["VRM"].get("blendShapeMaster") or {}).get("blendShapeGroups") or []):
            name = g.get("presetName") if g.get("presetName") not in (None, "", "unknown") else g.get("name")
            out[str(name)] = [(int(b["mesh"]), int(b["index"]), float(b.get("weight", 100.0)) / 100.0)
                              for b in g.get("binds", [])]
        return "0.x", out
    return None, out


def _skin_rest(gltf, buffers, prim, skin: dict, worlds) -> np.ndarray | None:
    """``(V, 4, 4)`` rest-pose skinning matrices of a primitive (``Σ_j w_j · world(joint_j) · inverseBind_j``)."""
    attrs = prim.get("attributes", {})
    if "JOINTS_0" not in attrs or "WEIGHTS_0" not in attrs:
        return None
    joints = decode_accessor(gltf, buffers, attrs["JOINTS_0"]).astype(np.int64)
    weights = decode_accessor(gltf, buffers, attrs["WEIGHTS_0"])
    J = len(skin["joints"])
    ibm = (decode_accessor(gltf, buffers, skin["inverseBindMatrices"]).reshape(J, 4, 4).transpose(0, 2, 1)
           if skin.get("inverseBindMatrices") is not None else np.tile(np.eye(4), (J, 1, 1)))
    jm = np.stack([worlds[j] for j in skin["joints"]]) @ ibm  # (J, 4, 4)
    return np.einsum("vk,vkij->vij", weights, jm[np.clip(joints, 0, J - 1)])


def _read_meshes(gltf: dict, buffers: list[bytes], path: Path):
    """``(vrm, expressions, meshes)``: every morph-target mesh shown by a node, in the avatar's frame (mm)."""
    vrm, expressions = _vrm_expressions(gltf)
    worlds = node_world_matrices(gltf)
    flip = np.diag([-1.0, 1.0, -1.0, 1.0]) if vrm == "0.x" else np.eye(4)  # VRM 0.x faces -Z
    users: dict[int, list[int]] = {}
    for i, n in enumerate(gltf.get("nodes", [])):
        if n.get("mesh") is not None:
            users.setdefault(n["mesh"], []).append(i)
    meshes = []
    for mi, mesh in enumerate(gltf["meshes"]):
        prims = mesh.get("primitives", [])
        K = len(prims[0].get("targets") or []) if prims else 0
        if K == 0 or mi not in users:
            continue
        node = gltf["nodes"][users[mi][0]]
        pos, dls, faces, offset = [], [], [], 0
        for p in prims:
            targets = p.get("targets") or []
            if len(targets) != K:
                raise AvatarError(f"{path}: mesh {mi} has primitives with different numbers of morph targets")
            v = decode_accessor(gltf, buffers, p["attributes"]["POSITION"])
            d = np.stack([decode_accessor(gltf, buffers, t["POSITION"]) if "POSITION" in t else np.zeros_like(v)
                          for t in targets])
            S = _skin_rest(gltf, buffers, p, gltf["skins"][node["skin"]], worlds) if node.get("skin") is not None else None
            if S is None:
                W = flip @ worlds[users[mi][0]]
                v = v @ W[:3, :3].T + W[:3, 3]
                d = d @ W[:3, :3].T
            else:
                S = flip @ S
                v = np.einsum("vij,vj->vi", S[:, :3, :3], v) + S[:, :3, 3]
                d = np.einsum("vij,kvj->kvi", S[:, :3, :3], d)
            if p.get("indices") is not None and p.get("mode", 4) == 4:
                faces.append(decode_accessor(gltf, buffers, p["indices"]).reshape(-1, 3).astype(np.int64) + offset)
            pos.append(v)
            dls.append(d)
            offset += len(v)
        names = _names_from_extras(mesh, K)
        named = names is not None
        if names is None:
            bound = {}
            for ename, binds in expressions.items():
                for m, k, _ in binds:
                    if m == mi:
                        bound.setdefault(k, ename)
            names = [bound.get(k, f"target{k}") for k in range(K)]
            named = bool(bound)
        weights = np.asarray(mesh.get("weights") or [0.0] * K, dtype=np.float64)
        meshes.append(MorphMesh(mi, str(mesh.get("name") or f"mesh{mi}"), users[mi], 1000.0 * np.concatenate(pos),
                                1000.0 * np.concatenate(dls, axis=1), np.concatenate(faces) if faces else np.zeros((0, 3), np.int64),
                                names, weights, named))
    return vrm, expressions, meshes


def load_avatar(path: str | os.PathLike, landmarks=None) -> Avatar:
    """Read an avatar (``.glb``/``.gltf``, e.g. Ready Player Me, VRM, a Blender export) for retargeting.

    Args:
        landmarks: optional 4 vertex ids of the mouth mesh (upper-lip midpoint, lower-lip midpoint, left corner,
            right corner; vertices counted over the mesh's primitives in order), overriding the detection.

    Raises:
        AvatarError: not a glTF file, no meshes, no morph targets, no target that opens the lips, or landmark ids
            out of range — each naming the file.
    """
    path = Path(path)
    gltf, buffers, _ = read_gltf_raw(path)
    try:
        import pygltflib

        pygltflib.GLTF2.from_dict(gltf)  # the structure parses as glTF 2.0
    except ImportError:  # pragma: no cover - a core dependency
        pass
    except Exception as e:
        raise AvatarError(f"{path}: not a valid glTF document ({e})") from None
    if not gltf.get("meshes"):
        raise AvatarError(f"{path}: the glTF has no meshes")
    try:
        vrm, expressions, meshes = _read_meshes(gltf, buffers, path)
    except AvatarError as e:
        raise AvatarError(str(e) if str(e).startswith(str(path)) else f"{path}: {e}") from None
    except (KeyError, TypeError, IndexError, AttributeError, ValueError) as e:  # a malformed file
        raise AvatarError(f"{path}: malformed glTF ({type(e).__name__}: {e})") from None
    if not meshes:
        raise AvatarError(f"{path}: the glTF has no morph targets (blendshapes) on a mesh in the scene; "
                          "export the avatar with its shape keys")
    total = [np.linalg.norm(m.deltas, axis=2).max(0).sum() for m in meshes]
    mouth = int(np.argmax(total))
    m = meshes[mouth]
    if landmarks is None:
        try:
            ids = detect_landmarks(m.positions, m.deltas)
        except ValueError:
            raise AvatarError(f"{path}: no morph target opens the lips of mesh {m.name!r}; its targets are "
                              f"{', '.join(m.target_names)}") from None
    else:
        ids = tuple(int(i) for i in landmarks)
        if len(ids) != 4:
            raise AvatarError(f"{path}: landmarks are 4 vertex ids (upper lip, lower lip, left corner, right corner), got {len(ids)}")
        bad = [i for i in ids if not 0 <= i < len(m.positions)]
        if bad:
            raise AvatarError(f"{path}: landmark vertex id(s) {bad} out of range: mesh {m.name!r} has {len(m.positions)} vertices")
    return Avatar(path, meshes, mouth, ids, expressions, vrm)


def detect_landmarks(positions: np.ndarray, deltas: np.ndarray) -> tuple[int, int, int, int]:
    """Upper/lower-lip midpoints and left/right corners from the targets' displacements alone.

    The lips are vertices that lie close together at rest, one above the other, and that a target pulls apart:
    skin stretches (two nearby skin vertices part in proportion to their distance), lips part whatever their
    distance. For near-vertical vertex pairs ``(a, b)`` (``a`` above ``b``, within ``r`` of each other with x
    distances counted 3 times and z distances twice, ``r`` = 8 % of the
    displaced region's width ``e``) the parting ``s_k = (Δ_k[a] − Δ_k[b])_y / (|p_a − p_b| + 0.01 e)``; the
    target ``k*`` with the largest parting (at least 2: lips, not stretching skin) and its pairs with ``s ≥ ¼ max s``
    that chain (midpoints within ``r/2``) to the most parted one trace the lip line, whose extreme pairs in x are
    the corners (+X: the left one); half-way between them the most parted pair gives the midpoints.

    Args:
        positions: ``(V, 3)``; deltas: ``(K, V, 3)``. Raises ``ValueError`` when no target parts two vertices.
    """
    from scipy.spatial import cKDTree

    mag = np.linalg.norm(deltas, axis=2).max(0)  # (V,)
    if not mag.max() > 0:
        raise ValueError("no target displaces a vertex")
    cand = np.flatnonzero(mag > 0.02 * mag.max())
    P = positions[cand]
    extent = float(np.ptp(P[:, 0])) or float(np.ptp(P, axis=0).max())
    r = 0.08 * max(extent, 1e-9)
    pairs = cKDTree(P * [3.0, 1.0, 2.0]).query_pairs(r, output_type="ndarray")  # near-vertical pairs only
    if len(pairs) == 0:
        raise ValueError("no vertex pairs")
    a, b = cand[pairs[:, 0]], cand[pairs[:, 1]]
    swap = positions[a, 1] < positions[b, 1]
    a, b = np.where(swap, b, a), np.where(swap, a, b)  # a above b
    denom = np.linalg.norm(positions[a] - positions[b], axis=1) + 0.01 * extent
    dy = np.ascontiguousarray(deltas[:, :, 1])  # (K, V)
    best = [float(((d[a] - d[b]) / denom).max()) if len(a) else 0.0 for d in dy]
    k_best = int(np.argmax(best))  # one target at a time: (K, pairs) would not fit for a real head
    s = (dy[k_best][a] - dy[k_best][b]) / denom  # parting per rest distance
    if not len(a) or not s.max() >= 2.0:  # skin stretches (parting ~ strain < 1); lips part by more than twice their distance
        raise ValueError("no target parts the lips")
    order = np.argsort(-s, kind="stable")
    _, first = np.unique(a[order], return_index=True)
    line = order[first]  # each upper vertex with its most parted partner
    line = line[s[line] >= 0.25 * s.max()]
    # the mouth: the chain of parting pairs (midpoints within r/2 of each other) that holds the most parted one
    from scipy.sparse.csgraph import connected_components

    centre = 0.5 * (positions[a[line]] + positions[b[line]])
    links = cKDTree(centre).query_pairs(0.5 * r, output_type="ndarray")
    from scipy.sparse import coo_matrix

    graph = coo_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(len(line), len(line)))
    _, comp = connected_components(graph, directed=False)
    line = line[comp == comp[np.argmax(s[line])]]
    xs = 0.5 * (positions[a[line], 0] + positions[b[line], 0])
    left, right = line[np.argmax(xs)], line[np.argmin(xs)]
    xc = 0.5 * (xs.max() + xs.min())
    half = 0.5 * (xs.max() - xs.min())
    near = line[np.abs(xs - xc) <= 0.15 * half + 1e-12]
    if len(near) == 0:
        near = line[[np.argmin(np.abs(xs - xc))]]
    mid = near[np.argmax(s[near])]
    return int(a[mid]), int(b[mid]), int(a[left]), int(a[right])


# --- writing: accessors appended to a buffer, GLB encoding ------------------------------------------------------


def append_accessor(gltf: dict, blob: bytearray, array: np.ndarray, ctype: int, atype: str, buffer: int = 0,
                    target: int | None = None, minmax: bool = False) -> int:
    """Append ``array`` to ``blob`` (4-byte aligned) as a new bufferView of ``buffer`` and a new accessor of
    ``gltf``; returns the accessor's index. Nothing already in ``gltf`` or ``blob`` changes."""
    data = np.ascontiguousarray(array, dtype=np.dtype(_NP[ctype]).newbyteorder("<"))
    blob.extend(b"\x00" * (-len(blob) % 4))
    view = {"buffer": buffer, "byteOffset": len(blob), "byteLength": data.nbytes}
    if target is not None:
        view["target"] = target
    gltf.setdefault("bufferViews", []).append(view)
    blob.extend(data.tobytes())
    flat = data.reshape(len(data), -1)
    acc = {"bufferView": len(gltf["bufferViews"]) - 1, "componentType": ctype, "count": len(data), "type": atype}
    if minmax:
        acc["min"] = [float(x) if ctype == 5126 else int(x) for x in flat.min(0)]
        acc["max"] = [float(x) if ctype == 5126 else int(x) for x in flat.max(0)]
    gltf.setdefault("accessors", []).append(acc)
    return len(gltf["accessors"]) - 1


def encode_glb(gltf: dict, bin_chunk: bytes | None) -> bytes:
    """A GLB file: the 12-byte header, the JSON chunk (space-padded) and the BIN chunk (zero-padded)."""
    text = json.dumps(gltf, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    if bin_chunk is not None:
        b = bytes(bin_chunk) + b"\x00" * (-len(bin_chunk) % 4)
        chunks += struct.pack("<II", len(b), 0x004E4942) + b
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks
