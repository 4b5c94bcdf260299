r"""Retargeting: a lip trajectory (mm) → morph-target weights of the user's own avatar, and the avatar written
back with that animation.

1. **Measure** (:func:`measure`): the avatar's lip landmarks (:mod:`torchlip.animation.avatar`) give its mouth
   features at rest and per unit weight of every target ``k``: opening ``(p_u − p_l)_y``, width
   ``(p_L − p_R)_x`` and protrusion ``((p_u + p_l)/2)_z``, so ``f(w) = f_0 + A w`` exactly (morphing is linear).
   The avatar's **closed** opening is its rest opening, or less where targets can close further (never below 0,
   lips touching); its **open** opening is the rest plus the largest opening one target makes (``jawOpen``,
   ``viseme_aa``, VRM's ``aa``: whatever the geometry says).
2. **Scale** (:func:`avatar_targets`): the speaker's range (``lip_calibration``: ``{name: {closed, rest, open}}``
   mm, a model's ``model.json``; estimated from the trajectory's own 5th/50th/95th percentiles when absent) onto
   the avatar's: ``o' = c_a + (o − c_s)/(o_s − c_s) · (o_a − c_a)`` (at least ``c_a``); width and protrusion move
   about the avatar's rest as the speaker's move about theirs, scaled by the ratio of rest mouth widths.
3. **Solve** (:func:`torchlip.functional.retarget.box_qp`): per frame the least-squares fit of ``A w_t`` to the
   wanted change, weights in [0, 1], a ridge (a small weight on every target, a little more on those that deform
   more of the mesh: the fewest, strongest targets win), and smoothness ``λ = (τ · fps)²`` over frames (``τ`` = ``smoothing`` s) — one batched,
   differentiable tensor solve.

:func:`write_retargeted` adds the weights to the avatar's own file as a glTF morph-target animation
(``channels[].target.path = "weights"`` on every node that shows a driven mesh; other meshes' targets of the same
name follow, e.g. Ready Player Me's teeth); every existing JSON entry and buffer byte is kept.
"""

from __future__ import annotations

import base64
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from torchlip.animation.avatar import Avatar, AvatarError, append_accessor, encode_glb, load_avatar, read_gltf_raw

__all__ = ["FEATURES", "MouthGeometry", "mouth_features", "measure", "avatar_targets", "retarget", "write_retargeted",
           "animate_avatar"]

FEATURES = ("opening", "width", "protrusion")
_FEATURE_WEIGHTS = (4.0, 1.0, 1.0)  # the opening counts most: a closure must close
_MISSING = 0.25  # weight of a feature the trajectory lacks (held at the avatar's rest)


def mouth_features(landmarks):
    """``(..., 4, 3)`` landmark positions (upper lip, lower lip, left corner, right corner) → ``(..., 3)`` opening,
    width, protrusion (mm). Works on NumPy arrays and tensors alike."""
    u, lo, left, right = landmarks[..., 0, :], landmarks[..., 1, :], landmarks[..., 2, :], landmarks[..., 3, :]
    op = u[..., 1] - lo[..., 1]
    wd = left[..., 0] - right[..., 0]
    pr = 0.5 * (u[..., 2] + lo[..., 2])
    return torch.stack([op, wd, pr], -1) if isinstance(op, Tensor) else np.stack([op, wd, pr], -1)


@dataclass
class MouthGeometry:
    """What the avatar's mouth targets do: ``rest (3,)`` features (mm), ``A (3, K)`` change per unit weight,
    ``closed``/``open`` openings (mm), ``cost (K,)`` mean squared displacement of each target (mm²), ``names``."""

    rest: np.ndarray
    A: np.ndarray
    closed: float
    open: float
    cost: np.ndarray
    names: list[str]


def measure(avatar: Avatar) -> MouthGeometry:
    """Measure the mouth targets of ``avatar`` at its landmarks (module docstring); raises :class:`AvatarError`
    naming the targets found when none opens the mouth."""
    m = avatar.mouth_mesh
    ids = list(avatar.landmarks)
    rest = mouth_features(m.positions[ids])
    A = (mouth_features(m.positions[ids][None] + m.deltas[:, ids]) - rest).T  # (3, K)
    opens = A[0]
    moved = np.linalg.norm(m.deltas, axis=2)  # (K, V)
    if not opens.max() > 0.05 * moved.max():  # the lips part by a twentieth of the largest displacement, at least
        raise AvatarError(f"{avatar.path}: no usable mouth targets: none of the targets of mesh {m.name!r} opens the "
                          f"lips at the landmarks {ids} (targets: {', '.join(m.target_names)})")
    closed = min(float(rest[0]), max(0.0, float(rest[0] + np.minimum(opens, 0).sum())))
    region = moved.max(0) > 0
    cost = (moved[:, region] ** 2).mean(1)
    return MouthGeometry(rest, A, closed, float(rest[0] + opens.max()), cost, list(m.target_names))


def _calibration(values: Tensor, names, calibration: dict | None) -> dict:
    """The given calibration, its missing features estimated from the trajectory's own percentiles."""
    given = dict(calibration or {})
    if all(n in given for n in names if n in FEATURES):
        return given
    from torchlip.features.lips import lip_calibration

    return {**lip_calibration([values.detach()], list(names)), **given}


def avatar_targets(values: Tensor, names, geometry: MouthGeometry, calibration: dict | None = None):
    """The wanted feature change from the avatar's rest, ``(T, 3)`` (opening, width, protrusion; mm), and which
    of the three the trajectory has, ``(3,)`` bool. ``values (T, D)``: the speaker's features, columns ``names``."""
    names = list(names)
    cal = _calibration(values, names, calibration)
    T = values.shape[0]
    out = values.new_zeros(T, 3)
    present = torch.zeros(3, dtype=torch.bool)
    rest = geometry.rest
    size = 1.0
    if "width" in names and "width" in cal and float(cal["width"]["rest"]) > 0:
        size = float(rest[1]) / float(cal["width"]["rest"])
    for j, feat in enumerate(FEATURES):
        if feat not in names:
            continue
        x = values[:, names.index(feat)]
        c = cal[feat]
        present[j] = True
        if feat == "opening":
            span = float(c["open"]) - float(c["closed"])
            if not span > 0:
                raise ValueError(f"the speaker's opening range is empty (closed {c['closed']}, open {c['open']} mm)")
            o = geometry.closed + (x - float(c["closed"])) / span * (geometry.open - geometry.closed)
            out[:, 0] = o.clamp_min(geometry.closed) - float(rest[0])
        else:
            out[:, j] = (x - float(c["rest"])) * size
    return out, present


def retarget(avatar, trajectory, names=None, frame_rate: float | None = None, calibration: dict | None = None, *,
             landmarks=None, smoothing: float = 0.01, ridge: float = 0.02) -> Tensor:
    r"""Morph-target weights ``(T, K)`` of the avatar's mouth mesh (columns :attr:`Avatar.target_names`) that make
    the avatar's lips follow ``trajectory``.

    Args:
        avatar: an :class:`~torchlip.animation.avatar.Avatar` or the path of a ``.glb``/``.gltf``.
        trajectory: ``(T, D)`` lip features in mm (columns ``names``, from ``opening``, ``width``,
            ``protrusion``; others are ignored), or a :class:`~torchlip.synthesis.Synthesis` (its trajectory,
            names, frame rate and the model's ``lip_calibration``).
        frame_rate: frames per second of ``trajectory`` (for the smoothness).
        calibration: the speaker's ``{name: {"closed", "rest", "open"}}`` (mm); a feature it lacks (or all, by
            default) is estimated from the trajectory's own 5th/50th/95th percentiles.
        landmarks: 4 vertex ids overriding the detected ones (with a path).
        smoothing: ``τ`` in seconds; ``λ = (τ · frame_rate)²``.
        ridge: scale of the per-target ridge ``ρ_k = ridge · (1 + 0.1 cost_k / mean cost)``: fewest, strongest targets,
            then the least deformation.

    Differentiable in ``trajectory``.
    """
    if not isinstance(avatar, Avatar):
        avatar = load_avatar(avatar, landmarks=landmarks)
    if hasattr(trajectory, "trajectory") and hasattr(trajectory, "frame_rate"):
        syn = trajectory
        trajectory = syn.trajectory
        names = names or tuple(syn.feature_names)
        frame_rate = frame_rate or float(syn.frame_rate)
        calibration = calibration if calibration is not None else getattr(syn, "lip_calibration", None)
    values = torch.as_tensor(trajectory)
    if not values.is_floating_point():
        values = values.double()
    if values.dim() != 2 or values.shape[0] == 0:
        raise ValueError(f"retarget: the trajectory must be (T, D) with T >= 1, got {tuple(values.shape)}")
    names = tuple(names or ("opening", "width")[: values.shape[1]])
    if len(names) != values.shape[1]:
        raise ValueError(f"retarget: {values.shape[1]} trajectory columns but {len(names)} names {list(names)}")
    if "opening" not in names:
        raise ValueError(f"retarget: the trajectory needs an 'opening' column (it has {list(names)})")
    if not torch.isfinite(values).all():
        raise ValueError("retarget: the trajectory holds NaN or inf")
    if frame_rate is None or not frame_rate > 0:
        raise ValueError("retarget: frame_rate must be > 0")
    from torchlip.functional.retarget import retarget_weights

    geo = measure(avatar)
    targets, present = avatar_targets(values.double(), names, geo, calibration)
    scale = 1.0 / max(geo.open - geo.closed, 1e-9)
    s = torch.tensor(_FEATURE_WEIGHTS, dtype=torch.float64) * scale * torch.where(present, 1.0, _MISSING)
    cost = torch.as_tensor(geo.cost, dtype=torch.float64)
    rho = ridge * (1.0 + 0.1 * cost / cost.mean().clamp_min(1e-30))
    W = retarget_weights(torch.as_tensor(geo.A, dtype=torch.float64), targets, s, rho, (smoothing * float(frame_rate)) ** 2)
    return W.to(values.dtype)


def _columns(avatar: Avatar, mesh, K: int) -> list[int | None]:
    """For each target of ``mesh``: the column of the weights that drives it, or ``None`` (held at its default)."""
    if mesh is avatar.mouth_mesh:
        return list(range(K))
    import re

    if not (mesh.named and avatar.mouth_mesh.named):
        return [None] * K
    own = {n: i for i, n in enumerate(avatar.target_names) if not re.fullmatch(r"target\d+", n)}
    return [own.get(n) for n in mesh.target_names]


def write_retargeted(avatar: Avatar, weights, fps: float, out: str | os.PathLike, name: str = "torchlip") -> Path:
    """Write ``avatar``'s own file to ``out`` (``.glb`` or ``.gltf``) with one animation added: ``weights (T, K)``
    (columns :attr:`Avatar.target_names`) at ``fps``, LINEAR, on every node that shows a driven mesh.

    Every original JSON entry, buffer and byte is kept (a GLB's BIN chunk grows at its end; a ``.gltf`` gets one
    more buffer as a data URI; a buffer file beside a ``.gltf`` is referred to from the new location). Atomic.
    """
    from torchlip.io import atomic_write_bytes, atomic_write_text

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".glb", ".gltf"):
        raise ValueError(f"{out}: an animated avatar is written as .glb or .gltf")
    W = np.asarray(torch.as_tensor(weights).detach().cpu().double().numpy())
    K = len(avatar.target_names)
    if W.ndim != 2 or W.shape[1] != K or len(W) == 0:
        raise ValueError(f"write_retargeted: weights must be (T, {K}) with T >= 1, got {W.shape}")
    if not np.isfinite(W).all():
        raise ValueError("write_retargeted: the weights hold NaN or inf")
    if not fps > 0:
        raise ValueError("write_retargeted: fps must be > 0")
    gltf, buffers, bin_chunk = read_gltf_raw(avatar.path)
    src_glb = bin_chunk is not None and bool(gltf.get("buffers")) and gltf["buffers"][0].get("uri") is None
    for b in gltf.get("buffers", []):  # a file beside the input: refer to it from where the output goes
        uri = b.get("uri")
        if uri and not uri.startswith("data:") and "://" not in uri:
            from urllib.parse import quote, unquote

            target = (avatar.path.parent / unquote(uri)).resolve()
            b["uri"] = quote(os.path.relpath(target, out.resolve().parent).replace(os.sep, "/"))
    blob = bytearray()
    if suffix == ".glb":
        if src_glb:
            index = 0
            blob.extend(bin_chunk[: gltf["buffers"][0]["byteLength"]])
        else:  # the BIN chunk must be buffer 0: shift the others
            index = 0
            for v in gltf.get("bufferViews", []):
                v["buffer"] += 1
            gltf["buffers"] = [{"byteLength": 0}] + gltf.get("buffers", [])
    else:
        if src_glb:
            gltf["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(
                bin_chunk[: gltf["buffers"][0]["byteLength"]]).decode("ascii")
        index = len(gltf.setdefault("buffers", []))
        gltf["buffers"].append({"byteLength": 0})
    times = append_accessor(gltf, blob, np.arange(len(W)) / fps, 5126, "SCALAR", buffer=index, minmax=True)
    samplers, channels = [], []
    for mesh in avatar.meshes:
        cols = _columns(avatar, mesh, len(mesh.target_names))
        if all(c is None for c in cols):
            continue
        track = np.stack([W[:, c] if c is not None else np.full(len(W), mesh.default_weights[k])
                          for k, c in enumerate(cols)], 1)  # (T, K_mesh)
        acc = append_accessor(gltf, blob, track.reshape(-1), 5126, "SCALAR", buffer=index)
        for node in mesh.nodes:
            samplers.append({"input": times, "output": acc, "interpolation": "LINEAR"})
            channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": "weights"}})
    blob.extend(b"\x00" * (-len(blob) % 4))
    gltf["buffers"][index]["byteLength"] = len(blob)
    gltf.setdefault("animations", []).append({
        "name": name, "samplers": samplers, "channels": channels,
        "extras": {"torchlip": {"fps": float(fps), "frames": int(len(W)), "targets": list(avatar.target_names)}}})
    if suffix == ".glb":
        atomic_write_bytes(out, encode_glb(gltf, bytes(blob)))
    else:
        gltf["buffers"][index]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode("ascii")
        atomic_write_text(out, json.dumps(gltf, indent=1, ensure_ascii=False) + "\n")
    return out


def animate_avatar(avatar, values, names, frame_rate: float, out: str | os.PathLike, fps: float,
                   calibration: dict | None = None) -> int:
    """``torchlip animate --avatar``: resample the trajectory ``values (T, D)`` (mm, ``frame_rate``) to ``fps``,
    retarget it onto ``avatar`` (an :class:`Avatar`) and write ``out``; returns the number of frames written."""
    from torchlip.animation.rig import resample

    feats = resample(torch.as_tensor(np.asarray(values), dtype=torch.float64), frame_rate, fps)
    W = retarget(avatar, feats, names, fps, calibration)
    write_retargeted(avatar, W, fps, out)
    return len(W)
