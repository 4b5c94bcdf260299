"""Batch animation (torchlip.animation.batch, torchlip animate --audio-dir): every file once, the manifest, a bad
file reported while the rest go on, --resume, --shard's deterministic split, -j workers."""

import json
import os
from pathlib import Path

import pytest
import soundfile as sf

from torchlip.animation.batch import (BatchError, find_audio, parse_shard, plan, read_manifest, run_batch, shard,
                                      summary)
from torchlip.cli import main


def make_tree(root: Path, names) -> None:
    for n in names:
        p = root / n
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")


def fake_animate(args):
    """Stands in for the single-file command: fails on files named bad*, else writes the output and says so."""
    if Path(args.audio).name.startswith("bad"):
        raise ValueError(f"{args.audio}: cannot read audio")
    Path(args.out).write_text(f"{os.getpid()} {args.audio} {args.text}\n")
    print(f"wrote {args.out}")


class Args:
    def __init__(self, job):
        self.audio, self.out, self.text = job.audio, job.out, job.text


def test_plan_finds_every_audio_file_once_sorted_with_transcripts(tmp_path):
    make_tree(tmp_path / "in", ["b.wav", "a.flac", "sub/c.WAV", "notes.txt", "sub/d.ogg"])
    make_tree(tmp_path / "text", ["sub/c.txt"])
    assert find_audio(tmp_path / "in") == ["a.flac", "b.wav", "sub/c.WAV", "sub/d.ogg"]
    jobs = plan(tmp_path / "in", tmp_path / "out", ".json", tmp_path / "text")
    assert [j.rel for j in jobs] == ["a.flac", "b.wav", "sub/c.WAV", "sub/d.ogg"]
    assert jobs[2].out == str(tmp_path / "out" / "sub" / "c.json") and jobs[2].text == str(tmp_path / "text/sub/c.txt")
    assert jobs[0].text is None
    with pytest.raises(BatchError, match="no audio files"):
        plan(tmp_path / "text", tmp_path / "out", ".json")
    with pytest.raises(BatchError, match="not found"):
        find_audio(tmp_path / "missing")


def test_shards_split_deterministically_disjoint_and_complete():
    files = [f"f{i:03d}.wav" for i in range(103)]
    parts = [shard(files, k, 4) for k in range(4)]
    assert sorted(sum(parts, [])) == files and sum(len(p) for p in parts) == 103
    assert {len(p) for p in parts} == {25, 26} and parts == [shard(files, k, 4) for k in range(4)]
    assert parse_shard("3/4") == (3, 4) and parse_shard(None) == (0, 1)
    for bad in ("4/4", "-1/4", "1", "a/b", "1/0"):
        with pytest.raises(BatchError, match="--shard"):
            parse_shard(bad)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_bad_file_is_reported_the_rest_go_on_and_resume_skips_done(tmp_path, capsys, workers):
    names = [f"clip{i}.wav" for i in range(6)] + ["bad.wav"]
    make_tree(tmp_path / "in", names)
    jobs = plan(tmp_path / "in", tmp_path / "out", ".txt")
    res = run_batch(jobs, fake_animate, Args, tmp_path / "out", workers=workers)
    assert (res["done"], res["failed"], res["skipped"]) == (6, 1, 0)
    assert capsys.readouterr().err.strip() == f"torchlip animate: {tmp_path / 'in' / 'bad.wav'}: cannot read audio"
    lines = (tmp_path / "out" / "manifest.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    assert sorted(r["audio"] for r in recs) == sorted(names)  # every file once
    assert {r["audio"]: r["status"] for r in recs}["bad.wav"] == "failed"
    assert all(r["message"] == f"wrote {r['out']}" for r in recs if r["status"] == "done")
    pids = {Path(r["out"]).read_text().split()[0] for r in recs if r["status"] == "done"}
    # -j 1 animates in this process; -j 2 in (up to) two worker processes
    assert pids == {str(os.getpid())} if workers == 1 else (str(os.getpid()) not in pids and len(pids) <= 2)
    # a crash leaves at most a torn last line; --resume reads past it, redoes the failed file and one lost output
    with open(tmp_path / "out" / "manifest.jsonl", "a") as f:
        f.write('{"audio": "clip0.wav", "sta')
    os.remove(tmp_path / "out" / "clip3.txt")
    again = run_batch(jobs, fake_animate, Args, tmp_path / "out", workers=workers, resume=True)
    assert (again["done"], again["failed"], again["skipped"]) == (1, 1, 5)
    assert "1 failed" in summary(again, len(jobs), "out") and "5 already done" in summary(again, len(jobs), "out")
    assert read_manifest(tmp_path / "out")["clip3.wav"]["status"] == "done"
    # without --resume everything is done again and the manifest starts afresh
    fresh = run_batch(jobs, fake_animate, Args, tmp_path / "out", workers=workers)
    assert fresh["done"] == 6 and len((tmp_path / "out" / "manifest.jsonl").read_text().splitlines()) == 7


def test_shards_write_their_own_manifests(tmp_path):
    make_tree(tmp_path / "in", [f"c{i}.wav" for i in range(5)])
    for k in range(2):
        run_batch(plan(tmp_path / "in", tmp_path / "out", ".txt", k=k, n=2), fake_animate, Args, tmp_path / "out", k=k, n=2)
    assert sorted(p.name for p in (tmp_path / "out").glob("manifest*")) == ["manifest-0-of-2.jsonl", "manifest-1-of-2.jsonl"]
    recs = read_manifest(tmp_path / "out")
    assert sorted(recs) == [f"c{i}.wav" for i in range(5)] and all(r["status"] == "done" for r in recs.values())


def test_cli_usage_errors(tmp_path, capsys):
    make_tree(tmp_path / "in", ["a.wav"])
    assert main(["animate", "--audio-dir", str(tmp_path / "in"), "--out-dir", str(tmp_path / "o")]) == 2
    assert "--format" in capsys.readouterr().err
    assert main(["animate", "--audio-dir", str(tmp_path / "in"), "--out-dir", str(tmp_path / "o"), "--format",
                 "arkit-json", "--shard", "2/2"]) == 2
    assert "--shard" in capsys.readouterr().err
    assert main(["animate", "--audio-dir", str(tmp_path / "in"), "--out-dir", str(tmp_path / "o"), "--format",
                 "arkit-json", "--model", str(tmp_path / "none")]) == 2
    assert "no trained model" in capsys.readouterr().err and not (tmp_path / "o").exists()
    assert main(["animate", "--format", "arkit-json"]) == 2
    assert "--out is required" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_batch_with_a_model(hmm_model, tmp_path, capsys):
    from torchlip.corpus import open_corpus

    corpus = open_corpus("demo")
    (tmp_path / "in" / "sub").mkdir(parents=True)
    for i, u in enumerate(["vtl0130", "vtl0131", "vtl0140"]):
        a = corpus[u].load_audio()
        sf.write(tmp_path / "in" / ("sub" if i == 2 else "") / f"{u}.wav", a.waveform[0].numpy(), a.sample_rate)
    (tmp_path / "in" / "broken.wav").write_bytes(b"RIFF not really")
    args = ["animate", "--model", str(hmm_model), "--audio-dir", str(tmp_path / "in"), "--out-dir", str(tmp_path / "out"),
            "--format", "visemes-json", "-j", "2"]
    assert main(args) == 1  # one file failed: the status says so
    out = capsys.readouterr()
    assert "animated 3 of 4 files" in out.out and "1 failed" in out.out and "broken.wav" in out.err
    for rel in ("vtl0130.json", "vtl0131.json", "sub/vtl0140.json"):
        d = json.loads((tmp_path / "out" / rel).read_text())
        assert len(d["weights"][0]) == 15 and d["metadata"]["fps"] == 30
    assert main(args + ["--resume"]) == 1
    assert "3 already done" in capsys.readouterr().out
    (tmp_path / "in" / "broken.wav").unlink()
    assert main(args + ["--resume"]) == 0
    assert "animated 0 of 3 files" in capsys.readouterr().out
