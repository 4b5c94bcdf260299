"""The perceptual A/B test: trial lists, the analysis of answers (positive scores, Wilson intervals,
consistency), the test page, and a tiny rendered kit (loaded in headless Chromium where installed)."""

import itertools
import json
import re
import sys
from collections import Counter

import pytest

from torchlip.evaluation import EvaluationError
from torchlip.evaluation.abkit import (ANSWERS_FORMAT, ab_results, choose_inputs, kit_page, read_answers, read_kit,
                                       results_markdown, trial_list)
from torchlip.evaluation.cli import main

from fixture_models import REPO, make_model  # registers the replaying test model kind

CODES = ["c1", "c2", "c3"]
INPUTS = [f"u{i}" for i in range(6)]


# --- trial lists ---------------------------------------------------------------------------------------------


def test_every_ordered_pair_once_per_input():
    trials = trial_list(CODES, INPUTS, seed=7)
    assert len(trials) == 36  # 3 conditions, 6 inputs: 6 ordered pairs per input
    assert [t["trial"] for t in trials] == list(range(1, 37))
    assert Counter((t["input"], t["left"], t["right"]) for t in trials) == Counter(
        {(u, a, b): 1 for u in INPUTS for a, b in itertools.permutations(CODES, 2)})
    # so each unordered pair is shown twice per input, once in each order
    unordered = Counter((t["input"], frozenset((t["left"], t["right"]))) for t in trials)
    assert set(unordered.values()) == {2} and len(unordered) == 18
    assert all(t["left"] != t["right"] for t in trials)
    # each condition on the left as often as on the right
    assert Counter(t["left"] for t in trials) == Counter(t["right"] for t in trials) == {c: 12 for c in CODES}
    assert len(trial_list(["a", "b"], ["x", "y"], 0)) == 4


def test_trial_order_is_randomised_by_the_seed_and_deterministic():
    key = lambda ts: [(t["input"], t["left"], t["right"]) for t in ts]
    a, b, c = trial_list(CODES, INPUTS, 1), trial_list(CODES, INPUTS, 1), trial_list(CODES, INPUTS, 2)
    assert key(a) == key(b) and key(a) != key(c)
    unshuffled = [(u, x, y) for u in INPUTS for x, y in itertools.permutations(CODES, 2)]
    assert key(a) != unshuffled and sorted(key(a)) == sorted(unshuffled)
    ids = [f"vtl{i:04d}" for i in range(130, 150)]
    assert choose_inputs(ids, 4, 3) == choose_inputs(list(reversed(ids)), 4, 3)
    assert choose_inputs(ids, 4, 3) != choose_inputs(ids, 4, 4)
    assert set(choose_inputs(ids, 4, 3)) <= set(ids) and choose_inputs(ids, 4, 3) == sorted(choose_inputs(ids, 4, 3))
    with pytest.raises(EvaluationError, match="only 20 test utterances"):
        choose_inputs(ids, 21, 0)
    with pytest.raises(EvaluationError, match="at least two conditions"):
        from torchlip.evaluation.abkit import condition_codes
        condition_codes(1)


# --- the analysis --------------------------------------------------------------------------------------------


def answers_for(trials, prefer, kit_id="k", participant="p"):
    """Answers choosing the side that ``prefer(trial)`` names (a condition code)."""
    out = []
    for t in trials:
        want = prefer(t)
        out.append({"trial": t["trial"], "input": t["input"], "left": t["left"], "right": t["right"],
                    "choice": "left" if t["left"] == want else "right"})
    return {"format": ANSWERS_FORMAT, "version": 1, "kit_id": kit_id, "participant": participant, "answers": out}


def test_positive_scores_with_wilson_intervals_and_consistency():
    trials = trial_list(CODES, INPUTS[:2], seed=0)  # 12 trials; each condition is in 8
    rank = {"c3": 0, "c1": 1, "c2": 2}  # c3 > c1 > c2 always

    def prefer(t):
        return min(t["left"], t["right"], key=rank.get)

    res = ab_results([answers_for(trials, prefer)])
    c = res["conditions"]
    assert [(k, v["preferred"], v["trials"]) for k, v in c.items()] == [("c1", 4, 8), ("c2", 0, 8), ("c3", 8, 8)]
    assert c["c1"]["percent"] == 50.0 and c["c3"]["percent"] == 100.0 and c["c2"]["percent"] == 0.0
    # Wilson, k = 4, n = 8, z = 1.959964: centre 0.5, half = 1.959964 / 1.480182 * sqrt(1/32 + 3.841459/256)
    # = 1.324137 * 0.215072 = 0.284784
    assert (c["c1"]["ci_low"], c["c1"]["ci_high"]) == pytest.approx((21.5216, 78.4784), abs=1e-3)
    # k = 0, n = 8: centre = half, high = (3.841459 / 8) / 1.480182 = 0.324408
    assert c["c2"]["ci_low"] == 0.0 and c["c2"]["ci_high"] == pytest.approx(32.4408, abs=1e-3)
    assert c["c3"]["ci_high"] == 100.0 and c["c3"]["ci_low"] == pytest.approx(100 - 32.4408, abs=1e-3)
    assert res["repeated_pairs"] == 6 and res["consistent_pairs"] == 6 and res["consistency"] == 100.0
    assert {(p["a"], p["b"]): (p["a_preferred"], p["b_preferred"]) for p in res["pairs"]} == {
        ("c1", "c2"): (4, 0), ("c1", "c3"): (0, 4), ("c2", "c3"): (0, 4)}
    # a participant who always picks the left video: every repeated pair answered inconsistently
    lefty = ab_results([answers_for(trials, lambda t: t["left"])])
    assert lefty["consistency"] == 0.0 and lefty["repeated_pairs"] == 6
    assert all(v["percent"] == 50.0 for v in lefty["conditions"].values())
    # two answer files pool; repeated pairs stay within one file
    both = ab_results([answers_for(trials, prefer, participant="a"), answers_for(trials, lambda t: t["left"], participant="b")])
    assert both["n_answers"] == 24 and both["repeated_pairs"] == 12 and both["consistency"] == 50.0
    assert both["conditions"]["c3"]["preferred"] == 8 + 4  # the lefty picks c3 in the 4 of 8 trials with c3 on the left
    assert both["conditions"]["c3"]["trials"] == 16
    md = results_markdown(res)
    assert "| c3 | 8 | 8 | 100.0 |" in md and "6 of 6 repeated pairs" in md


def test_answers_are_checked_against_the_kit(tmp_path):
    trials = trial_list(["c1", "c2"], ["x"], 0)
    kit = {"kit_id": "K", "trials": trials, "conditions": {"c1": {"name": "hmm"}, "c2": {"name": "original"}}}
    ans = answers_for(trials, lambda t: "c2", kit_id="K")
    res = ab_results([ans], kit)
    assert res["conditions"]["c2"]["name"] == "original" and res["conditions"]["c2"]["percent"] == 100.0
    assert "| original (c2) | 2 | 2 | 100.0 |" in results_markdown(res)
    with pytest.raises(EvaluationError, match="not to this kit"):
        ab_results([answers_for(trials, lambda t: "c2", kit_id="other")], kit)
    wrong = answers_for(trials, lambda t: "c2", kit_id="K")
    wrong["answers"][0]["input"] = "y"
    with pytest.raises(EvaluationError, match="does not match the kit"):
        ab_results([wrong], kit)
    f = tmp_path / "answers.json"
    bad = answers_for(trials, lambda t: "c1")
    bad["answers"][1]["choice"] = "both"
    f.write_text(json.dumps(bad))
    with pytest.raises(EvaluationError, match="answers.json: answer 1: choice 'both'"):
        read_answers(f)
    twice = answers_for(trials, lambda t: "c1")
    twice["answers"][1]["trial"] = twice["answers"][0]["trial"]
    f.write_text(json.dumps(twice))
    with pytest.raises(EvaluationError, match="answered twice"):
        read_answers(f)
    f.write_text("{}")
    with pytest.raises(EvaluationError, match="not an answers file"):
        read_answers(f)
    with pytest.raises(EvaluationError, match="no answers"):
        ab_results([{"answers": []}])


# --- the page ------------------------------------------------------------------------------------------------


def test_page_is_self_contained_and_references_every_video():
    trials = trial_list(CODES, ["a", "b"], 0)
    videos = {u: {c: f"videos/{u}_{c}.mp4" for c in CODES} for u in ("a", "b")}
    page = kit_page("KID", trials, videos, title="T </script>")
    payload = json.loads(re.search(r"const KIT = (\{.*?\});\n", page).group(1))
    assert payload == {"kit_id": "KID", "trials": trials, "videos": videos}
    assert all(v in page for vs in videos.values() for v in vs.values())
    assert "T &lt;/script&gt;" in page and page.count("</script>") == 1
    assert not re.search(r"(src|href)=\"(https?:)?//", page)  # nothing from the network
    assert ANSWERS_FORMAT in page and 'download="answers.json"' in page
    assert "There are 12 trials" in page


# --- a rendered kit ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kit_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("abkit")
    cache = tmp / "cache"
    ids = ["vtl0130", "vtl0131", "vtl0140"]
    a = make_model(tmp / "models" / "replay", cache, test_ids=ids)
    b = make_model(tmp / "models" / "late", cache, shift=4, test_ids=ids)
    out = tmp / "kit"
    stderr = sys.stderr
    with open(tmp / "log", "w") as log:  # stderr a file, as in python evaluate.py --ab-kit ... 2> log
        sys.stderr = log
        try:
            rc = main(["--ab-kit", str(out), "--models", str(a), str(b), "--original", "--inputs", "2", "--seed", "5",
                       "--fps", "12", "--size", "96x80"])
        finally:
            sys.stderr = stderr
    assert rc == 0
    return out


@pytest.mark.slow
def test_kit_progress_in_a_log_file_is_plain_lines(kit_dir):
    text = (kit_dir.parent / "log").read_text()
    assert "\r" not in text  # no redrawn bars
    # a slow render (a loaded machine) also logs its progress every 30 s, one plain line each, before the last
    assert re.fullmatch(r"(render: [1-5]/6 clip \(\d+ %\), \d+(\.\d)? s\n)*render: 6/6 clip \(100 %\) in \d+(\.\d)? s\n",
                        text), text


@pytest.mark.slow
def test_kit_files(kit_dir):
    kit = read_kit(kit_dir)
    assert {c: v["name"] for c, v in kit["conditions"].items()} == {"c1": "replay", "c2": "late", "c3": "original"}
    assert len(kit["inputs"]) == 2 and len(kit["trials"]) == 12
    import csv

    rows = list(csv.DictReader((kit_dir / "trials.csv").open()))
    assert [(int(r["trial"]), r["input"], r["left"], r["right"]) for r in rows] == [
        (t["trial"], t["input"], t["left"], t["right"]) for t in kit["trials"]]
    assert {r["left_name"] for r in rows} == {"replay", "late", "original"}
    assert kit["inputs"] == choose_inputs(["vtl0130", "vtl0131", "vtl0140"], 2, 5)
    page = (kit_dir / "index.html").read_text()
    import imageio_ffmpeg

    for u in kit["inputs"]:
        for c in ("c1", "c2", "c3"):
            rel = kit["videos"][u][c]
            assert rel in page
            n, secs = imageio_ffmpeg.count_frames_and_secs(str(kit_dir / rel))
            assert n > 5 and secs > 0.5
    # the page hides the model names
    assert "replay" not in page and "late" not in page and "original" not in page
    # every clip carries the audio
    import subprocess

    probe = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i",
                            str(kit_dir / kit["videos"][kit["inputs"][0]]["c1"])], capture_output=True, text=True)
    assert "Audio: aac" in probe.stderr and "Video: h264" in probe.stderr


@pytest.mark.slow
def test_ab_results_cli(kit_dir, tmp_path, capsys):
    kit = read_kit(kit_dir)
    # prefer the original, then the replay, over the delayed replay
    rank = {"c3": 0, "c1": 1, "c2": 2}
    ans = answers_for(kit["trials"], lambda t: min(t["left"], t["right"], key=rank.get), kit_id=kit["kit_id"])
    f = tmp_path / "answers.json"
    f.write_text(json.dumps(ans))
    assert main(["--ab-results", str(f), "--kit", str(kit_dir), "--out", str(tmp_path / "res.json"),
                 "--plot", str(tmp_path / "fig6.png")]) == 0
    out = capsys.readouterr().out
    assert "| original (c3) | 8 | 8 | 100.0 |" in out and "| late (c2) | 0 | 8 | 0.0 |" in out
    res = json.loads((tmp_path / "res.json").read_text())
    assert res["consistency"] == 100.0 and res["conditions"]["c1"]["percent"] == 50.0
    from PIL import Image

    with Image.open(tmp_path / "fig6.png") as im:
        assert im.format == "PNG"
    assert main(["--ab-results", str(f)]) == 0  # without the kit: condition codes
    assert "| c3 | 8 | 8 | 100.0 |" in capsys.readouterr().out
    assert main(["--ab-results", str(tmp_path / "none.json")]) == 2
    assert "none.json: no such answers file" in capsys.readouterr().err


def test_kit_errors(tmp_path, capsys):
    assert main(["--ab-kit", str(tmp_path / "k"), "--models", str(tmp_path / "nomodel")]) == 2
    assert "two conditions" in capsys.readouterr().err
    assert main(["--ab-kit", str(tmp_path / "k"), "--models", str(tmp_path / "nomodel"), "--original"]) == 2
    assert "nomodel: no such model directory" in capsys.readouterr().err
    assert not (tmp_path / "k").exists()


# --- in a browser --------------------------------------------------------------------------------------------

from browser import needs_browser, open_page  # noqa: E402


@pytest.fixture(scope="module")
def browser(kit_dir):
    with open_page(kit_dir, "index.html", "!!(window.abTest && window.abTest.ready)", 900, 700) as dt:
        yield dt


@needs_browser
@pytest.mark.slow
def test_page_plays_pairs_and_saves_answers(browser, kit_dir):
    kit = read_kit(kit_dir)
    browser.evaluate("document.getElementById('participant').value = 'P1'")
    browser.evaluate("document.getElementById('start').click()")
    for i, t in enumerate(kit["trials"]):
        assert browser.evaluate("document.getElementById('progress').textContent") == f"Trial {i + 1} of 12"
        # both clips of the pair load (the browser decodes them: metadata with the clip's duration)
        browser.wait_for("document.getElementById('left').readyState >= 1 && "
                         "document.getElementById('right').readyState >= 1", timeout=30)
        src = browser.evaluate("[document.getElementById('left').getAttribute('src'), "
                               "document.getElementById('right').getAttribute('src')]")
        assert src == [kit["videos"][t["input"]][t["left"]], kit["videos"][t["input"]][t["right"]]]
        if i == 0:
            browser.evaluate("document.getElementById('play').click()")
            browser.wait_for("document.getElementById('left').currentTime > 0.1", timeout=30)
        side = "left" if i % 3 else "right"
        browser.evaluate(f"document.getElementById('choose-{side}').click()")
    assert browser.evaluate("document.getElementById('done').hidden") is False
    assert browser.evaluate("document.getElementById('download').href").startswith("blob:")
    saved = json.loads(browser.evaluate("window.abTest.answersJSON()"))
    assert saved["kit_id"] == kit["kit_id"] and saved["participant"] == "P1" and len(saved["answers"]) == 12
    assert saved["answers"][0]["plays"] == 1 and saved["answers"][1]["plays"] == 0
    assert [a["choice"] for a in saved["answers"]] == ["left" if i % 3 else "right" for i in range(12)]
    saved["_path"] = "browser"
    res = ab_results([saved], kit)
    assert res["n_answers"] == 12 and sum(v["preferred"] for v in res["conditions"].values()) == 12
    assert browser.errors() == []


# --- a kit of real trained models (the tiny HMM and neural fixtures of conftest) ---------------------------


@pytest.mark.slow
def test_kit_of_trained_models_from_the_command_line(hmm_model, neural_model, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "kit"
    r = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--ab-kit", str(out), "--models", str(hmm_model),
                        str(neural_model), "--original", "--inputs", "2", "--fps", "10", "--size", "64x56",
                        "--no-progress"], capture_output=True, text=True, cwd=tmp_path, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "3 conditions, 2 inputs, 12 trials" in r.stdout
    kit = read_kit(out)
    assert [v["name"] for v in kit["conditions"].values()] == ["tiny-hmm", "tiny-neural", "original"]
    assert kit["inputs"] == ["vtl0140", "vtl0141"]  # the models' test split
    assert sorted(p.name for p in (out / "videos").iterdir()) == sorted(
        f"{u}_{c}.mp4" for u in kit["inputs"] for c in ("c1", "c2", "c3"))
    assert sorted(p.name for p in out.iterdir()) == ["index.html", "kit.json", "trials.csv", "videos"]
