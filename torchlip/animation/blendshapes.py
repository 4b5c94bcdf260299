r"""ARKit's 52 blendshapes from a lip trajectory: a documented, frame-local, differentiable mapping.

    from torchlip.animation.blendshapes import ARKIT_NAMES, arkit_weights

    w = arkit_weights(trajectory, ("opening", "protrusion"), calibration)   # (T, D) mm -> (T, 52) in [0, 1]
    w[:, ARKIT_NAMES.index("jawOpen")]

:data:`ARKIT_NAMES` are Apple's ``ARFaceAnchor.BlendShapeLocation`` names in Apple's spelling and documented
order (left eye, right eye, mouth and jaw, eyebrows, cheeks, nose, tongue) — the order of Azure's blend shapes
(its "facial positions" table, whose first 52 entries are these) and of Unreal's ``EARFaceBlendShape``.

**Normalised lip features.** The speaker's calibration ``{feature: {"closed", "rest", "open"}}`` (mm; the P5 /
P50 / P95 of its training data, :func:`torchlip.features.lips.lip_calibration`, a model's ``model.json``
``"lip_calibration"``) scales each feature of a frame to ``[0, 1]`` (``clip`` clamps to ``[0, 1]``):

.. math::

    o = \mathrm{clip}\Big(\frac{x_o - o_{closed}}{o_{open} - o_{closed}}\Big)
    \qquad\text{(opening)}

    p = \mathrm{clip}\Big(\frac{x_p - p_{rest}}{p_{open} - p_{rest}}\Big), \quad
    n = \mathrm{clip}\Big(\frac{w_{rest} - x_w}{w_{rest} - w_{closed}}\Big), \quad
    s = \mathrm{clip}\Big(\frac{x_w - w_{rest}}{w_{open} - w_{rest}}\Big)

(protrusion beyond rest, width narrowed below rest, width widened above rest), the rounding
``r = max(p, n)`` of the features the trajectory has (0 without protrusion and width, ``s = 0`` without width),
and the closure degree

.. math::  c = 1 - S(o / o_c), \qquad S(x) = 3x^2 - 2x^3 \text{ on } [0, 1] \text{ (smoothstep)}, \quad o_c = 0.3

so ``c = 1`` with the lips at the speaker's closed value, ``c = 1/2`` at ``o = 0.15`` (the closing threshold
of :func:`torchlip.metrics.closure_thresholds`), ``c = 0`` from ``o = 0.3`` (its opening threshold) up.
Without a calibration, :data:`DEFAULT_CALIBRATION` (a human inner-lip opening of 0–12 mm, width 50 ± 6 mm,
protrusion 0–4 mm) is used. Every quantity of frame ``t`` depends on frame ``t`` alone.

**The mapping** (gains in :data:`GAINS`; every other shape is 0):

.. math::

    \mathrm{jawOpen} = J\,o + J_c\,c, \qquad \mathrm{mouthClose} = J_c\,c, \qquad
    \mathrm{mouthPressLeft} = \mathrm{mouthPressRight} = P\,c

    \mathrm{mouthPucker} = r\,(1 - o), \qquad \mathrm{mouthFunnel} = r\,o, \qquad
    \mathrm{mouthStretchLeft} = \mathrm{mouthStretchRight} = S_w\,s

At a closure the jaw stays slightly open (``J_c``) and ``mouthClose`` equals ``jawOpen``: ARKit's convention
for lips sealed over an open jaw; the lips press (``mouthPress``). Rounded lips pucker when nearly closed and
funnel when open. ``J = 0.6`` keeps the speaker's P95 opening at a speaking (not a yawning) jaw.
"""

from __future__ import annotations

from typing import Mapping, Optional, Sequence

import torch
from torch import Tensor

__all__ = ["ARKIT_NAMES", "DEFAULT_CALIBRATION", "GAINS", "CLOSURE_FRACTION", "lip_fractions", "arkit_weights",
           "smoothstep"]

ARKIT_NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft",
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight",
    "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight",
    "noseSneerLeft", "noseSneerRight",
    "tongueOut",
)

DEFAULT_CALIBRATION: dict = {
    "opening": {"closed": 0.0, "rest": 3.0, "open": 12.0},
    "width": {"closed": 44.0, "rest": 50.0, "open": 56.0},
    "protrusion": {"closed": -2.0, "rest": 0.0, "open": 4.0},
}

GAINS: dict = {"jaw": 0.6, "jaw_at_closure": 0.08, "press": 0.35, "stretch": 0.5}
CLOSURE_FRACTION = 0.3  # o_c: the opening fraction from which the lips count as apart


def smoothstep(x: Tensor) -> Tensor:
    """``3x² − 2x³`` of ``x`` clamped to ``[0, 1]`` (0 below, 1 above; continuous first derivative)."""
    x = x.clamp(0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _range(calibration: Mapping, name: str) -> tuple[float, float, float]:
    c = calibration.get(name) or DEFAULT_CALIBRATION[name]
    try:
        lo, mid, hi = float(c["closed"]), float(c["rest"]), float(c["open"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"calibration of {name!r}: expected {{'closed', 'rest', 'open'}} in mm, got {c!r}") from None
    if not lo <= mid <= hi or not lo < hi:
        raise ValueError(f"calibration of {name!r}: expected closed <= rest <= open with closed < open, got {c!r}")
    return lo, mid, hi


def lip_fractions(trajectory: Tensor, names: Sequence[str], calibration: Optional[Mapping] = None) -> dict:
    """The normalised features of the module docstring, each ``(..., T)`` in ``[0, 1]``: ``opening`` (o),
    ``rounding`` (r), ``spread`` (s), ``closure`` (c).

    ``trajectory (..., T, D)`` in mm, columns ``names`` (needs ``opening``; ``protrusion`` and ``width`` are used
    where present, other columns are ignored)."""
    x = torch.as_tensor(trajectory)
    if not x.dtype.is_floating_point:
        x = x.double()
    names = list(names)
    if x.dim() < 2 or x.shape[-1] != len(names):
        raise ValueError(f"trajectory: expected shape (..., T, {len(names)}) for columns {names}, got {tuple(x.shape)}")
    if "opening" not in names:
        raise ValueError(f"blendshapes and visemes need an 'opening' lip feature, got {names}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError("trajectory: contains NaN or inf")
    cal = dict(calibration or {})

    def col(n):
        return x[..., names.index(n)]

    lo, _, hi = _range(cal, "opening")
    o = ((col("opening") - lo) / (hi - lo)).clamp(0.0, 1.0)
    zero = torch.zeros_like(o)
    r, s = zero, zero
    if "protrusion" in names:
        _, mid, hi = _range(cal, "protrusion")
        r = torch.maximum(r, ((col("protrusion") - mid) / max(hi - mid, 1e-9)).clamp(0.0, 1.0))
    if "width" in names:
        lo, mid, hi = _range(cal, "width")
        w = col("width")
        r = torch.maximum(r, ((mid - w) / max(mid - lo, 1e-9)).clamp(0.0, 1.0))
        s = ((w - mid) / max(hi - mid, 1e-9)).clamp(0.0, 1.0)
    c = 1.0 - smoothstep(o / CLOSURE_FRACTION)
    return {"opening": o, "rounding": r, "spread": s, "closure": c}


def arkit_weights(trajectory: Tensor, names: Sequence[str], calibration: Optional[Mapping] = None) -> Tensor:
    """ARKit blendshape weights ``(..., T, 52)`` in ``[0, 1]`` (columns :data:`ARKIT_NAMES`) of a lip
    trajectory ``(..., T, D)`` in mm named ``names`` (see the module docstring for the mapping).
    Frame-local and differentiable (autograd flows to ``trajectory``); the dtype of a floating-point input."""
    f = lip_fractions(trajectory, names, calibration)
    o, r, s, c = f["opening"], f["rounding"], f["spread"], f["closure"]
    g = GAINS
    out = o.new_zeros(*o.shape, len(ARKIT_NAMES))
    cols = {
        "jawOpen": g["jaw"] * o + g["jaw_at_closure"] * c,
        "mouthClose": g["jaw_at_closure"] * c,
        "mouthPressLeft": g["press"] * c,
        "mouthPressRight": g["press"] * c,
        "mouthPucker": r * (1.0 - o),
        "mouthFunnel": r * o,
        "mouthStretchLeft": g["stretch"] * s,
        "mouthStretchRight": g["stretch"] * s,
    }
    index = torch.tensor([ARKIT_NAMES.index(n) for n in cols], device=o.device)
    return out.index_copy(-1, index, torch.stack(list(cols.values()), -1))
