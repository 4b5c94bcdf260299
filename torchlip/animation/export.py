"""Trajectory files in and out, and the per-format exports behind ``torchlip animate``.

Trajectory files (input of ``--trajectory`` and output of ``.npz``/``.csv``):

* ``.csv``: a header row, then one row per frame. An optional ``time`` column (seconds) sets the frame rate;
  feature columns are named ``opening``, ``width``, ``protrusion`` (mm), or chosen with ``columns``.
  torchlip's CSV export adds the control-point tracks ``upper_lip_x … right_corner_z`` (mesh units).
* ``.npz`` (no pickles): ``trajectory (T, D)`` mm, ``names (D,)``, ``fps``; torchlip's export adds
  ``times (T,)``, ``control_points (T, 4, 3)`` (mesh units), ``bones``, ``units_per_mm``.

``torchlip animate --out X.csv|X.npz`` writes the features of its input and no others, resampled to ``--fps``:
a model's lip features under the model's names, mapped onto the mesh as they are animated
(:func:`~torchlip.animation.rig.speaker_to_mesh`: the speaker's closed mouth is the mesh's closed mouth, so the
file animated again with ``--trajectory`` gives the same animation), or a trajectory file's feature columns.
The control-point tracks are those of the animated mesh (a rig feature the input lacks is held at the mesh's
rest value there, and not written as a feature column).
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchlip.io import atomic_dir, atomic_path, atomic_write_text
from torchlip.animation.rig import CONTROL_POINTS, FEATURES

__all__ = ["Trajectory", "read_trajectory", "write_trajectory", "write_obj_sequence", "align_features"]


@dataclass
class Trajectory:
    """Lip features ``values (T, D)`` in mm at ``fps`` frames per second, columns ``names``."""

    values: np.ndarray
    names: tuple[str, ...]
    fps: float

    @property
    def duration(self) -> float:
        return (len(self.values) - 1) / self.fps if len(self.values) else 0.0


def read_trajectory(path: str | os.PathLike, fps: float | None = None, columns: list[str] | None = None) -> Trajectory:
    """Read a ``.csv`` or ``.npz`` trajectory (see the module docstring); errors name the file.

    ``fps`` is used when the file gives no times (default 100, the feature rate of torchlip's front end);
    ``columns`` picks feature columns by name (in order) and names them after :data:`FEATURES`.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: trajectory file not found")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                values = np.asarray(z["trajectory"], dtype=np.float64)
                names = tuple(str(n) for n in z["names"]) if "names" in z else FEATURES[: values.shape[-1]]
                file_fps = float(z["fps"]) if "fps" in z else None
        except (KeyError, ValueError, OSError) as e:
            raise ValueError(f"{path}: not a torchlip trajectory .npz (needs 'trajectory' (T, D); {e})") from None
        header = list(names)
        table = values
    elif suffix == ".csv":
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
        if len(rows) < 2:
            raise ValueError(f"{path}: a trajectory CSV needs a header row and at least one frame")
        header = [h.strip() for h in rows[0]]
        try:
            table = np.array([[float(x) for x in r] for r in rows[1:]], dtype=np.float64)
        except ValueError as e:
            raise ValueError(f"{path}: non-numeric value in the frames ({e})") from None
        if table.shape[1] != len(header):
            raise ValueError(f"{path}: rows have {table.shape[1]} values but the header names {len(header)}")
        file_fps = None
        if "time" in header:
            t = table[:, header.index("time")]
            if len(t) > 1:
                dt = np.diff(t)
                if (dt <= 0).any():
                    raise ValueError(f"{path}: the time column must increase")
                file_fps = float(1.0 / np.median(dt))
    else:
        raise ValueError(f"{path}: trajectory files are .csv or .npz")
    if columns:
        missing = [c for c in columns if c not in header]
        if missing:
            raise ValueError(f"{path}: no column(s) {missing}; the file has {header}")
        if len(columns) > len(FEATURES):
            raise ValueError(f"at most {len(FEATURES)} columns: {FEATURES}")
        values = table[:, [header.index(c) for c in columns]]
        names = FEATURES[: len(columns)] if not set(columns) <= set(FEATURES) else tuple(columns)
    else:
        names = tuple(h for h in header if h in FEATURES)
        if not names:
            raise ValueError(
                f"{path}: no feature column; name them {list(FEATURES)} or choose some with --columns (file has {header})"
            )
        values = table[:, [header.index(n) for n in names]]
    if not np.isfinite(values).all():
        raise ValueError(f"{path}: NaN or infinite feature values")
    if len(values) == 0:
        raise ValueError(f"{path}: no frames")
    return Trajectory(values, tuple(names), float(file_fps or fps or 100.0))


def align_features(traj: Trajectory, rig_names: tuple[str, ...], neutral: dict[str, float]) -> np.ndarray:
    """``(T, len(rig_names))``: the trajectory's columns in the rig's order; absent ones held at neutral."""
    out = np.empty((len(traj.values), len(rig_names)))
    for k, n in enumerate(rig_names):
        out[:, k] = traj.values[:, traj.names.index(n)] if n in traj.names else neutral[n]
    return out


def write_trajectory(
    path: str | os.PathLike, values: np.ndarray, names, fps: float, tracks: np.ndarray | None = None, units_per_mm: float = 1.0
) -> None:
    """Write ``values (T, D)`` (mm) and optional control-point ``tracks (T, 4, 3)`` as ``.npz`` or ``.csv``."""
    path = Path(path)
    times = np.arange(len(values)) / fps
    if path.suffix.lower() == ".npz":
        arrays = dict(trajectory=np.asarray(values, np.float64), names=np.array(list(names)), fps=np.float64(fps), times=times)
        if tracks is not None:
            arrays.update(control_points=np.asarray(tracks, np.float64), bones=np.array(CONTROL_POINTS), units_per_mm=np.float64(units_per_mm))
        with atomic_path(path) as tmp:
            np.savez(tmp, **arrays)
    elif path.suffix.lower() == ".csv":
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        header = ["time", *names]
        if tracks is not None:
            header += [f"{b}_{c}" for b in CONTROL_POINTS for c in "xyz"]
        w.writerow(header)
        for t in range(len(values)):
            row = [f"{times[t]:.6f}", *(f"{x:.9g}" for x in values[t])]
            if tracks is not None:
                row += [f"{x:.7g}" for x in np.asarray(tracks[t]).reshape(-1)]
            w.writerow(row)
        atomic_write_text(path, buf.getvalue())
    else:
        raise ValueError(f"{path}: trajectory output is .npz or .csv")


def write_obj_sequence(folder: str | os.PathLike, mesh, frames: np.ndarray, fps: float) -> None:
    """One OBJ per frame (``frame_000000.obj`` …, same vertex order and faces as ``mesh``) in ``folder``.

    The folder appears complete or not at all; ``fps.txt`` records the frame rate.
    """
    from torchlip.animation.mesh import save_mesh

    with atomic_dir(folder) as tmp:
        for t, v in enumerate(np.asarray(frames)):
            save_mesh(mesh, tmp / f"frame_{t:06d}.obj", vertices=v)
        (tmp / "fps.txt").write_text(f"{fps:g}\n")
