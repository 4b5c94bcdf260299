"""The viewer page in a real headless Chromium (DevTools protocol over loopback): closed vs open mouth.

Skips when no Chromium is installed (Debian: apt-get install chromium) or websocket-client is missing.
"""

import time

import numpy as np
import pytest
import torch

from torchlip.animation import LipRig, default_face
from torchlip.animation.gltf import write_gltf
from torchlip.animation.viewer import write_viewer

from browser import needs_browser, open_page

# drives a headless Chromium
pytestmark = pytest.mark.slow


FPS = 30.0
CLOSED_T, OPEN_T = 0.4, 1.5


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    d = tmp_path_factory.mktemp("viewer")
    mesh, spec = default_face()
    rig = LipRig(mesh.vertices, mesh.faces, spec)
    t = torch.arange(int(2.0 * FPS)) / FPS
    opening = torch.where(t < 0.8, 0.0, 18.0)  # closed, then wide open
    feats = torch.stack([opening, torch.full_like(t, 50.0)], 1)
    write_gltf(d / "talk.glb", mesh, rig.weights.double().numpy(), spec.control_points,
               rig.control_point_tracks(feats).double().numpy(), FPS)
    import soundfile

    sr = 16000
    tt = np.arange(int(2.0 * sr)) / sr
    soundfile.write(d / "talk.wav", 0.1 * np.sin(2 * np.pi * 220 * tt), sr)
    write_viewer(d / "talk.html", d / "talk.glb", audio=d / "talk.wav")
    return d


@pytest.fixture(scope="module")
def browser(page):
    with open_page(page, "talk.html", "!!(window.torchlipViewer && window.torchlipViewer.ready)", 800, 700,
                   webgl=True) as dt:
        yield dt


def mouth_region(img):
    h, w = img.shape[:2]
    stage_h = h - 56
    return img[int(0.30 * stage_h) : int(0.62 * stage_h), int(0.25 * w) : int(0.75 * w)]


@needs_browser
def test_viewer_shows_the_mouth_closed_then_open(browser, page):
    assert browser.evaluate("window.torchlipViewer.duration") == pytest.approx(2.0, abs=1e-3)  # the audio's
    assert browser.evaluate(f"window.torchlipViewer.seek({CLOSED_T})") == pytest.approx(CLOSED_T)
    closed = browser.screenshot()
    browser.evaluate(f"window.torchlipViewer.seek({OPEN_T})")
    opened = browser.screenshot()
    from PIL import Image

    Image.fromarray(closed.astype(np.uint8)).save(page / "closed.png")
    Image.fromarray(opened.astype(np.uint8)).save(page / "open.png")
    a, b = mouth_region(closed), mouth_region(opened)
    assert a.std() > 5, "nothing rendered in the mouth region"
    diff = np.abs(a - b).max(axis=2)
    assert (diff > 40).mean() > 0.02, "the mouth region did not change between the closed and the open frame"

    def dark(x):  # the mouth cavity is near black-red
        return ((x.max(axis=2) < 70)).mean()

    assert dark(b) > dark(a) + 0.02, (dark(a), dark(b))
    # the scrubber and the time label follow the seek
    duration = browser.evaluate("window.torchlipViewer.duration")
    assert browser.evaluate("document.getElementById('scrub').value") == str(round(1000 * OPEN_T / duration))
    assert browser.evaluate("document.getElementById('time').textContent").startswith("1.50")
    assert browser.errors() == []


@needs_browser
def test_play_pause_advance_the_clock(browser):
    browser.evaluate("window.torchlipViewer.seek(0)")
    browser.evaluate("document.getElementById('play').click()")
    browser.wait_for("window.torchlipViewer.time() > 0.2", timeout=30)
    assert browser.evaluate("document.getElementById('play').textContent") == "Pause"
    browser.evaluate("document.getElementById('play').click()")
    t0 = browser.evaluate("window.torchlipViewer.time()")
    time.sleep(0.3)
    assert browser.evaluate("window.torchlipViewer.time()") == pytest.approx(t0, abs=1e-6)
    assert browser.evaluate("window.torchlipViewer.playing") is False
    assert browser.errors() == []
