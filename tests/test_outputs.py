"""Outputs that cannot be written: ``torchlip animate``, ``torchlip view`` and ``evaluate.py`` end with one
line naming the folder (``PROG: FOLDER: cannot write (reason)``), exit status 2, and leave nothing
half-written (:func:`torchlip.io.check_writable`, :func:`torchlip.io.writing`).

The tests run as any user, root included (root ignores permission bits): an unwritable folder is a path under
a regular file, a read-only file system and a full disk are simulated where the writing happens."""

import errno
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from torchlip.cli import main as torchlip_main
from torchlip.evaluation import evaluate_pairs, write_report
from torchlip.evaluation.cli import main as evaluate_main
from torchlip.io import OutputError, check_writable, writing

from fixture_models import REPO, make_model


def everything(folder: Path) -> list:
    """Every path under ``folder``, hidden ones (temporary files) included."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def traj(tmp_path):
    t = np.arange(21) / 100.0
    p = tmp_path / "traj.csv"
    p.write_text("time,opening\n" + "".join(f"{a:.2f},{2 + 8 * np.sin(np.pi * a / 0.2) ** 2:.4f}\n" for a in t))
    return p


@pytest.fixture
def blocked(tmp_path):
    """A regular file where an output folder should be."""
    p = tmp_path / "notes.txt"
    p.write_text("a file, not a folder\n")
    return p


@pytest.fixture
def disk_full(monkeypatch):
    """Call it to make every ``Path.write_text``/``write_bytes`` write half its data and then fail as a full disk
    does (errno ENOSPC, naming the file)."""

    def full(write):
        def half_then_enospc(self, data, *args, **kwargs):
            write(self, data[: len(data) // 2], *args, **kwargs)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))

        return half_then_enospc

    def fill():
        monkeypatch.setattr(Path, "write_text", full(Path.write_text))
        monkeypatch.setattr(Path, "write_bytes", full(Path.write_bytes))

    return fill


@pytest.fixture
def read_only(monkeypatch):
    """Call it with a folder to make it refuse new files as a read-only file system does (EROFS)."""

    def make(folder: Path):
        real_mkstemp, real_mkdtemp = tempfile.mkstemp, tempfile.mkdtemp

        def refuse(real):
            def f(*args, dir=None, **kwargs):
                if dir is not None and os.path.abspath(dir) == os.path.abspath(folder):
                    raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.path.join(str(dir), "tmp"))
                return real(*args, dir=dir, **kwargs)

            return f

        monkeypatch.setattr(tempfile, "mkstemp", refuse(real_mkstemp))
        monkeypatch.setattr(tempfile, "mkdtemp", refuse(real_mkdtemp))

    return make


# --- the helper ------------------------------------------------------------------------------------------


def test_check_writable_names_the_folder_and_creates_nothing(tmp_path, blocked):
    assert check_writable(tmp_path / "new" / "deeper" / "a.glb") == tmp_path / "new" / "deeper" / "a.glb"
    assert everything(tmp_path) == ["notes.txt"]  # missing folders are made by the writer, not by the check
    with pytest.raises(OutputError) as e:
        check_writable(blocked / "a.glb")
    assert str(e.value) == f"{blocked}: cannot write (it is a file, not a folder)"
    with pytest.raises(OutputError, match=rf"{blocked}/sub: cannot write \({blocked} is a file, not a folder\)"):
        check_writable(blocked / "sub" / "a.glb")
    with pytest.raises(OutputError, match="it is a file, not a folder"):
        check_writable(blocked, folder=True)  # a folder output where a file is
    assert everything(tmp_path) == ["notes.txt"]


def test_writing_turns_only_the_outputs_oserrors_into_output_errors(tmp_path):
    out = tmp_path / "o" / "a.csv"
    with pytest.raises(OutputError, match=rf"^{tmp_path}/o: cannot write \(no space left on device\)$"):
        with writing(out):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # no file named: the output's
    with pytest.raises(FileNotFoundError):  # an input elsewhere is not the output's problem
        with writing(out):
            open(tmp_path.parent / "no-such-input.wav")
    with pytest.raises(FileNotFoundError, match="my own message"):  # a writer's own message passes unchanged
        with writing(out):
            raise FileNotFoundError("my own message")


# --- torchlip animate / view -------------------------------------------------------------------------------


@pytest.mark.parametrize("out, fmt", [("a.glb", None), ("a.csv", None), ("a.npz", None), ("frames", "obj"),
                                      ("a.tsv", None)])
def test_animate_into_a_file_is_one_line(tmp_path, traj, blocked, capsys, out, fmt):
    before = everything(tmp_path)
    args = ["animate", "--out", str(blocked / out)] + (["--format", fmt] if fmt else [])
    if out.endswith(".tsv"):
        (tmp_path / "u.lab").write_text("0 0.1 sil\n0.1 0.2 AA\n")
        before = everything(tmp_path)
        args += ["--units", str(tmp_path / "u.lab")]
    else:
        args += ["--trajectory", str(traj)]
    assert torchlip_main(args) == 2
    expected = (f"torchlip: {blocked / out}: cannot write ({blocked} is a file, not a folder)" if fmt == "obj"
                else f"torchlip: {blocked}: cannot write (it is a file, not a folder)")
    assert one_line(capsys.readouterr().err) == expected
    assert everything(tmp_path) == before


def test_animate_checks_the_output_before_the_model(tmp_path, blocked, capsys):
    # no model, no audio: the unwritable --out is what is reported, before any synthesis could run
    assert torchlip_main(["animate", "--model", str(tmp_path / "none"), "--audio", "x.wav",
                          "--out", str(blocked / "talk.glb")]) == 2
    assert one_line(capsys.readouterr().err) == f"torchlip: {blocked}: cannot write (it is a file, not a folder)"


def test_animate_on_a_full_disk_leaves_nothing(tmp_path, traj, disk_full, capsys):
    out = tmp_path / "out"
    out.mkdir()
    disk_full()
    assert torchlip_main(["animate", "--trajectory", str(traj), "--out", str(out / "a.csv")]) == 2
    assert one_line(capsys.readouterr().err) == f"torchlip: {out}: cannot write (no space left on device)"
    assert everything(out) == []  # the half-written temporary file is gone


def test_animate_into_a_read_only_folder(tmp_path, traj, read_only, capsys):
    out = tmp_path / "ro"
    out.mkdir()
    read_only(out)
    assert torchlip_main(["animate", "--trajectory", str(traj), "--out", str(out / "a.glb")]) == 2
    assert one_line(capsys.readouterr().err) == f"torchlip: {out}: cannot write (read-only file system)"
    assert everything(out) == []


def test_view_into_a_file_or_a_full_disk(tmp_path, traj, blocked, disk_full, capsys):
    glb = tmp_path / "a.glb"
    assert torchlip_main(["animate", "--trajectory", str(traj), "--out", str(glb)]) == 0
    capsys.readouterr()
    before = everything(tmp_path)
    assert torchlip_main(["view", str(glb), "--out", str(blocked / "a.html")]) == 2
    assert one_line(capsys.readouterr().err) == f"torchlip: {blocked}: cannot write (it is a file, not a folder)"
    disk_full()
    assert torchlip_main(["view", str(glb)]) == 2
    assert one_line(capsys.readouterr().err) == f"torchlip: {tmp_path}: cannot write (no space left on device)"
    assert everything(tmp_path) == before
    # a missing animation is still its own error, not an output one
    assert torchlip_main(["view", str(tmp_path / "none.glb")]) == 2
    assert "none.glb: animation file not found" in capsys.readouterr().err


# --- evaluate.py -------------------------------------------------------------------------------------------


def test_evaluate_report_into_a_file_fails_before_the_evaluation(tmp_path, blocked, capsys):
    # the model does not exist: the output is checked first, so its error is the one reported
    assert evaluate_main(["--model", str(tmp_path / "none"), "--out", str(blocked / "report")]) == 2
    assert one_line(capsys.readouterr().err) == \
        f"evaluate.py: {blocked}/report: cannot write ({blocked} is a file, not a folder)"
    assert evaluate_main(["--model", str(tmp_path / "none"), "--out", str(blocked)]) == 2
    assert one_line(capsys.readouterr().err) == f"evaluate.py: {blocked}: cannot write (it is a file, not a folder)"
    assert everything(tmp_path) == ["notes.txt"]


def test_evaluate_report_on_a_full_disk_leaves_nothing(tmp_path, feature_cache, references, disk_full, capsys):
    model = make_model(tmp_path / "replay", feature_cache)
    before = everything(tmp_path)
    disk_full()
    assert evaluate_main(["--model", str(model), "--out", str(tmp_path / "report"), "--no-progress",
                          "--figures", "0"]) == 2
    assert one_line(capsys.readouterr().err) == \
        f"evaluate.py: {tmp_path}/report: cannot write (no space left on device)"
    assert everything(tmp_path) == before  # no report, no temporary folder


def test_evaluate_compare_and_ab_results_outputs(tmp_path, blocked, disk_full, capsys):
    from fixture_models import pair

    p = [pair("a", [10, 40], [10, 40])]
    write_report(tmp_path / "rep", evaluate_pairs(p), p, {"name": "m", "kind": "hmm"})
    before = everything(tmp_path)
    assert evaluate_main(["--compare", str(tmp_path / "rep"), "--out", str(blocked / "cmp.md")]) == 2
    assert one_line(capsys.readouterr().err) == f"evaluate.py: {blocked}: cannot write (it is a file, not a folder)"
    assert evaluate_main(["--ab-results", str(tmp_path / "answers.json"), "--out", str(blocked / "r.json")]) == 2
    assert one_line(capsys.readouterr().err) == f"evaluate.py: {blocked}: cannot write (it is a file, not a folder)"
    assert evaluate_main(["--ab-kit", str(blocked / "kit"), "--models", str(tmp_path / "x"), "--original"]) == 2
    assert one_line(capsys.readouterr().err) == \
        f"evaluate.py: {blocked}/kit: cannot write ({blocked} is a file, not a folder)"
    disk_full()
    assert evaluate_main(["--compare", str(tmp_path / "rep"), "--out", str(tmp_path / "cmp.md")]) == 2
    assert capsys.readouterr().err.strip() == f"evaluate.py: {tmp_path}: cannot write (no space left on device)"
    assert everything(tmp_path) == before


@pytest.mark.slow
def test_evaluate_subprocess_exit_status_and_one_line(tmp_path, blocked):
    r = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--model", str(tmp_path / "none"),
                        "--out", str(blocked / "rep")], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    assert one_line(r.stderr) == f"evaluate.py: {blocked}/rep: cannot write ({blocked} is a file, not a folder)"


def test_train_py_with_an_unwritable_out_is_one_line(blocked, tmp_path, capsys):
    from torchlip.training import main as train_main

    assert train_main(["--config", "neural", "--out", str(blocked / "model"), "--quiet"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith(f"train.py: {blocked}") and "cannot write" in line
    assert everything(tmp_path) == ["notes.txt"]
