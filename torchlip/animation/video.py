"""Rendered previews: the animated mouth (front view) above the trajectory plot, as MP4 (audio muxed) or GIF.

Rendering is matplotlib's Agg (flat-shaded triangles, painter's order, orthographic view along −Z);
MP4 goes through imageio-ffmpeg's ffmpeg, GIF through Pillow.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from torchlip.io import atomic_path

__all__ = ["render_mesh_image", "write_preview"]

_LIGHT = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])


def _matplotlib():
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
        from matplotlib.collections import PolyCollection
    except ImportError as e:
        raise ImportError("video/GIF previews need matplotlib: pip install matplotlib") from e
    return plt, PolyCollection


def _shaded(vertices, faces, colors):
    tri = vertices[faces]  # (F, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    lam = 0.35 + 0.65 * np.abs(n @ _LIGHT)
    base = colors[faces].mean(1)[:, :3] / 255.0 if colors is not None else np.full((len(faces), 3), 0.8)
    order = np.argsort(tri[:, :, 2].mean(1))  # far to near
    return tri[order, :, :2], np.clip(base[order] * lam[order, None], 0, 1)


class _Figure:
    """One figure reused for every frame: mesh axes on top, trajectory axes below."""

    def __init__(self, mesh, rest, trajectory, names, fps, size=(480, 600), dpi=100):
        plt, PolyCollection = _matplotlib()
        self.plt = plt
        self.mesh = mesh
        w, h = size
        self.fig = plt.figure(figsize=(w / dpi, h / dpi), dpi=dpi)
        self.ax = self.fig.add_axes([0, 0.3, 1, 0.7])
        self.ax.set_aspect("equal")
        self.ax.axis("off")
        lo, hi = rest.min(0), rest.max(0)
        c, half = (lo + hi) / 2, (hi - lo) / 2 * 0.8  # the central part of the mesh: the mouth
        self.ax.set_xlim(c[0] - half[0], c[0] + half[0])
        self.ax.set_ylim(c[1] - half[1], c[1] + half[1])
        self.fig.patch.set_facecolor("white")
        self.polys = PolyCollection([], edgecolors="face", linewidths=0.6, antialiaseds=False)
        self.ax.add_collection(self.polys)
        self.tax = None
        if trajectory is not None:
            self.tax = self.fig.add_axes([0.12, 0.09, 0.76, 0.18])
            t = np.arange(len(trajectory)) / fps
            axes = [self.tax] + ([self.tax.twinx()] if len(names) > 1 else [])
            for k, name in enumerate(names):
                ax = axes[min(k, len(axes) - 1)]
                ax.plot(t, trajectory[:, k], lw=1.2, color=f"C{k}")
                ax.set_ylabel(f"{name} (mm)", color=f"C{k}", fontsize=8)
                ax.tick_params(labelsize=7)
            self.tax.set_xlim(0, max(t[-1], 1e-3))
            self.tax.set_xlabel("time (s)", fontsize=8)
            self.cursor = self.tax.axvline(0, color="k", lw=0.8)
        self.fps = fps

    def draw(self, vertices, frame: int | None = None) -> np.ndarray:
        verts2d, fc = _shaded(vertices, self.mesh.faces, self.mesh.colors)
        self.polys.set_verts(verts2d)
        self.polys.set_facecolor(fc)
        if self.tax is not None and frame is not None:
            self.cursor.set_xdata([frame / self.fps, frame / self.fps])
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[:, :, :3].copy()

    def close(self):
        self.plt.close(self.fig)


def render_mesh_image(mesh, vertices=None, path: str | os.PathLike | None = None, size=(480, 420)) -> np.ndarray:
    """Render one front view of ``mesh`` (or ``vertices`` on its faces) to an ``(H, W, 3)`` uint8 image.

    Written as PNG when ``path`` is given.
    """
    v = mesh.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    fig = _Figure(mesh, mesh.vertices, None, (), 1.0, size=size)
    fig.ax.set_position([0, 0, 1, 1])
    img = fig.draw(v)
    fig.close()
    if path is not None:
        from PIL import Image

        with atomic_path(path) as tmp:
            Image.fromarray(img).save(tmp, format="PNG")
    return img


def write_preview(
    path: str | os.PathLike,
    mesh,
    frames: np.ndarray,
    fps: float,
    trajectory: np.ndarray | None = None,
    names=("opening", "width"),
    audio: str | os.PathLike | None = None,
    size=(480, 600),
) -> None:
    """Write ``frames (T, V, 3)`` of ``mesh`` as ``.mp4`` (H.264, audio muxed as AAC) or ``.gif``.

    ``trajectory (T, D)`` (mm, at ``fps``) is plotted under the mouth with a cursor at the current frame.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ValueError(f"{path}: preview format must be .mp4 or .gif")
    frames = np.asarray(frames, dtype=np.float64)
    fig = _Figure(mesh, mesh.vertices, trajectory, names, fps, size=size)
    try:
        if suffix == ".gif":
            from PIL import Image

            images = [Image.fromarray(fig.draw(f, i)) for i, f in enumerate(frames)]
            with atomic_path(path) as tmp:
                images[0].save(
                    tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0
                )
        else:
            try:
                import imageio_ffmpeg
            except ImportError as e:
                raise ImportError("MP4 previews need imageio-ffmpeg: pip install 'torchlip[video]' "
                                  "(or pip install imageio-ffmpeg); .gif previews need only the core install") from e
            if audio is not None and not Path(audio).is_file():
                raise FileNotFoundError(f"{audio}: audio file not found")
            h, w = fig.draw(frames[0], 0).shape[:2]
            with atomic_path(path) as tmp:
                kw = dict(audio_path=str(audio), audio_codec="aac") if audio is not None else {}
                writer = imageio_ffmpeg.write_frames(
                    str(tmp), (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=8,
                    **kw
                )
                writer.send(None)
                for i, f in enumerate(frames):
                    writer.send(np.ascontiguousarray(fig.draw(f, i)))
                writer.close()
    finally:
        fig.close()
