r"""Viseme weights per frame: the 15 of OVR LipSync / OpenXR / Ready Player Me, VRM's five, Azure's 22 ids.

    from torchlip.animation.visemes import VISEMES, viseme_weights, azure_viseme_ids, vrm_weights

    w = viseme_weights(trajectory, names, 100.0, calibration, phones)   # (T, 15), each row sums to 1
    VISEMES[int(w[t].argmax())]                                        # "PP" at a bilabial closure

**Sets.** :data:`VISEMES` (``sil PP FF TH DD kk CH SS nn RR aa E ih oh ou``) is the order of Oculus/Meta
LipSync's visemes (its *Viseme Reference*), of OpenXR's ``XR_META_face_tracking_visemes`` and of Ready Player
Me's morph targets :data:`RPM_MORPHS` (``viseme_sil`` … ``viseme_U``). VRM 1.0's lip-sync expressions are
:data:`VRM_NAMES` (``aa ih ou ee oh``), VRM 0.x's :data:`VRM0_NAMES` (UniVRM's ``A I U E O``; ``presetName``
``a i u e o`` in the file). Azure's viseme ids 0–21 (:func:`azure_viseme_ids`) follow its en-US phone table.

**Phones → visemes.** :data:`ARPABET_VISEMES` maps each ARPAbet phone to OVR visemes by the articulatory rule
of :func:`torchlip.units.maps.ovr_viseme`, which follows the OVR reference (PP p b m; FF f v; TH th dh; DD t d;
kk k g ng hh; CH ch jh sh zh; SS s z; nn n l; RR r; aa aa ae ah; E eh er; ih ih iy y; oh ao; ou uh uw w); a
diphthong's first half takes its onset, the second its offglide (ay: aa ih, aw: aa ou, ey: E ih, ow: oh ou,
oy: oh ih). :data:`ARPABET_AZURE` is Azure's en-US table
(``speech-ssml-phonetic-sets``: iy 6, ey 4 6, ow 8 4, ch 19 16, p b m 21, ...), halves likewise. A model's
recognised units of a phone-based inventory take the visemes most of their phones take
(:func:`inventory_visemes`, passed as ``table``).

**Blending with the trajectory** (frame ``t``; ``o, r, s, c`` of :func:`torchlip.animation.blendshapes.lip_fractions`).
The trajectory's own vowel shape ``V`` splits the mouth's opening among the five vowel visemes:

.. math::

    V_{oh} = r\,o, \quad V_{ou} = r\,(1 - o), \quad V_{aa} = (1 - r)(1 - s)\,o, \quad V_{E} = (1 - r)\,s\,o,
    \quad V_{ih} = (1 - r)(1 - o)

With ``X`` the one-hot viseme of the phone covering frame ``t`` (``α = 0.75``):

* no phones: ``w = c·PP + (1 − c)·V``;
* a bilabial phone (``X = PP``): ``w = c'·PP + (1 − c')·V`` with the tolerant closure
  ``c' = 1 − S(o / 0.4)``: an open mouth (``o ≥ 0.3``, ``c' ≤ 0.16``) in a PP phone is not PP;
* any other phone: ``w = c·Z + (1 − c)(α X + (1 − α) V)``, where the closed lips ``Z`` are PP, except in a
  labiodental (``Z = FF``) and in silence (``Z = sil``): a closure in the lips is PP on the face.

Each row sums to 1 (OVR's visemes are a distribution over the 15 too), and depends only on frame ``t``'s
trajectory and the phone covering it, so a streaming synthesizer may call this per block.
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from torchlip.animation.blendshapes import ARKIT_NAMES, arkit_weights, lip_fractions, smoothstep

__all__ = ["VISEMES", "RPM_MORPHS", "VRM_NAMES", "VRM0_NAMES", "AZURE_VISEMES", "ARPABET_VISEMES", "ARPABET_AZURE",
           "VRM_MIX", "AZURE_NAMES", "FrameWeights", "viseme_weights", "vrm_weights", "azure_viseme_ids",
           "phone_at_frames", "inventory_visemes", "synthesis_phones", "synthesis_weights"]

VISEMES: tuple[str, ...] = ("sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "ih", "oh", "ou")
RPM_MORPHS: tuple[str, ...] = tuple(f"viseme_{v}" for v in ("sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn",
                                                             "RR", "aa", "E", "I", "O", "U"))
VRM_NAMES: tuple[str, ...] = ("aa", "ih", "ou", "ee", "oh")
VRM0_NAMES: tuple[str, ...] = ("A", "I", "U", "E", "O")
AZURE_VISEMES = 22

def _arpabet_visemes() -> dict:
    """ARPAbet phone → its OVR visemes: :func:`torchlip.units.maps.ovr_viseme` (the onset of a diphthong), then
    the offglide's viseme for a diphthong's second half (front: ih, back: ou)."""
    from torchlip.units import get_phone_set, ovr_viseme

    glide = {"front": "ih", "back": "ou"}
    return {p.name: (ovr_viseme(p),) + ((glide[p.offglide],) if p.offglide in glide else ())
            for p in get_phone_set("arpabet")}


ARPABET_VISEMES: dict = _arpabet_visemes()
ARPABET_AZURE: dict = {  # Azure en-US: sapi phone -> viseme id(s)
    "sil": (0,), "IY": (6,), "IH": (6,), "EY": (4, 6), "EH": (4,), "AE": (1,), "AA": (2,), "AO": (3,), "UH": (4,),
    "OW": (8, 4), "UW": (7,), "AH": (1,), "AY": (11,), "AW": (9,), "OY": (10,), "ER": (5,), "W": (7,), "Y": (6,),
    "P": (21,), "B": (21,), "T": (19,), "D": (19,), "K": (20,), "G": (20,), "M": (21,), "N": (19,), "NG": (20,),
    "F": (18,), "V": (18,), "TH": (19,), "DH": (17,), "S": (15,), "Z": (15,), "SH": (16,), "ZH": (16,), "HH": (12,),
    "CH": (19, 16), "JH": (19, 16), "L": (14,), "R": (13,),
}
_OVR_TO_AZURE = {"sil": 0, "PP": 21, "FF": 18, "TH": 17, "DD": 19, "kk": 20, "CH": 16, "SS": 15, "nn": 19, "RR": 13,
                 "aa": 2, "E": 4, "ih": 6, "oh": 8, "ou": 7}
# VRM weights = VRM_MIX @ OVR weights: vowels one to one, consonants as the vowel shape of their open lips
VRM_MIX: dict = {
    "aa": {"aa": 1.0, "DD": 0.3, "kk": 0.4, "nn": 0.3, "TH": 0.2},
    "ih": {"ih": 1.0, "SS": 0.5, "DD": 0.3, "nn": 0.3, "TH": 0.3, "FF": 0.2, "kk": 0.2},
    "ou": {"ou": 1.0, "RR": 0.5, "CH": 0.4},
    "ee": {"E": 1.0, "CH": 0.2, "SS": 0.2},
    "oh": {"oh": 1.0, "RR": 0.2},
}
ALPHA = 0.75  # the phone's share of an open frame
PP_TOLERANCE = 0.4  # in a bilabial phone the lips count as closing up to this opening fraction
_V = {v: i for i, v in enumerate(VISEMES)}


def phone_at_frames(phones: Sequence, n_frames: int, frame_rate: float, table: Optional[Mapping] = None) -> list:
    """For each frame ``t`` (at ``t / frame_rate`` s), the canonical ARPAbet name of the phone covering it and the
    half of the phone it lies in (``(name, 0|1)``; ``("sil", 0)`` where no phone covers it). ``phones``:
    :class:`~torchlip.corpus.labels.Segment` s with ARPAbet labels (stress digits and aliases allowed), or with
    the labels of ``table`` (``{label: visemes}``, e.g. :func:`inventory_visemes`), which are kept as they are."""
    from torchlip.units import UnknownPhoneError, get_phone_set

    ps = get_phone_set("arpabet")
    spans = []
    for seg in phones:
        try:
            if table is not None:
                if seg.label not in table:
                    raise UnknownPhoneError(seg.label)
                name = seg.label
            else:
                name = ps.normalize(seg.label)
        except UnknownPhoneError:
            what = "a label of the viseme table" if table is not None else "an ARPAbet phone"
            raise ValueError(f"phones: {seg.label!r} at {seg.start:.2f} s is not {what}") from None
        spans.append((float(seg.start), float(seg.end), name))
    spans.sort()
    out = [(_silence_label(table), 0)] * n_frames
    for start, end, name in spans:
        a = max(0, math.ceil(start * frame_rate - 1e-9))  # the first frame at or after start
        b = min(n_frames, math.ceil(end * frame_rate - 1e-9))  # the first frame at or after end
        mid = 0.5 * (start + end)
        for t in range(a, b):
            out[t] = (name, int(t / frame_rate >= mid))
    return out


def _silence_label(table: Optional[Mapping]) -> str:
    if table is None:
        return "sil"
    return next((k for k, v in table.items() if tuple(v) == ("sil",)), "sil")


def inventory_visemes(inventory: str, phone_set="arpabet", silence: str = "sil") -> dict:
    """``{unit: OVR visemes}`` of a phone-based unit inventory (``2vis`` … ``eVis``, ``phone``;
    :mod:`torchlip.units.visemes`): each unit takes the visemes most of its phones of ``phone_set`` take
    (:func:`torchlip.units.maps.ovr_viseme`, a diphthong's offglide as its second half; ties: the earlier in
    :data:`VISEMES`, the more closed); the silence unit is ``sil``. The table for :func:`viseme_weights` of
    a model's recognised units."""
    from collections import Counter

    from torchlip.units import get_phone_set, ovr_viseme
    from torchlip.units.visemes import get_inventory

    inv = get_inventory(inventory, phone_set)
    glide = {"front": "ih", "back": "ou"}
    votes: dict = {}
    for p in get_phone_set(phone_set):
        if p.is_silence:
            continue
        v = (ovr_viseme(p),) + ((glide[p.offglide],) if p.offglide in glide else ())
        votes.setdefault(inv.unit(p), Counter())[v] += 1
    out = {u: min(c, key=lambda v: (-c[v], [_V[x] for x in v])) for u, c in votes.items()}
    if silence:
        out[silence] = ("sil",)
    return out


def _onehot(names: Sequence[str], like: Tensor) -> Tensor:
    idx = torch.tensor([_V[n] for n in names], device=like.device)
    return torch.nn.functional.one_hot(idx, len(VISEMES)).to(like.dtype)


def viseme_weights(trajectory: Tensor, names: Sequence[str], frame_rate: float,
                   calibration: Optional[Mapping] = None, phones: Optional[Sequence] = None, *,
                   table: Optional[Mapping] = None) -> Tensor:
    """OVR viseme weights ``(T, 15)`` (columns :data:`VISEMES`, rows sum to 1) of a lip trajectory ``(T, D)`` in mm
    at ``frame_rate``, blended with the ARPAbet ``phones`` (Segments in seconds) where given (module docstring);
    ``table``: ``{label: visemes}`` of ``phones`` that are not ARPAbet (a model's units: :func:`inventory_visemes`).
    Frame-local; differentiable in the trajectory."""
    x = torch.as_tensor(trajectory)
    if x.dim() != 2:
        raise ValueError(f"trajectory: expected shape (T, D), got {tuple(x.shape)}")
    if not frame_rate > 0:
        raise ValueError(f"frame_rate must be > 0, got {frame_rate}")
    f = lip_fractions(x, names, calibration)
    o, r, s, c = f["opening"], f["rounding"], f["spread"], f["closure"]
    V = torch.zeros(*o.shape, len(VISEMES), dtype=o.dtype, device=o.device)
    V = V.index_copy(-1, torch.tensor([_V[v] for v in ("oh", "ou", "aa", "E", "ih")], device=o.device),
                     torch.stack([r * o, r * (1 - o), (1 - r) * (1 - s) * o, (1 - r) * s * o, (1 - r) * (1 - o)], -1))
    pp = _onehot(["PP"], o)[0]
    if phones is None:
        return c[:, None] * pp + (1 - c)[:, None] * V
    at = phone_at_frames(phones, o.shape[0], frame_rate, table)
    seq = ARPABET_VISEMES if table is None else {"sil": ("sil",), **{k: tuple(v) for k, v in table.items()}}
    X = _onehot([seq[n][min(h, len(seq[n]) - 1)] for n, h in at], o)
    Z = _onehot(["sil" if seq[n][0] == "sil" else "FF" if seq[n][0] == "FF" else "PP" for n, _ in at], o)
    bilabial = torch.tensor([seq[n][0] == "PP" for n, _ in at], device=o.device)
    c_pp = 1.0 - smoothstep(o / PP_TOLERANCE)
    other = c[:, None] * Z + (1 - c)[:, None] * (ALPHA * X + (1 - ALPHA) * V)
    labial = c_pp[:, None] * pp + (1 - c_pp)[:, None] * V
    return torch.where(bilabial[:, None], labial, other)


def vrm_weights(visemes: Tensor, version: str = "1.0") -> Tensor:
    """VRM lip-sync expression weights ``(..., T, 5)`` in ``[0, 1]`` from OVR viseme weights ``(..., T, 15)``:
    ``VRM_MIX`` (vowels one to one; a consonant lends its open lips' vowel shape; PP, sil: a closed mouth, 0).
    Columns :data:`VRM_NAMES` (``version="1.0"``) or :data:`VRM0_NAMES` (``"0.x"``): the same shapes."""
    if version not in ("1.0", "0.x"):
        raise ValueError(f"VRM version must be '1.0' or '0.x', got {version!r}")
    w = torch.as_tensor(visemes)
    if w.shape[-1] != len(VISEMES):
        raise ValueError(f"visemes: expected {len(VISEMES)} columns ({' '.join(VISEMES)}), got {w.shape[-1]}")
    M = torch.zeros(len(VRM_NAMES), len(VISEMES), dtype=w.dtype, device=w.device)
    for i, n in enumerate(VRM_NAMES):
        for v, k in VRM_MIX[n].items():
            M[i, _V[v]] = k
    return (w @ M.T).clamp(0.0, 1.0)


def azure_viseme_ids(trajectory: Tensor, names: Sequence[str], frame_rate: float,
                     calibration: Optional[Mapping] = None, phones: Optional[Sequence] = None, *,
                     table: Optional[Mapping] = None) -> Tensor:
    """Azure viseme ids ``(T,)`` (0–21) per frame: the phone's id from Azure's en-US table (a diphthong's or an
    affricate's halves take its two ids), where the trajectory agrees; a frame whose top OVR viseme
    (:func:`viseme_weights`) is PP is 21, and a bilabial phone whose lips are open takes the id of its top viseme.
    Without ARPAbet phones (none, or units with a ``table``) every frame takes the id of its top viseme. Frame-local."""
    w = viseme_weights(trajectory, names, frame_rate, calibration, phones, table=table)
    top = [VISEMES[i] for i in w.argmax(-1).tolist()]
    ids = [_OVR_TO_AZURE[v] for v in top]
    if phones is not None and table is None:
        for t, (n, h) in enumerate(phone_at_frames(phones, len(top), frame_rate)):
            own = ARPABET_AZURE[n][min(h, len(ARPABET_AZURE[n]) - 1)]
            if top[t] == "PP" or own == 21:
                continue
            ids[t] = own
    return torch.tensor(ids, dtype=torch.long)


class FrameWeights(NamedTuple):
    """Weights per frame: ``values (T, K)`` in ``[0, 1]``, their column ``names``, frame ``t`` at ``t / fps`` s."""

    values: Tensor
    names: tuple
    fps: float


BLENDSHAPE_KINDS = ("arkit", "azure")
VISEME_KINDS = ("ovr", "rpm", "vrm", "vrm0")
AZURE_NAMES = ARKIT_NAMES + ("headRoll", "leftEyeRoll", "rightEyeRoll")


def synthesis_phones(result) -> tuple:
    """``(segments, table)`` for :func:`viseme_weights` of a Synthesis: its ARPAbet ``phones`` (``table`` None),
    else its ``units`` with the model's ``unit_visemes`` (a phone-based inventory), else ``(None, None)``."""
    if result.phones and getattr(result, "phone_set", None) == "arpabet":
        return result.phones, None
    table = getattr(result, "unit_visemes", None)
    if result.units and table and all(u.label in table for u in result.units):
        return result.units, table
    return None, None


def synthesis_weights(result, kind: str, fps: Optional[float] = None) -> FrameWeights:
    """The blendshape (``arkit``: 52, ``azure``: Azure's 55, rolls 0) or viseme (``ovr``: 15, ``rpm``: the same
    under Ready Player Me's morph names, ``vrm`` / ``vrm0``: VRM 1.0 / 0.x's five) weights of a
    :class:`~torchlip.synthesis.Synthesis` at ``fps`` (default: its frame rate; the trajectory is resampled
    linearly). Uses its ``lip_calibration`` and, for visemes, its ARPAbet phones where it has them, else its
    units where the model's units come from phones (:func:`synthesis_phones`)."""
    from torchlip.animation.rig import resample

    if kind not in BLENDSHAPE_KINDS + VISEME_KINDS:
        raise ValueError(f"unknown kind {kind!r}; expected one of {', '.join(BLENDSHAPE_KINDS + VISEME_KINDS)}")
    rate = float(result.frame_rate)
    fps = rate if fps is None else float(fps)
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    traj = result.trajectory.detach()
    if fps != rate:
        traj = resample(traj.double(), rate, fps)
    cal = getattr(result, "lip_calibration", None)
    if kind in BLENDSHAPE_KINDS:
        w = arkit_weights(traj, result.lip_names, cal)
        if kind == "azure":
            w = torch.cat([w, w.new_zeros(w.shape[0], 3)], 1)
        return FrameWeights(w, ARKIT_NAMES if kind == "arkit" else AZURE_NAMES, fps)
    phones, table = synthesis_phones(result)
    w = viseme_weights(traj, result.lip_names, fps, cal, phones, table=table)
    if kind in ("vrm", "vrm0"):
        return FrameWeights(vrm_weights(w), VRM_NAMES if kind == "vrm" else VRM0_NAMES, fps)
    return FrameWeights(w, VISEMES if kind == "ovr" else RPM_MORPHS, fps)
