"""A retargeted avatar in the viewer page, in a real headless Chromium: three.js loads the written GLB, plays its
morph-target clip with the audio, and the mouth differs between a closure and an open frame.

Skips when no Chromium is installed (Debian: apt-get install chromium) or websocket-client is missing.
"""

import numpy as np
import pytest
import torch

from torchlip.animation.avatar import load_avatar
from torchlip.animation.procedural_avatars import write_procedural_avatar
from torchlip.animation.retargeting import retarget, write_retargeted
from torchlip.animation.viewer import write_viewer

from browser import needs_browser, open_page

# drives a headless Chromium
pytestmark = pytest.mark.slow

FPS = 30.0
CLOSED_T, OPEN_T = 0.5, 1.5
CAL = {"opening": {"closed": 0.5, "rest": 5.0, "open": 12.0}}


@pytest.fixture(scope="module", params=["arkit", "rpm", "vrm"])
def page(request, tmp_path_factory):
    kind = request.param
    d = tmp_path_factory.mktemp(f"avatar-{kind}")
    avatar = load_avatar(write_procedural_avatar(d / "head.glb", kind))
    t = torch.arange(int(2.0 * FPS), dtype=torch.float64) / FPS
    opening = torch.where((t > 0.3) & (t < 0.7), 0.0, torch.where(t > 1.0, 12.0, 5.0))  # a closure, then wide open
    W = retarget(avatar, opening[:, None], ("opening",), FPS, CAL)
    write_retargeted(avatar, W, FPS, d / "talk.glb")
    import soundfile

    sr = 16000
    tt = np.arange(int(2.0 * sr)) / sr
    soundfile.write(d / "talk.wav", 0.1 * np.sin(2 * np.pi * 220 * tt), sr)
    write_viewer(d / "talk.html", d / "talk.glb", audio=d / "talk.wav")
    with open_page(d, "talk.html", "!!(window.torchlipViewer && window.torchlipViewer.ready)", 800, 700, webgl=True) as dt:
        yield kind, d, avatar, W, dt


def mouth_box(dt, avatar):
    """Page pixels around the mouth: the projected landmarks (mm → the file's metres), padded."""
    pts = avatar.landmark_positions() / 1000.0
    xy = np.array([dt.evaluate(f"window.torchlipViewer.project({x}, {y}, {z})") for x, y, z in pts])
    pad = 0.35 * (xy[:, 0].max() - xy[:, 0].min())
    return (int(xy[:, 0].min() - pad), int(xy[:, 0].max() + pad), int(xy[:, 1].min() - pad), int(xy[:, 1].max() + pad))


@needs_browser
def test_the_viewer_plays_the_avatars_morph_targets(page):
    kind, d, avatar, W, dt = page
    assert dt.evaluate("window.torchlipViewer.clip") == "torchlip"
    assert dt.evaluate("window.torchlipViewer.duration") == pytest.approx(2.0, abs=1e-3)
    # three.js's own reading of the file: the head's morph targets, named as in the avatar
    targets = dt.evaluate("window.torchlipViewer.morphTargets")
    head = avatar.mouth_mesh.name
    expected = avatar.target_names if kind != "vrm" else [str(k) for k in range(len(avatar.target_names))]
    assert targets[head] == expected, targets  # (VRM: no names in the mesh; three.js numbers them)
    assert dt.evaluate(f"window.torchlipViewer.seek({CLOSED_T})") == pytest.approx(CLOSED_T)
    closed = dt.screenshot()
    dt.evaluate(f"window.torchlipViewer.seek({OPEN_T})")
    opened = dt.screenshot()
    from PIL import Image

    Image.fromarray(closed.astype(np.uint8)).save(d / "closed.png")
    Image.fromarray(opened.astype(np.uint8)).save(d / "open.png")
    x0, x1, y0, y1 = mouth_box(dt, avatar)
    assert 0 <= x0 < x1 <= closed.shape[1] and 0 <= y0 < y1 <= closed.shape[0] - 56, (x0, x1, y0, y1)
    a, b = closed[y0:y1, x0:x1], opened[y0:y1, x0:x1]
    assert a.std() > 5, "nothing rendered in the mouth region"
    diff = np.abs(a - b).max(axis=2)
    assert (diff > 40).mean() > 0.03, "the mouth region did not change between the closure and the open frame"

    def dark(x):  # the mouth cavity behind the parted lips is near black-red
        return (x.max(axis=2) < 70).mean()

    assert dark(b) > dark(a) + 0.03, (dark(a), dark(b))
    # outside the mouth the head did not move
    far = np.abs(closed[: y0 - 40] - opened[: y0 - 40]).max(axis=2)
    assert (far > 40).mean() < 0.002
    assert dt.errors() == []
