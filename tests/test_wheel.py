"""The package as a user installs it: the wheel, installed outside the repository (not editable), trains a shipped
recipe by name and animates from another directory with nothing of the checkout on the path; and the editable
install is the package, not a folder beside it of the same name."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(cmd, cwd, env, timeout=900):
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, (cmd, r.stdout[-2000:], r.stderr[-3000:])
    return r


def test_the_wheel_installed_elsewhere_trains_a_recipe_by_name_and_animates(tmp_path):
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels), str(REPO)],
         tmp_path, dict(os.environ))
    (wheel,) = wheels.glob("torchlip-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    assert {"torchlip/recipes/default.toml", "torchlip/recipes/stem-e2va.toml",
            "torchlip/recipes/neural.toml", "torchlip/serve/static/index.html", "torchlip/serve/static/live.js",
            "torchlip/serve/static/pcm-worklet.js"} <= set(names)
    assert not any(n.startswith(("tests/", "experiments/", "benchmarks/", "configs/")) for n in names)
    site = tmp_path / "site"
    _run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)], tmp_path,
         dict(os.environ))
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(site)  # ahead of the editable checkout's path entry
    where = _run([sys.executable, "-c", "import torchlip, sys; print(torchlip.__file__); "
                  "print([p for p in sys.path if p.startswith(%r)])" % str(REPO)], work, env).stdout.splitlines()
    assert where[0].startswith(str(site))
    train = ("import sys, torchlip\n"
             "out = torchlip.train('neural', out='models/tiny', progress=False, overrides=["
             "'corpus.test_glob=[\"vtl0140\"]', 'corpus.max_utterances=4', 'neural.hidden=8', 'neural.layers=1', "
             "'neural.epochs=1', 'neural.validation_fraction=0.0'])\n"
             "print(out)\n")
    _run([sys.executable, "-c", train], work, env)
    meta = json.loads((work / "models" / "tiny" / "model.json").read_text())
    assert meta["kind"] == "neural" and meta["config"]["corpus"]["root"] == "demo"
    audio = Path(str(site)) / "torchlip" / "corpus" / "vtl_demo" / "audio"
    wav = sorted(audio.glob("vtl0140*"))[0]
    _run([sys.executable, "-m", "torchlip.cli", "animate", "--model", "models/tiny", "--audio", str(wav), "--out",
          "talk.glb"], work, env)
    assert (work / "talk.glb").stat().st_size > 1000
    help_ = _run([sys.executable, str(REPO / "train.py"), "--help"], work, env).stdout
    assert "stem-e2va" in help_


def test_a_folder_named_torchlip_beside_a_script_does_not_shadow_the_package(tmp_path):
    (tmp_path / "torchlip").symlink_to(REPO)  # a clone folder named like the package, beside the user's script
    script = tmp_path / "mine.py"
    script.write_text("import torchlip\nprint(torchlip.__file__, hasattr(torchlip, 'LipSynthesizer'))\n")
    out = _run([sys.executable, str(script)], tmp_path, dict(os.environ)).stdout.split()
    assert out[1] == "True" and out[0] == str(REPO / "torchlip" / "__init__.py")
