"""``torchlip animate`` / ``torchlip view`` end to end on hand-made trajectories."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from torchlip.animation import LipRig, default_face, load_mesh
from torchlip.animation.export import read_trajectory, write_trajectory
from torchlip.animation.rig import resample
from torchlip.cli import main

FPS_IN = 100.0


@pytest.fixture(scope="module")
def face():
    mesh, spec = default_face()
    return mesh, spec, LipRig(mesh.vertices, mesh.faces, spec)


@pytest.fixture
def traj_csv(tmp_path):
    t = np.arange(41) / FPS_IN  # 0.4 s
    opening = 2 + 10 * np.sin(np.pi * t / 0.4) ** 2
    width = 50 - 4 * np.sin(np.pi * t / 0.4)
    p = tmp_path / "traj.csv"
    p.write_text("time,opening,width\n" + "".join(f"{a:.4f},{b:.6f},{c:.6f}\n" for a, b, c in zip(t, opening, width)))
    return p, np.stack([opening, width], 1)


def expected_features(values, fps_out):
    return resample(torch.as_tensor(values), FPS_IN, fps_out)


def test_no_model_gives_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["animate", "--audio", "speech.wav", "--out", "talk.glb"]) == 2
    err = capsys.readouterr().err
    assert "no trained model at models/default; run python train.py" in err
    assert main(["animate", "--out", "talk.json", "--format", "rhubarb-json"]) == 2
    assert "no trained model at models/default" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_model_folder_that_is_not_a_model(tmp_path, capsys):
    (tmp_path / "m").mkdir()
    assert main(["animate", "--model", str(tmp_path / "m"), "--audio", "x.wav", "--out", str(tmp_path / "a.glb")]) == 2
    assert "not a torchlip model directory" in capsys.readouterr().err
    assert not (tmp_path / "a.glb").exists()


@pytest.mark.slow
def test_npz_and_csv_exports_round_trip(tmp_path, traj_csv, face):
    mesh, spec, rig = face
    path, values = traj_csv
    assert main(["animate", "--trajectory", str(path), "--out", str(tmp_path / "a.npz"), "--fps", "25"]) == 0
    exp = expected_features(values, 25.0)
    with np.load(tmp_path / "a.npz", allow_pickle=False) as z:
        np.testing.assert_allclose(z["trajectory"], exp, atol=1e-9)
        assert list(z["names"]) == ["opening", "width"] and float(z["fps"]) == 25.0
        np.testing.assert_allclose(z["control_points"], rig.control_point_tracks(exp.float()).double(), atol=1e-7)
        np.testing.assert_allclose(z["times"], np.arange(len(exp)) / 25.0)
    # the exported npz and csv are valid trajectory inputs again
    back = read_trajectory(tmp_path / "a.npz")
    assert back.fps == 25.0 and back.names == ("opening", "width")
    assert main(["animate", "--trajectory", str(tmp_path / "a.npz"), "--out", str(tmp_path / "b.csv"), "--fps", "25"]) == 0
    csv_back = read_trajectory(tmp_path / "b.csv")
    assert csv_back.fps == pytest.approx(25.0)
    np.testing.assert_allclose(csv_back.values, exp, atol=1e-5)
    header = (tmp_path / "b.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["time", "opening", "width"] and header[-1] == "right_corner_z" and len(header) == 15


@pytest.mark.slow
def test_obj_folder_holds_every_deformed_frame(tmp_path, traj_csv, face):
    mesh, spec, rig = face
    path, values = traj_csv
    out = tmp_path / "frames"
    assert main(["animate", "--trajectory", str(path), "--out", str(out), "--format", "obj", "--fps", "10"]) == 0
    files = sorted(out.glob("frame_*.obj"))
    exp = rig(expected_features(values, 10.0).float()).double().numpy()
    assert len(files) == len(exp) == 5
    for k in (0, 2, 4):
        m = load_mesh(files[k])
        np.testing.assert_allclose(m.vertices, exp[k], atol=1e-6)
        np.testing.assert_array_equal(m.faces, mesh.faces)
    assert (out / "fps.txt").read_text().strip() == "10"
    # A second run replaces the folder whole.
    assert main(["animate", "--trajectory", str(path), "--out", str(out) + "/", "--fps", "5"]) == 0
    assert len(list(out.glob("frame_*.obj"))) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames", "traj.csv"]


def test_glb_from_the_cli_and_the_viewer_page(tmp_path, traj_csv, face):
    from torchlip.animation.gltf import read_gltf

    path, values = traj_csv
    assert main(["animate", "--trajectory", str(path), "--out", str(tmp_path / "a.glb")]) == 0
    d = read_gltf(tmp_path / "a.glb")
    assert len(d["times"]) == len(expected_features(values, 30.0))
    assert main(["view", str(tmp_path / "a.glb")]) == 0
    page = (tmp_path / "a.html").read_text()
    assert "TorchlipThree" in page and "<audio" not in page
    (tmp_path / "bad.glb").write_text("nope")
    assert main(["view", str(tmp_path / "bad.glb")]) == 2


def test_partial_trajectory_and_named_columns(tmp_path, face):
    _, spec, _ = face
    p = tmp_path / "demo.csv"
    p.write_text("frame,recording,mlpg_gv\n0,1.0,2.0\n1,1.5,4.0\n2,2.0,6.0\n")
    t = read_trajectory(p, columns=["mlpg_gv"])
    assert t.names == ("opening",) and t.fps == 100.0
    np.testing.assert_allclose(t.values[:, 0], [2, 4, 6])
    out = tmp_path / "o.npz"
    assert main(["animate", "--trajectory", str(p), "--columns", "mlpg_gv", "--trajectory-fps", "30", "--out", str(out)]) == 0
    with np.load(out) as z:
        # the file's one feature and no other: the rig's width is held at rest on the mesh, not written
        assert list(z["names"]) == ["opening"] and z["trajectory"].shape == (3, 1)
        np.testing.assert_allclose(z["trajectory"][:, 0], [2, 4, 6])
        corners = z["control_points"][:, 2:, 0]  # the corners' x: the mesh's rest width
        np.testing.assert_allclose(corners[:, 0] - corners[:, 1], spec.calibrated_neutral()["width"] * spec.units_per_mm)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--trajectory", "missing.csv", "--out", "a.glb"], "missing.csv: trajectory file not found"),
        (["--trajectory", "{bad}", "--out", "a.glb"], "no feature column"),
        (["--trajectory", "{good}", "--out", "a.fbx"], "cannot tell the output format"),
        (["--trajectory", "{good}", "--out", "a.glb", "--mesh", "face.obj"], "--mesh and --rig go together"),
        (["--trajectory", "{good}", "--out", "a.glb", "--columns", "nope"], "no column(s) ['nope']"),
        (["--units", "missing.lab", "--out", "a.tsv"], "missing.lab: units file not found"),
    ],
)
def test_bad_input_is_named(tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.csv").write_text("time,foo\n0,1\n")
    (tmp_path / "good.csv").write_text("time,opening\n0,1\n0.01,2\n")
    args = [a.format(bad="bad.csv", good="good.csv") for a in args]
    assert main(["animate", *args]) == 2
    assert message in capsys.readouterr().err
    assert not list(tmp_path.glob("a.*"))


@pytest.mark.slow
def test_gif_preview(tmp_path, face):
    from PIL import Image

    pytest.importorskip("matplotlib")
    p = tmp_path / "t.npz"
    write_trajectory(p, np.array([[2.0, 50], [8, 48], [14, 46], [8, 48]]), ("opening", "width"), 10.0)
    assert main(["animate", "--trajectory", str(p), "--out", str(tmp_path / "a.gif"), "--fps", "10"]) == 0
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames == 4
        frames = []
        for k in (0, 2):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB")).astype(int))
    top = slice(0, int(0.7 * frames[0].shape[0]))
    # the open frame has a dark mouth cavity, the closed one almost none
    dark = [(f[top].max(axis=2) < 80).mean() for f in frames]
    assert dark[1] > dark[0] + 0.01, dark


@pytest.mark.slow
def test_mp4_preview_muxes_the_audio(tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    pytest.importorskip("matplotlib")
    import soundfile

    sr = 16000
    soundfile.write(tmp_path / "s.wav", 0.1 * np.sin(np.arange(sr // 2) / 5.0), sr)
    p = tmp_path / "t.npz"
    write_trajectory(p, np.array([[2.0, 50], [10, 47], [2, 50], [10, 47], [2, 50], [10, 47]]), ("opening", "width"), 10.0)
    out = tmp_path / "a.mp4"
    assert main(["animate", "--trajectory", str(p), "--audio", str(tmp_path / "s.wav"), "--out", str(out), "--fps", "10"]) == 0
    info = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(out)], capture_output=True, text=True).stderr
    assert "Video: h264" in info and "Audio: aac" in info, info
    n, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert n == 6


def test_mp4_without_imageio_ffmpeg_says_what_to_install(tmp_path, monkeypatch, capsys):
    pytest.importorskip("matplotlib")
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import imageio_ffmpeg now raises ImportError
    p = tmp_path / "t.npz"
    write_trajectory(p, np.array([[2.0, 50], [10, 47], [2, 50]]), ("opening", "width"), 10.0)
    assert main(["animate", "--trajectory", str(p), "--out", str(tmp_path / "a.mp4"), "--fps", "10"]) == 2
    err = capsys.readouterr().err
    assert "imageio-ffmpeg" in err and "torchlip[video]" in err and "Traceback" not in err
    assert not list(tmp_path.glob("a*"))


# --- with a model: the files hold the model's own features -----------------------------------------------------


@pytest.mark.slow
def test_csv_from_a_model_holds_its_own_lip_features(tmp_path, feature_cache, references, face):
    """A model of opening + protrusion (the replaying fixture, with a lip calibration): the CSV holds exactly
    those two features under the model's names, as they are animated (mapped onto the mesh), not the rig's
    opening + width with width a constant 50 mm; its control-point tracks are the animated mesh's, and the
    file animated again gives the same animation."""
    import json

    from fixture_models import make_model
    from torchlip.animation.export import Trajectory, align_features
    from torchlip.animation.rig import speaker_to_mesh
    from torchlip.corpus import open_corpus

    mesh, spec, rig = face
    model = make_model(tmp_path / "m", feature_cache)
    meta = json.loads((model / "model.json").read_text())
    calibration = {"opening": {"closed": 1.5, "rest": 4.0, "open": 9.0}, "protrusion": {"closed": 0.0, "rest": 1.0, "open": 3.0}}
    meta["lip_calibration"] = calibration
    (model / "model.json").write_text(json.dumps(meta))
    wav = open_corpus("demo")["vtl0130"].files[0]
    out = tmp_path / "talk.csv"
    assert main(["animate", "--model", str(model), "--audio", str(wav), "--out", str(out), "--fps", "25"]) == 0
    header = out.read_text().splitlines()[0].split(",")
    assert header[:3] == ["time", "opening", "protrusion"] and "width" not in header and len(header) == 3 + 12
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    ref = references["vtl0130"].lips[:, :2].double()  # what the model synthesises: the recorded motion
    mapped = speaker_to_mesh(ref, ("opening", "protrusion"), calibration, spec.calibrated_neutral())
    np.testing.assert_allclose(table[:, 1:3], resample(mapped, FPS_IN, 25.0).numpy(), atol=1e-6)
    assert (table[:, 1:3].std(0) > 0.1).all()  # both features move: no constant filler
    feats = align_features(Trajectory(mapped.numpy(), ("opening", "protrusion"), FPS_IN), spec.features,
                           spec.calibrated_neutral())
    tracks = rig.control_point_tracks(resample(torch.as_tensor(feats), FPS_IN, 25.0)).double().numpy()
    np.testing.assert_allclose(table[:, 3:], tracks.reshape(len(tracks), -1), atol=1e-6)  # the mesh's real tracks
    back = read_trajectory(out)
    assert back.names == ("opening", "protrusion") and back.fps == pytest.approx(25.0)
    again = tmp_path / "again.npz"
    assert main(["animate", "--trajectory", str(out), "--out", str(again), "--fps", "25"]) == 0
    with np.load(again) as z:
        np.testing.assert_allclose(z["control_points"].reshape(len(tracks), -1), table[:, 3:], atol=1e-6)


@pytest.mark.slow
def test_help_describes_auto_as_the_recogniser_does():
    """``auto`` is chosen per utterance (torchlip.system.synthesizer): the model's own recogniser where the speech
    fits its training voice, pocketsphinx otherwise and whenever a transcript is given; hmm without
    pocketsphinx. The help says so, not "pocketsphinx when installed"."""
    r = subprocess.run([sys.executable, "-m", "torchlip.cli", "animate", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    assert "pocketsphinx when installed" not in text
    assert "auto: the model's own where the speech sounds like its training voice, pocketsphinx otherwise and with --text" in text
    assert "without pocketsphinx (or for a model of motion units) ``auto`` is ``hmm``" in text


@pytest.mark.slow
def test_console_script_module_runs():
    r = subprocess.run([sys.executable, "-m", "torchlip.cli", "animate", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "--trajectory" in r.stdout and "rhubarb-json" in r.stdout
