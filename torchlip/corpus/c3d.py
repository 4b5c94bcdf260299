"""C3D motion-capture files through the ``ezc3d`` package (optional dependency, imported on use).

:func:`read_c3d` returns the labelled 3-D points as ``{label: (T, 3) float64}`` with NaN where a point is
missing (NaN coordinates or a negative residual, the C3D convention) and the point rate from the header.
:func:`write_c3d` writes the same structure (atomically), so generated or converted data can be stored in
the format motion-capture tools exchange.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from torchlip.corpus.base import CorpusError
from torchlip.io import atomic_path

__all__ = ["read_c3d", "write_c3d"]


def _ezc3d():
    try:
        import ezc3d
    except ImportError:
        raise ImportError("reading/writing C3D files needs the 'ezc3d' package: pip install ezc3d") from None
    return ezc3d


def read_c3d(path) -> tuple[dict, float]:
    """``({label: (T, 3) float64 tensor}, rate)``; missing samples are NaN."""
    ezc3d = _ezc3d()
    path = Path(path)
    try:
        c = ezc3d.c3d(str(path))
    except Exception as e:
        raise CorpusError(f"{path}: unreadable C3D file ({e})") from None
    labels = [str(s).strip() for s in c["parameters"]["POINT"]["LABELS"]["value"]]
    rate = float(np.round(float(c["parameters"]["POINT"]["RATE"]["value"][0]), 4))
    pts = np.asarray(c["data"]["points"], dtype=np.float64)[:3]  # (3, P, T)
    if pts.shape[1] != len(labels):
        raise CorpusError(f"{path}: {pts.shape[1]} points but {len(labels)} labels")
    if rate <= 0:
        raise CorpusError(f"{path}: invalid point rate {rate}")
    res = c["data"].get("meta_points", {}).get("residuals")
    bad = ~np.isfinite(pts).all(0)
    if res is not None and np.size(res):
        bad |= np.asarray(res)[0] < 0
    pts = np.where(bad[None], np.nan, pts)
    out = {}
    for i, lab in enumerate(labels):
        if lab in out:
            raise CorpusError(f"{path}: duplicate point label {lab!r}")
        out[lab] = torch.from_numpy(np.ascontiguousarray(pts[:, i].T))
    return out, rate


def write_c3d(path, markers: dict, rate: float) -> None:
    """Write ``{label: (T, 3)}`` points at ``rate`` Hz; NaN rows become missing points."""
    ezc3d = _ezc3d()
    path = Path(path)
    labels = list(markers)
    arr = np.stack([np.asarray(markers[k], dtype=np.float64) for k in labels], 1)  # (T, P, 3)
    T, P, C = arr.shape
    if C != 3:
        raise CorpusError(f"{path}: C3D points need 3 coordinates, got {C}")
    pts = np.ones((4, P, T))
    pts[:3] = arr.transpose(2, 1, 0)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["data"]["points"] = pts
    with atomic_path(path, suffix=".c3d") as tmp:
        c.write(str(tmp))
