"""Linear blend skinning (the seed's eq. 12) and distance-based skinning weights.

Coordinates: vertices and control points share the mesh's frame and unit (see
:mod:`torchlip.animation.rig` for the conventions torchlip uses: right-handed, +Y up, +Z out of the face).
Transforms act on column vectors in homogeneous coordinates, ``v' = M [v; 1]``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "skin",
    "skin_loop",
    "translations_to_transforms",
    "falloff",
    "control_point_weights",
    "top_k_weights",
]

# Frames per matrix product when skinning.
DEFAULT_CHUNK = 1024


def _check_skin_args(vertices: Tensor, weights: Tensor, transforms: Tensor) -> int:
    if vertices.dim() != 2 or vertices.shape[-1] != 3:
        raise ValueError(f"skin: vertices must be (V, 3), got {tuple(vertices.shape)}")
    if weights.dim() != 2 or weights.shape[0] != vertices.shape[0]:
        raise ValueError(
            f"skin: weights must be (V, n) with V = {vertices.shape[0]}, got {tuple(weights.shape)}"
        )
    n = weights.shape[1]
    if transforms.dim() < 3 or transforms.shape[-3] != n or transforms.shape[-1] != 4 or transforms.shape[-2] not in (3, 4):
        raise ValueError(
            f"skin: transforms must be (..., n, 4, 4) or (..., n, 3, 4) with n = {n}, got {tuple(transforms.shape)}"
        )
    return n


def skin(
    vertices: Tensor,
    weights: Tensor,
    transforms: Tensor,
    chunk: int | None = DEFAULT_CHUNK,
    out: Tensor | None = None,
) -> Tensor:
    r"""Linear blend skinning, batched over frames (the seed's eq. 12).

    .. math::  v'_{f,v} = \sum_i w_{v,i}\, M_{f,i} \begin{bmatrix} v \\ 1 \end{bmatrix}

    Args:
        vertices: ``(V, 3)`` rest positions.
        weights: ``(V, n)`` skinning weights (rows normally sum to 1; not enforced).
        transforms: ``(..., n, 4, 4)`` or ``(..., n, 3, 4)`` per-frame bone transforms ``M_{f,i}``
            (any leading dims: frames, sequences). Only the top three rows are used.
        chunk: frames per matrix product; bounds the working memory for long sequences. ``None``: one product.
        out: optional preallocated ``(..., V, 3)`` result (only without autograd).

    Returns:
        ``(..., V, 3)`` skinned positions, in the promoted dtype of ``vertices`` and ``transforms``.

    With ``\bar v = [v; 1]``, the weighted rest positions ``X_{v,(i,j)} = w_{v,i} \bar v_j`` (``(V, 4n)``)
    are formed once, then ``K = X^T \otimes I_3`` (``(12n, 3V)``), so that each chunk of frames is a single
    matrix product ``M_{(f),(i,j,c)} K`` that writes the ``(F, V·3)`` result in place; the working memory
    besides the result is ``K`` (``36 n V`` numbers), whatever the number of frames.
    Differentiable in ``transforms``, ``weights`` and ``vertices``.
    """
    n = _check_skin_args(vertices, weights, transforms)
    lead = transforms.shape[:-3]
    dtype = torch.promote_types(transforms.dtype, vertices.dtype)
    V = vertices.shape[0]
    vh = torch.cat([vertices, vertices.new_ones(V, 1)], dim=1).to(dtype)  # (V, 4)
    X = weights.to(dtype)[:, :, None] * vh[:, None, :]  # (V, n, 4)
    eye3 = torch.eye(3, dtype=dtype, device=X.device)
    K = torch.einsum("vij,cd->ijcvd", X, eye3).reshape(12 * n, 3 * V)
    # (..., n, 3, 4) -> (F, 12n), columns ordered (i, j, c): M_{f,i}[c, j].
    M = transforms[..., :3, :].to(dtype).reshape(-1, n, 3, 4).permute(0, 1, 3, 2).reshape(-1, 12 * n)
    F = M.shape[0]
    step = max(F, 1) if chunk is None else max(1, int(chunk))
    if torch.is_grad_enabled() and (M.requires_grad or K.requires_grad):
        if out is not None:
            raise ValueError("skin: out= cannot be used when gradients are required")
        res = torch.cat([M[s : s + step] @ K for s in range(0, F, step)]) if F > step else M @ K
        return res.reshape(*lead, V, 3)
    if out is None:
        out = M.new_empty(*lead, V, 3)
    elif out.shape != (*lead, V, 3) or out.dtype != dtype or not out.is_contiguous():
        raise ValueError(f"skin: out must be a contiguous {dtype} tensor of shape {(*lead, V, 3)}")
    flat = out.view(F, 3 * V)
    for s in range(0, F, step):
        torch.mm(M[s : s + step], K, out=flat[s : s + step])
    return out


def skin_loop(vertices: Tensor, weights: Tensor, transforms: Tensor) -> Tensor:
    r"""Reference: eq. 12 frame by frame, ``v' = \sum_i w_i M_i v`` as a Python loop over frames.

    Same arguments and result as :func:`skin`; each frame blends the ``n`` transforms per vertex
    (``(V, 3, 4)``) and applies them. Used as the baseline of the benchmark.
    """
    n = _check_skin_args(vertices, weights, transforms)
    lead = transforms.shape[:-3]
    M = transforms[..., :3, :].reshape(-1, n, 3, 4)
    vh = torch.cat([vertices, vertices.new_ones(vertices.shape[0], 1)], dim=1).to(M.dtype)
    w = weights.to(M.dtype)
    frames = []
    for f in range(M.shape[0]):
        blended = torch.einsum("vi,irc->vrc", w, M[f])  # (V, 3, 4)
        frames.append(torch.einsum("vrc,vc->vr", blended, vh))
    return torch.stack(frames).reshape(*lead, vertices.shape[0], 3)


def translations_to_transforms(translations: Tensor) -> Tensor:
    """``(..., n, 3)`` translations → ``(..., n, 4, 4)`` homogeneous transforms ``[[I, t], [0, 1]]``."""
    if translations.shape[-1] != 3:
        raise ValueError(f"translations must be (..., n, 3), got {tuple(translations.shape)}")
    eye = torch.eye(4, dtype=translations.dtype, device=translations.device)
    M = eye.expand(*translations.shape[:-1], 4, 4).clone()
    M[..., :3, 3] = translations
    return M


def falloff(distance: Tensor, radius: Tensor | float, kind: str = "gaussian", power: float = 2.0) -> Tensor:
    r"""Influence ``s(d) ∈ [0, 1]`` of a control point at distance ``d``: 1 at the point, 0 at and beyond ``r``.

    * ``"gaussian"``: a Gaussian of standard deviation ``σ = r/2``, shifted and rescaled so it reaches 0 at
      the radius: ``s = (g(d) − g(r)) / (1 − g(r))``, ``g(d) = exp(−d² / 2σ²)``.
    * ``"inverse"``: Shepard's inverse-distance weighting between the point and the rim of its radius,
      ``s = d^{−p} / (d^{−p} + (r − d)^{−p}) = (r − d)^p / ((r − d)^p + d^p)`` (``p`` = ``power``);
      ``s(r/2) = 1/2``.

    Args:
        distance: ``(..., n)`` distances (mesh units).
        radius: ``(n,)`` or scalar radius of each control point (mesh units), > 0.

    Returns:
        ``(..., n)`` influences, continuous in ``d``.
    """
    r = torch.as_tensor(radius, dtype=distance.dtype, device=distance.device)
    if bool((r <= 0).any()):
        raise ValueError("falloff: radius must be > 0")
    d = distance.clamp(min=0)
    inside = d < r
    if kind == "gaussian":
        sigma = r / 2
        g = torch.exp(-0.5 * (d / sigma) ** 2)
        g_r = torch.exp(torch.tensor(-2.0, dtype=d.dtype, device=d.device))  # g(r) with σ = r/2
        s = (g - g_r) / (1 - g_r)
    elif kind == "inverse":
        a = (r - d).clamp(min=0) ** power
        s = a / (a + d**power)
    else:
        raise ValueError(f"falloff: kind must be 'gaussian' or 'inverse', got {kind!r}")
    return torch.where(inside, s, torch.zeros_like(d))


def top_k_weights(weights: Tensor, k: int) -> Tensor:
    """Keep the ``k`` largest weights of each row of ``(V, m)`` and renormalise them to sum to 1.

    glTF allows four influences per vertex (``JOINTS_0``/``WEIGHTS_0``), hence ``k = 4`` for export.
    """
    if k <= 0:
        raise ValueError(f"top_k_weights: k must be >= 1, got {k}")
    if k >= weights.shape[-1]:
        return weights
    vals, idx = torch.topk(weights, k, dim=-1)
    kept = torch.zeros_like(weights).scatter(-1, idx, vals)
    return kept / kept.sum(-1, keepdim=True)


def control_point_weights(
    distance: Tensor,
    radius: Tensor | float,
    kind: str = "gaussian",
    power: float = 2.0,
    top_k: int | None = 4,
) -> Tensor:
    r"""Skinning weights from each vertex's distance to the control points, plus an identity "head" bone.

    With influences ``s_i = falloff(d_i)`` (:func:`falloff`):

    .. math::  w_i = \frac{s_i}{\max(1, \sum_j s_j)}, \qquad w_{head} = 1 - \sum_i w_i

    so a vertex at a control point follows it fully, a vertex outside every radius has ``w_head = 1`` and
    stays where it is, and the weights of a vertex sum to 1. ``top_k`` keeps the ``k`` largest of the
    ``n + 1`` weights per vertex (renormalised); ``None`` keeps all.

    Args:
        distance: ``(V, n)`` distance of each vertex to each control point (mesh units), e.g.
            ``torch.cdist(vertices, points)`` or geodesic distances along the mesh.
        radius: ``(n,)`` or scalar radius of influence (mesh units).

    Returns:
        ``(V, n + 1)`` weights; column ``n`` is the head bone.
    """
    if distance.dim() != 2:
        raise ValueError(f"control_point_weights: distance must be (V, n), got {tuple(distance.shape)}")
    s = falloff(distance, radius, kind, power)
    w = s / s.sum(-1, keepdim=True).clamp(min=1)
    w = torch.cat([w, (1 - w.sum(-1, keepdim=True)).clamp(min=0)], dim=-1)
    if top_k is not None:
        w = top_k_weights(w, top_k)
    return w
