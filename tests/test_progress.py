"""torchlip.progress: a tqdm bar when stderr is a terminal, a few plain lines when it is a file (no carriage
returns in a log), nothing when disabled; and evaluate.py's progress through it."""

import io
import re
import sys

import pytest

from torchlip.progress import Progress, is_terminal, progress


class Clock:
    """A clock that moves only when told to."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_file_gets_a_few_plain_lines_and_a_last_one():
    clock, lines = Clock(), []
    bar = Progress(range(100), desc="evaluate", unit="utt", log=lines.append, interval=5.0, clock=clock)
    for _ in bar:
        clock.t += 1.0  # 1 s per item: a line per further 10 % (10 s apart, more than 5 s)
    assert lines[0] == "evaluate: 10/100 utt (10 %), 10 s"
    assert len(lines) == 10 and lines[-2] == "evaluate: 90/100 utt (90 %), 90 s"
    assert lines[-1] == "evaluate: 100/100 utt (100 %) in 100 s"


def test_plain_lines_are_at_most_one_per_interval():
    clock, lines = Clock(), []
    bar = Progress(total=1000, desc="render", unit="clip", log=lines.append, interval=30.0, clock=clock)
    for _ in range(1000):
        clock.t += 0.02  # 20 s in all: never 30 s between lines
        bar.update()
    bar.close()
    bar.close()  # once only
    assert lines == ["render: 1000/1000 clip (100 %) in 20 s"]
    clock.t, lines[:] = 0.0, []
    bar = Progress(desc="epoch", unit="batch", log=lines.append, interval=30.0, clock=clock)  # no total
    for _ in range(100):
        clock.t += 1.0
        bar.set_postfix(loss="0.5")
        bar.update()
    bar.close()
    assert lines == ["epoch: 30 batch, 30 s, loss=0.5", "epoch: 60 batch, 60 s, loss=0.5",
                     "epoch: 90 batch, 90 s, loss=0.5", "epoch: 100 batch in 100 s, loss=0.5"]


def test_without_leave_a_short_loop_writes_nothing():
    clock, lines = Clock(), []
    for _ in Progress(range(5), log=lines.append, leave=False, clock=clock):
        pass
    assert lines == []
    bar = Progress(range(3), desc="slow", log=lines.append, leave=False, interval=1.0, clock=clock)
    for _ in bar:
        clock.t += 2.0
    assert lines == ["slow: 1/3 it (33 %), 2.0 s", "slow: 2/3 it (67 %), 4.0 s", "slow: 3/3 it (100 %) in 6.0 s"]


def test_stderr_a_file_gets_lines_not_bars(capsys):
    assert not is_terminal()  # captured: not a terminal
    assert list(progress(range(50), desc="evaluate", unit="utt")) == list(range(50))
    err = capsys.readouterr().err
    assert "\r" not in err and re.fullmatch(r"evaluate: 50/50 utt \(100 %\) in \d+\.\d s\n", err), err


def test_stderr_a_terminal_gets_the_tqdm_bar(monkeypatch):
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    lines = []
    assert is_terminal()
    bar = progress(range(20), desc="evaluate", unit="utt", log=lines.append)
    assert not bar.plain
    assert list(bar) == list(range(20))
    out = term.getvalue()
    assert "\r" in out and "evaluate" in out and "20/20" in out and lines == []


def test_disabled_shows_nothing(capsys, monkeypatch):
    assert list(progress(range(5), enabled=False)) == list(range(5))
    assert capsys.readouterr().err == ""
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    bar = progress(total=3, enabled=False)
    bar.update(3)
    bar.close()
    assert term.getvalue() == ""


def test_nothing_to_iterate_is_a_clear_error():
    with pytest.raises(TypeError, match="nothing to iterate"):
        list(Progress(total=3))


# --- evaluate.py's progress in a log file ----------------------------------------------------------------------


def test_evaluate_into_a_log_file_writes_no_bars(tmp_path, feature_cache, references, monkeypatch):
    from fixture_models import make_model
    from torchlip.evaluation.cli import main

    model = make_model(tmp_path / "replay", feature_cache)
    log = tmp_path / "log"
    with open(log, "w") as f:  # python evaluate.py ... 2> log
        monkeypatch.setattr(sys, "stderr", f)
        rc = main(["--model", str(model), "--out", str(tmp_path / "rep"), "--figures", "0"])
        monkeypatch.undo()
    text = log.read_text()
    assert rc == 0, text
    assert "\r" not in text
    assert re.fullmatch(r"evaluate: 3/3 utt \(100 %\) in \d+(\.\d)? s\n", text), text
