"""Meshes: load/save with trimesh keeping vertex order, and the built-in procedural mouth.

Coordinates follow :mod:`torchlip.animation.rig`: +Y up, +Z out of the face, +X to the face's left; the
built-in face is in metres (``units_per_mm = 0.001``), the mouth centred at the origin.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchlip.io import atomic_path
from torchlip.animation.rig import RigSpec, load_rig

__all__ = ["Mesh", "load_mesh", "save_mesh", "default_face", "load_face"]

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")


@dataclass
class Mesh:
    """A triangle mesh: ``vertices (V, 3)`` float64, ``faces (F, 3)`` int64, optional ``colors (V, 4)`` uint8."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"mesh: vertices must be (V, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"mesh: faces must be (F, 3) triangles, got {self.faces.shape}")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError("mesh: a face refers to a vertex that does not exist")
        if self.colors is not None:
            self.colors = np.asarray(self.colors, dtype=np.uint8)
            if self.colors.shape != (len(self.vertices), 4):
                raise ValueError(f"mesh: colors must be (V, 4) RGBA, got {self.colors.shape}")

    def to_trimesh(self, vertices: np.ndarray | None = None):
        import trimesh

        return trimesh.Trimesh(
            vertices=self.vertices if vertices is None else np.asarray(vertices, dtype=np.float64),
            faces=self.faces,
            vertex_colors=self.colors,
            process=False,
            validate=False,
        )


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Load an OBJ, PLY, GLB or glTF mesh with trimesh, never merging or reordering vertices.

    A multi-part glTF scene is concatenated in node order. Errors name the file.
    """
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"{path}: unsupported mesh format {path.suffix!r} (use one of {', '.join(MESH_SUFFIXES)})")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: mesh file not found")
    kwargs = {"maintain_order": True} if path.suffix.lower() == ".obj" else {}
    try:
        loaded = trimesh.load(str(path), process=False, **kwargs)
    except Exception as e:
        raise ValueError(f"{path}: could not read mesh ({e})") from e
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise ValueError(f"{path}: no triangle mesh in the file")
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"{path}: no triangle mesh in the file")
    colors = None
    if loaded.visual.kind == "vertex":
        colors = np.asarray(loaded.visual.vertex_colors, dtype=np.uint8)
    return Mesh(np.asarray(loaded.vertices), np.asarray(loaded.faces), colors)


def save_mesh(mesh: Mesh, path: str | os.PathLike, vertices: np.ndarray | None = None) -> None:
    """Write ``mesh`` (optionally with other vertex positions) as OBJ, PLY or GLB, atomically, order kept."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".obj", ".ply", ".glb"):
        raise ValueError(f"{path}: cannot write mesh format {suffix!r} (use .obj, .ply or .glb)")
    tm = mesh.to_trimesh(vertices)
    with atomic_path(path) as tmp:
        if suffix == ".obj":
            # Plain "v"/"f" records: no normals or texture coordinates that a reader could split vertices on.
            tmp.write_text(tm.export(file_type="obj", include_normals=False, include_color=False, include_texture=False))
        else:
            tm.export(str(tmp), file_type=suffix[1:])


def load_face(mesh_path: str | os.PathLike, rig_path: str | os.PathLike) -> tuple[Mesh, RigSpec]:
    """A user's mesh and its rig JSON (control points in the mesh's own coordinates)."""
    mesh = load_mesh(mesh_path)
    rig = load_rig(rig_path)
    if rig.source_vertices is not None:
        bad = [i for i in rig.source_vertices if not 0 <= int(i) < len(mesh.vertices)]
        if bad or len(rig.source_vertices) != 4:
            raise ValueError(f"{rig_path}: source_vertices must be 4 vertex indices of {mesh_path} ({len(mesh.vertices)} vertices)")
    return mesh, rig


# ---------------------------------------------------------------------------------------------------------
# The built-in face: a patch from under the nose to the chin, lips around a slit that is 2 mm open at rest,
# and a dark mouth cavity behind it. Built in millimetres, returned in metres.

_SKIN = np.array([224, 172, 150, 255], dtype=np.float64)
_LIP = np.array([184, 72, 82, 255], dtype=np.float64)
_CAVITY = np.array([52, 14, 20, 255], dtype=np.uint8)

_HALF_WIDTH = 25.0  # mouth corner at x = ±25 mm
_REST_GAP = 2.0  # opening between the lips at the midline, mm


def _gap(x):
    return _REST_GAP * np.clip(1 - (x / _HALF_WIDTH) ** 2, 0, None)


def _lip_height(x, upper: bool):
    """Vermilion height (mm) at x: fuller lower lip, Cupid's bow on the upper one."""
    base = np.clip(1 - (x / (_HALF_WIDTH + 2)) ** 2, 0, None) ** 0.6
    if upper:
        return 8.0 * base + 1.6 * np.exp(-(((np.abs(x) - 5.0) / 3.5) ** 2)) - 1.2 * np.exp(-((x / 2.5) ** 2))
    return 10.5 * base


def _surface(x, y, edge, upper: bool):
    """Depth z (mm) of the face at (x, y); ``edge`` is the lip's inner edge height at x."""
    z = -(x**2) / 140.0 - 0.004 * y**2 * (y < 0) - 0.002 * y**2 * (y > 0)
    h = _lip_height(x, upper)
    s = np.abs(y - edge) / np.maximum(h, 1e-3)  # 0 at the inner edge, 1 at the vermilion border
    amp = (5.0 if upper else 6.0) * np.clip(1 - (x / (_HALF_WIDTH + 4)) ** 2, 0, None)
    bump = np.where(s < 1.25, np.sin(np.pi * np.clip(0.25 + 0.6 * s, 0, 1)) ** 1.2, 0.0)
    lipness = np.clip(1.15 - s, 0, 1) * (h > 0.5)
    return z + amp * bump, lipness


def default_face(columns: int = 81, rows: int = 30) -> tuple[Mesh, RigSpec]:
    """The built-in face mesh (metres) and its rig.

    ``2 * columns * (rows + 1)`` vertices less the shared ones outside the mouth, plus the cavity
    (about 5 000 with the defaults). The upper and lower lips are separate surfaces along the slit, so they
    can part; the rig uses geodesic distances so each lip follows its own control point.
    """
    if columns % 2 == 0 or columns < 21 or rows < 8:
        raise ValueError("default_face: columns must be odd and >= 21, rows >= 8")
    X0, X1, Y_TOP, Y_BOT = 45.0, 45.0, 30.0, -42.0
    # Columns: denser across the mouth, with x = ±_HALF_WIDTH exactly on a column.
    u = np.linspace(-1, 1, columns)
    x = np.sign(u) * np.abs(u) ** 1.3 * X0
    k = np.argmin(np.abs(np.abs(x) - _HALF_WIDTH) + (x < 0) * 1e9)
    x[k], x[columns - 1 - k] = _HALF_WIDTH, -_HALF_WIDTH
    t = (np.arange(rows + 1) / rows) ** 1.6  # rows: dense near the lips

    verts, colors, index = [], [], {}

    def add(key, p, c):
        index[key] = len(verts)
        verts.append(p)
        colors.append(c)

    for upper in (True, False):
        for j, xj in enumerate(x):
            inside = abs(xj) < _HALF_WIDTH - 1e-9
            edge = (_gap(xj) / 2) if upper else (-_gap(xj) / 2)
            far = Y_TOP if upper else Y_BOT
            for i, ti in enumerate(t):
                if i == 0 and not inside and not upper:
                    index[(upper, j, i)] = index[(True, j, 0)]  # weld outside the slit
                    continue
                y = edge + ti * (far - edge)
                z, lip = _surface(xj, y, edge, upper)
                c = (1 - lip) * _SKIN + lip * _LIP
                add((upper, j, i), (xj, y, z), c)

    faces = []
    for upper in (True, False):
        for j in range(columns - 1):
            for i in range(rows):
                a, b = index[(upper, j, i)], index[(upper, j + 1, i)]
                c, d = index[(upper, j + 1, i + 1)], index[(upper, j, i + 1)]
                # counter-clockwise seen from +Z
                faces += [(a, b, c), (a, c, d)] if upper else [(a, c, b), (a, d, c)]

    # Mouth cavity: a dark curved back wall behind the slit (held by the head bone: far from the lips).
    n0 = len(verts)
    cu, cv = np.meshgrid(np.linspace(-_HALF_WIDTH - 3, _HALF_WIDTH + 3, 15), np.linspace(-16, 12, 9))
    for px, py in zip(cu.ravel(), cv.ravel()):
        verts.append((px, py, -14.0 - px**2 / 90.0))
        colors.append(_CAVITY)
    for r in range(8):
        for q in range(14):
            a = n0 + r * 15 + q
            faces += [(a, a + 1, a + 16), (a, a + 16, a + 15)]

    mm = np.asarray(verts, dtype=np.float64)
    mesh = Mesh(mm * 1e-3, np.asarray(faces), np.asarray(colors).round().astype(np.uint8))
    mid = int(np.argmin(np.abs(x)))
    src = [index[(True, mid, 0)], index[(False, mid, 0)], index[(True, columns - 1 - k, 0)], index[(True, k, 0)]]
    # left corner is +X
    if mesh.vertices[src[2], 0] < mesh.vertices[src[3], 0]:
        src[2], src[3] = src[3], src[2]
    rig = RigSpec(
        control_points=mesh.vertices[src],
        units_per_mm=1e-3,
        radius=[0.024, 0.024, 0.020, 0.020],  # no point reaches another: each follows its own exactly,
        falloff="gaussian",
        distance="geodesic",
        features=("opening", "width"),
        source_vertices=src,
    )
    return mesh, rig
