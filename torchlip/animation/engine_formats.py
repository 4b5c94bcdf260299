"""Per-frame weights for engines, written in the layouts the engines' importers read.

``torchlip animate --format NAME`` (``--fps``: 30 by default, 60 for ``azure-json``), from
:func:`torchlip.animation.visemes.synthesis_weights` (ARKit blendshapes and visemes of a trajectory):

``arkit-json``
    Audio2Face's blendshape JSON export: ``{"exportFps", "trackPath", "numPoses": 52, "numFrames",
    "facsNames": [52 ARKit names], "weightMat": [[52 weights] per frame]}`` (what its Blender, Maya and Unreal
    importers read: ``weightMat[frame][pose]`` of shape key ``facsNames[pose]``).
``arkit-csv``
    ``frame,time,`` then the 52 ARKit names (Apple's spelling and order); one row per frame, time in seconds.
``livelink-csv``
    Unreal Live Link Face's CSV take: ``Timecode,BlendShapeCount,`` the 52 names in PascalCase in the app's
    column order (as its takes list them: ``JawForward,JawRight,JawLeft,...,MouthPucker,MouthRight,MouthLeft``),
    then ``HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll``
    (0: the head and eyes do not move); ``BlendShapeCount`` 61; ``Timecode`` ``HH:MM:SS:FF.mmm`` from
    00:00:00:00.000, ``FF`` the frame within the second at the take's rate, ``.mmm`` the subframe in thousandths.
``azure-json``
    Azure TTS viseme events as its Speech SDK delivers them with ``<mstts:viseme type="FacialExpression"/>``: a
    list of ``{"AudioOffset": ticks (100 ns), "VisemeId": 0-21, "Animation": "<JSON text>"}``, one per run of a
    viseme id, the ``Animation`` text ``{"FrameIndex": frames before it, "BlendShapes": [[55 weights] per
    60 fps frame]}`` (the 52 ARKit shapes then headRoll, leftEyeRoll, rightEyeRoll; rolls 0). Always 60 fps.
``visemes-json``, ``visemes-csv``
    the 15 OVR viseme weights per frame: ``{"metadata": {"soundFile", "duration", "fps"}, "visemes": [...],
    "morphTargets": [Ready Player Me's viseme_sil ...], "weights": [[15] per frame]}``; CSV ``frame,time,sil,...,ou``.
``vrm-json``
    VRM lip-sync expression weights (``aa ih ou ee oh``, or VRM 0.x's ``A I U E O`` with ``vrm="0.x"``):
    ``{"metadata": {..., "vrm"}, "expressions": [...], "weights": [[5] per frame]}``, the values for three-vrm's
    ``expressionManager.setValue(name, w)`` or UniVRM's expression weights.

Every file is written atomically (:mod:`torchlip.io`); weights are rounded to 4 decimals (6 in Live Link
Face takes, as its own takes hold more).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from typing import Mapping, Optional, Sequence

import torch
from torch import Tensor

from torchlip.animation.blendshapes import ARKIT_NAMES
from torchlip.animation.visemes import (AZURE_NAMES, RPM_MORPHS, VISEMES, VRM0_NAMES, VRM_NAMES, azure_viseme_ids,
                                        viseme_weights, vrm_weights)
from torchlip.io import atomic_write_text

__all__ = ["ENGINE_FORMATS", "LIVELINK_NAMES", "LIVELINK_EXTRA", "livelink_timecode", "format_arkit_json",
           "format_arkit_csv", "format_livelink_csv", "format_azure_json", "format_visemes_json",
           "format_visemes_csv", "format_vrm_json", "engine_text", "write_engine"]

ENGINE_FORMATS = {"arkit-json": ".json", "arkit-csv": ".csv", "livelink-csv": ".csv", "azure-json": ".json",
                  "visemes-json": ".json", "visemes-csv": ".csv", "vrm-json": ".json"}
AZURE_FPS = 60.0


def _pascal(name: str) -> str:
    return name[0].upper() + name[1:]


def _livelink_names() -> tuple:
    names = [_pascal(n) for n in ARKIT_NAMES]
    for a, b in (("JawLeft", "JawRight"), ("MouthLeft", "MouthRight")):  # the app lists the right one first
        i, j = names.index(a), names.index(b)
        names[i], names[j] = names[j], names[i]
    return tuple(names)


LIVELINK_NAMES: tuple = _livelink_names()
LIVELINK_EXTRA = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw",
                  "RightEyePitch", "RightEyeRoll")


def _fps(fps: float):
    return int(fps) if float(fps).is_integer() else float(fps)


def _rows(values: Tensor, digits: int = 4) -> list:
    return [[round(float(v), digits) for v in row] for row in values.detach().double().cpu()]


def format_arkit_json(weights: Tensor, fps: float, track: str = "") -> str:
    """Audio2Face's blendshape JSON of ``weights (T, 52)`` (columns :data:`ARKIT_NAMES`)."""
    T = int(weights.shape[0])
    return json.dumps({"exportFps": _fps(fps), "trackPath": track, "numPoses": len(ARKIT_NAMES), "numFrames": T,
                       "facsNames": list(ARKIT_NAMES), "weightMat": _rows(weights)}) + "\n"


def _csv(header: Sequence[str], rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def _timed_csv(weights: Tensor, fps: float, names: Sequence[str]) -> str:
    return _csv(["frame", "time", *names],
                ([t, f"{t / fps:.6f}", *(f"{v:.4f}" for v in row)] for t, row in enumerate(_rows(weights))))


def format_arkit_csv(weights: Tensor, fps: float) -> str:
    return _timed_csv(weights, fps, ARKIT_NAMES)


def livelink_timecode(frame: int, fps: float) -> str:
    """``HH:MM:SS:FF.mmm`` of frame ``frame`` of a take at ``fps`` (timecode rate ``round(fps)``)."""
    rate = max(1, round(fps))
    pos = frame / fps * rate  # timecode frames since 00:00:00:00
    whole = math.floor(pos + 1e-9)
    sub = min(999, round((pos - whole) * 1000))
    s, ff = divmod(whole, rate)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.{sub:03d}"


def format_livelink_csv(weights: Tensor, fps: float) -> str:
    """A Live Link Face CSV take of ``weights (T, 52)`` (columns :data:`ARKIT_NAMES`)."""
    order = [ARKIT_NAMES.index(n[0].lower() + n[1:]) for n in LIVELINK_NAMES]
    count = len(LIVELINK_NAMES) + len(LIVELINK_EXTRA)
    rows = ([livelink_timecode(t, fps), count, *(f"{row[i]:.6f}" for i in order), *(["0.000000"] * len(LIVELINK_EXTRA))]
            for t, row in enumerate(_rows(weights, 6)))
    return _csv(["Timecode", "BlendShapeCount", *LIVELINK_NAMES, *LIVELINK_EXTRA], rows)


def format_azure_json(weights: Tensor, ids: Tensor, fps: float = AZURE_FPS) -> str:
    """Azure viseme events of ``weights (T, 55)`` (columns :data:`~torchlip.animation.visemes.AZURE_NAMES`) and
    viseme ``ids (T,)`` at ``fps`` (60): one event per run of an id, holding that run's frames."""
    ids = [int(i) for i in ids.tolist()]
    rows = _rows(weights)
    events, start = [], 0
    for t in range(1, len(ids) + 1):
        if t == len(ids) or ids[t] != ids[start]:
            anim = json.dumps({"FrameIndex": start, "BlendShapes": rows[start:t]}, separators=(",", ":"))
            events.append({"AudioOffset": round(start / fps * 1e7), "VisemeId": ids[start], "Animation": anim})
            start = t
    return json.dumps(events, indent=1) + "\n"


def _meta(fps: float, duration: float, sound_file: str, **extra) -> dict:
    return {"soundFile": sound_file, "duration": round(duration, 3), "fps": _fps(fps), **extra}


def format_visemes_json(weights: Tensor, fps: float, duration: float, sound_file: str = "") -> str:
    return json.dumps({"metadata": _meta(fps, duration, sound_file), "visemes": list(VISEMES),
                       "morphTargets": list(RPM_MORPHS), "weights": _rows(weights)}) + "\n"


def format_visemes_csv(weights: Tensor, fps: float) -> str:
    return _timed_csv(weights, fps, VISEMES)


def format_vrm_json(weights: Tensor, fps: float, duration: float, sound_file: str = "", vrm: str = "1.0") -> str:
    names = VRM_NAMES if vrm == "1.0" else VRM0_NAMES
    return json.dumps({"metadata": _meta(fps, duration, sound_file, vrm=vrm), "expressions": list(names),
                       "weights": _rows(weights)}) + "\n"


def engine_text(fmt: str, trajectory: Tensor, names: Sequence[str], frame_rate: float, fps: float,
                calibration: Optional[Mapping] = None, phones: Optional[Sequence] = None, sound_file: str = "",
                duration: Optional[float] = None, vrm: str = "1.0", table: Optional[Mapping] = None) -> tuple[str, int]:
    """``(text, frames)`` of format ``fmt`` (:data:`ENGINE_FORMATS`) for a lip ``trajectory (T, D)`` in mm at
    ``frame_rate``, resampled to ``fps`` (``azure-json``: 60); ``phones``: ARPAbet Segments or ``None`` (or a
    model's units with their ``table``, :func:`torchlip.animation.visemes.inventory_visemes`)."""
    from torchlip.animation.blendshapes import arkit_weights
    from torchlip.animation.rig import resample

    if fmt not in ENGINE_FORMATS:
        raise ValueError(f"unknown engine format {fmt!r}; expected one of {', '.join(ENGINE_FORMATS)}")
    if fmt == "azure-json":
        fps = AZURE_FPS
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    x = torch.as_tensor(trajectory, dtype=torch.float64)
    x = resample(x, float(frame_rate), float(fps)) if float(fps) != float(frame_rate) else x
    T = int(x.shape[0])
    duration = (T - 1) / fps if duration is None else float(duration)
    if fmt.startswith(("arkit", "livelink", "azure")):
        w = arkit_weights(x, names, calibration)
        if fmt == "arkit-json":
            return format_arkit_json(w, fps, track=sound_file), T
        if fmt == "arkit-csv":
            return format_arkit_csv(w, fps), T
        if fmt == "livelink-csv":
            return format_livelink_csv(w, fps), T
        ids = azure_viseme_ids(x, names, fps, calibration, phones, table=table)
        w55 = torch.cat([w, w.new_zeros(T, len(AZURE_NAMES) - len(ARKIT_NAMES))], 1)
        return format_azure_json(w55, ids, fps), T
    v = viseme_weights(x, names, fps, calibration, phones, table=table)
    if fmt == "visemes-json":
        return format_visemes_json(v, fps, duration, sound_file), T
    if fmt == "visemes-csv":
        return format_visemes_csv(v, fps), T
    return format_vrm_json(vrm_weights(v, vrm), fps, duration, sound_file, vrm), T


def write_engine(path: str | os.PathLike, fmt: str, *args, **kwargs) -> int:
    """:func:`engine_text` written atomically to ``path``; returns the number of frames."""
    text, frames = engine_text(fmt, *args, **kwargs)
    atomic_write_text(path, text)
    return frames
