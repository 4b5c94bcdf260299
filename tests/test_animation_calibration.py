"""A trained model carries its speaker's lip calibration, and the rig maps the speaker's closed mouth onto the
mesh's closed mouth: EMA sensors on the vermilion border are ~30 mm apart when the lips are closed."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from torchlip.animation.rig import speaker_to_mesh
from torchlip.features.lips import lip_calibration

from fixture_models import REPO


def test_lip_calibration_is_the_percentiles_of_valid_frames():
    g = torch.Generator().manual_seed(0)
    a = 30 + 10 * torch.rand(200, 2, generator=g, dtype=torch.float64)
    b = 30 + 10 * torch.rand(150, 2, generator=g, dtype=torch.float64)
    b[:20] = float("nan")  # sensor dropouts are not part of it
    cal = lip_calibration([a, b], ["opening", "width"])
    x = torch.cat([a, b[20:]]).numpy()
    for d, n in enumerate(["opening", "width"]):
        want = np.percentile(x[:, d], [5, 50, 95])
        assert [cal[n][k] for k in ("closed", "rest", "open")] == pytest.approx(list(want), rel=1e-12)
    with pytest.raises(ValueError, match="two valid frames"):
        lip_calibration([torch.full((3, 1), float("nan"))], ["opening"])


def test_speaker_to_mesh():
    cal = {"opening": {"closed": 30.0, "rest": 34.0, "open": 44.0}, "width": {"closed": 50, "rest": 55, "open": 60}}
    x = torch.tensor([[29.0, 55.0, 3.0], [30.0, 57.0, 1.0], [44.0, 52.0, 2.0]], dtype=torch.float64)
    y = speaker_to_mesh(x, ("opening", "width", "protrusion"), cal, {"opening": 2.0, "width": 48.0, "protrusion": 0.0})
    # closed -> the control points meet (never cross), the width moves about the mesh's rest width, mm stay mm;
    # a feature without a calibration passes unchanged
    assert y.tolist() == [[0.0, 48.0, 3.0], [0.0, 50.0, 1.0], [14.0, 45.0, 2.0]]


def _lip_gaps(model, audio, out):
    r = subprocess.run([sys.executable, "-m", "torchlip.cli", "animate", "--model", str(model), "--audio", str(audio),
                        "--out", str(out)], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    cp = np.load(out)["control_points"]  # (T, 4, 3): upper lip, lower lip, corners
    return np.linalg.norm(cp[:, 0] - cp[:, 1], axis=1)


@pytest.mark.slow
def test_a_real_speakers_model_closes_the_face(stem_model, tmp_path):
    model, root = stem_model
    meta = json.loads((model / "model.json").read_text())
    cal = meta["lip_calibration"]["opening"]
    assert 20 < cal["closed"] < cal["rest"] < cal["open"] < 60  # EMA: tens of mm even when closed
    audio = next((root / "wavfiles").glob("*14.wav"))
    gap = _lip_gaps(model, audio, tmp_path / "talk.npz")
    assert gap.min() <= 0.15 * gap.max(), (gap.min(), gap.max())  # the model's most closed frame is closed
    # without the calibration the rig takes the sensors' distance for the lip gap: the face never closes
    raw = tmp_path / "raw"
    shutil.copytree(model, raw)
    del meta["lip_calibration"]
    (raw / "model.json").write_text(json.dumps(meta))
    gap_raw = _lip_gaps(raw, audio, tmp_path / "raw.npz")
    assert gap_raw.min() > 0.5 * gap_raw.max()
