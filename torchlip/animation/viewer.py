"""``torchlip view``: a self-contained HTML page that plays a glTF animation with its audio: the skinned face
``torchlip animate`` writes, or a user's avatar with a morph-target (``weights``) animation added by
``torchlip animate --avatar`` (the clip named ``torchlip``, else the file's first).

The page inlines three.js (a vendored, minified bundle of three 0.187.0 and its GLTFLoader:
``assets/three-bundle.min.js``, MIT licence in ``assets/three.LICENSE``; rebuilt from
``assets/three-bundle.entry.js``), the ``.glb`` and the audio as base64, so it opens from disk with no
server. The audio's clock drives the animation; play/pause and a scrubber control both.
``window.torchlipViewer`` exposes ``ready``, ``duration``, ``clip`` (the playing clip's name), ``morphTargets``
(``{mesh: [target names]}`` as three.js read them), ``time()``,
``seek(t)``, ``play()``, ``pause()`` and ``project(x, y, z)`` (a world point's page pixels).
"""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path

from torchlip.io import atomic_write_text

__all__ = ["viewer_page", "write_viewer"]

ASSETS = Path(__file__).with_name("assets")
_AUDIO_TYPES = {".wav": "audio/wav", ".mp3": "audio/mpeg", ".ogg": "audio/ogg", ".flac": "audio/flac", ".m4a": "audio/mp4"}


def write_viewer(out: str | os.PathLike, glb: str | os.PathLike, audio: str | os.PathLike | None = None) -> None:
    """Write the viewer page for ``glb`` (a binary glTF) and optional ``audio`` to ``out``."""
    atomic_write_text(out, viewer_page(glb, audio))


def viewer_page(glb: str | os.PathLike, audio: str | os.PathLike | None = None) -> str:
    """The viewer page (HTML) for ``glb`` (a binary glTF) and optional ``audio``; errors name the file."""
    glb = Path(glb)
    if not glb.is_file():
        raise FileNotFoundError(f"{glb}: animation file not found")
    data = glb.read_bytes()
    if data[:4] != b"glTF":
        raise ValueError(f"{glb}: not a binary glTF (.glb) file; write one with torchlip animate --out NAME.glb")
    audio_tag = ""
    if audio is not None:
        audio = Path(audio)
        if not audio.is_file():
            raise FileNotFoundError(f"{audio}: audio file not found")
        mime = _AUDIO_TYPES.get(audio.suffix.lower())
        if mime is None:
            raise ValueError(f"{audio}: audio must be one of {', '.join(_AUDIO_TYPES)}")
        src = f"data:{mime};base64," + base64.b64encode(audio.read_bytes()).decode("ascii")
        audio_tag = f'<audio id="audio" preload="auto" src="{src}"></audio>'
    three = (ASSETS / "three-bundle.min.js").read_text(encoding="utf-8").replace("</script", "<\\/script")
    page = (ASSETS / "viewer.html").read_text(encoding="utf-8")
    for key, value in (
        ("__TITLE__", html.escape(glb.name)),
        ("__AUDIO__", audio_tag),
        ("__GLB__", base64.b64encode(data).decode("ascii")),
        ("__THREE__", three),
    ):
        page = page.replace(key, value, 1)
    return page
