"""Batch animation: every audio file of a folder animated once, with a manifest, resumable and shardable.

    torchlip animate --audio-dir DIR --out-dir OUT --format F [--text-dir T] [-j N] [--shard K/N] [--resume]

* **Files**: the audio files under ``DIR`` (recursively; :data:`AUDIO_EXTENSIONS`), sorted by their path
  relative to ``DIR``; each is written to ``OUT/<relative path>`` with the format's extension. ``--text-dir T``:
  the transcript of ``DIR/a/b.wav`` is ``T/a/b.txt`` where that file exists.
* **Workers**: ``-j N`` processes (``0``: one per CPU), forked after the model is loaded and has synthesised
  0.5 s of a synthetic vowel (what that compiles and caches, the workers inherit), so the model is read once
  and shared; each runs torch on one thread. ``-j 1`` (the default) animates in this process.
* **Shards**: ``--shard K/N`` (``0 <= K < N``) takes the files whose index in the sorted list is ``K`` modulo
  ``N`` — deterministic, disjoint, covering every file over ``K = 0 .. N-1`` and balanced in count, so array
  jobs split a corpus with one command line (Slurm ``--array=0-3`` with ``--shard $SLURM_ARRAY_TASK_ID/4``,
  Kubernetes Indexed Jobs with ``$JOB_COMPLETION_INDEX``).
* **Manifest**: ``OUT/manifest.jsonl`` (``OUT/manifest-K-of-N.jsonl`` for a shard), one JSON object per file
  as it finishes: ``{"audio", "out", "status": "done" | "failed", "error", "message", "seconds"}``. Each record
  is one ``write`` of a whole line on an ``O_APPEND`` descriptor, flushed to disk (``fsync``); a line cut short
  by a crash is ignored when the manifest is read back.
* **Resume**: ``--resume`` skips the files that a manifest in ``OUT`` records as done and whose output exists;
  failed files are tried again. Without it the manifest starts afresh.
* **Failures**: a file that cannot be animated is reported on stderr in one line and recorded as failed; the
  others go on. The command's exit status is 1 when any file failed (2 for a usage error before any work).

The per-file work is the single-file ``torchlip animate`` (:mod:`torchlip.cli`), handed in as a function.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

__all__ = ["AUDIO_EXTENSIONS", "Job", "find_audio", "parse_shard", "shard", "plan", "read_manifest", "Manifest",
           "run_batch", "summary", "manifest_name", "BatchError"]

AUDIO_EXTENSIONS = (".wav", ".flac", ".ogg", ".mp3", ".aif", ".aiff", ".au")


class BatchError(ValueError):
    """A usage error of a batch (no audio files, a bad ``--shard``): reported before any work."""


@dataclass(frozen=True)
class Job:
    """One file of a batch: its path relative to the audio folder, the absolute input, output and transcript."""

    rel: str
    audio: str
    out: str
    text: Optional[str] = None


def find_audio(root: str | os.PathLike) -> list[str]:
    """The audio files under ``root`` (recursively, by extension), as sorted POSIX paths relative to it."""
    root = Path(root)
    if not root.is_dir():
        raise BatchError(f"{root}: audio folder not found")
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                  if p.is_file() and p.suffix.lower() in AUDIO_EXTENSIONS)


def parse_shard(text: Optional[str]) -> tuple[int, int]:
    """``"K/N"`` → ``(K, N)`` with ``0 <= K < N``; ``None`` → ``(0, 1)``."""
    if text is None:
        return 0, 1
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise BatchError(f"--shard: expected K/N (e.g. 0/4), got {text!r}") from None
    if not 0 <= k < n:
        raise BatchError(f"--shard: expected 0 <= K < N, got {text!r}")
    return k, n


def shard(files: list, k: int, n: int) -> list:
    """Files ``k, k + n, k + 2n, ...`` of the sorted list."""
    return list(files[k::n])


def plan(audio_dir, out_dir, extension: str, text_dir=None, k: int = 0, n: int = 1) -> list[Job]:
    """The jobs of shard ``k`` of ``n``: every audio file under ``audio_dir`` → ``out_dir`` with ``extension``."""
    files = find_audio(audio_dir)
    if not files:
        raise BatchError(f"{audio_dir}: no audio files ({', '.join(AUDIO_EXTENSIONS)})")
    jobs = []
    for rel in shard(files, k, n):
        stem = Path(rel).with_suffix("")
        text = None
        if text_dir is not None and (Path(text_dir) / stem).with_suffix(".txt").is_file():
            text = str((Path(text_dir) / stem).with_suffix(".txt"))
        jobs.append(Job(rel, str(Path(audio_dir) / rel), str((Path(out_dir) / stem).with_suffix(extension)), text))
    return jobs


def manifest_name(k: int, n: int) -> str:
    return "manifest.jsonl" if n == 1 else f"manifest-{k}-of-{n}.jsonl"


def read_manifest(out_dir: str | os.PathLike) -> dict:
    """``{audio (relative path): last record}`` over every ``manifest*.jsonl`` in ``out_dir`` (torn lines ignored)."""
    records = {}
    for path in sorted(Path(out_dir).glob("manifest*.jsonl")):
        for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(r, dict) and isinstance(r.get("audio"), str):
                records[r["audio"]] = r
    return records


class Manifest:
    """Append-only JSON-lines manifest: one ``os.write`` of a whole line per record, then ``fsync``."""

    def __init__(self, path: str | os.PathLike, fresh: bool):
        self.path = Path(path)
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (os.O_TRUNC if fresh else 0)
        self.fd = os.open(self.path, flags, 0o644)

    def append(self, record: dict) -> None:
        os.write(self.fd, (json.dumps(record, ensure_ascii=False) + "\n").encode("utf-8"))
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)


_WORKER: dict = {}


def _init_worker(animate_one: Callable, make_args: Callable, threads: int) -> None:
    _WORKER.update(animate_one=animate_one, make_args=make_args)
    if threads:
        import torch

        torch.set_num_threads(threads)


def _run(job: Job) -> dict:
    """Animate one file with the worker's function; never raises (a failure is a record)."""
    t0 = time.perf_counter()
    out = io.StringIO()
    try:
        Path(job.out).parent.mkdir(parents=True, exist_ok=True)
        with contextlib.redirect_stdout(out):
            _WORKER["animate_one"](_WORKER["make_args"](job))
        status, error = "done", ""
    except Exception as e:  # noqa: BLE001 - one bad file is reported and the batch goes on
        status, error = "failed", str(e) or type(e).__name__
    return {"audio": job.rel, "out": job.out, "status": status, "error": error,
            "message": out.getvalue().strip(), "seconds": round(time.perf_counter() - t0, 4)}


def run_batch(jobs: list[Job], animate_one: Callable, make_args: Callable, out_dir, *, workers: int = 1,
              resume: bool = False, k: int = 0, n: int = 1, log: Callable = print) -> dict:
    """Animate ``jobs`` (``animate_one(make_args(job))`` per file) into ``out_dir`` with the manifest of shard
    ``k`` of ``n``; returns ``{"done", "failed", "skipped", "seconds", "manifest"}`` (counts, wall time, path)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    todo = jobs
    if resume:
        prior = read_manifest(out_dir)
        todo = [j for j in jobs if not (prior.get(j.rel, {}).get("status") == "done" and Path(j.out).is_file())]
    manifest = Manifest(out_dir / manifest_name(k, n), fresh=not resume)
    counts = {"done": 0, "failed": 0}
    t0 = time.perf_counter()

    def record(r):
        manifest.append(r)
        counts[r["status"]] += 1
        if r["status"] == "failed":
            where = "" if r["audio"] in r["error"] else f"{r['audio']}: "
            print(f"torchlip animate: {where}{r['error']}", file=sys.stderr)

    try:
        workers = workers or os.cpu_count() or 1
        if workers == 1 or len(todo) <= 1:
            _init_worker(animate_one, make_args, 0)
            for job in todo:
                record(_run(job))
        else:
            import multiprocessing as mp

            rest = todo
            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            with ctx.Pool(min(workers, len(rest)), _init_worker, (animate_one, make_args, 1)) as pool:
                for r in pool.imap_unordered(_run, rest, chunksize=max(1, min(16, len(rest) // (8 * workers)))):
                    record(r)
    finally:
        manifest.close()
    return {**counts, "skipped": len(jobs) - len(todo), "seconds": time.perf_counter() - t0,
            "manifest": str(manifest.path)}


def summary(result: dict, n_jobs: int, out_dir, shard_text: Optional[str] = None) -> str:
    """One line: what was done, what failed, where the manifest is."""
    where = f" (shard {shard_text})" if shard_text else ""
    done = result["done"]
    rate = f", {done / result['seconds']:.1f} files/s" if done and result["seconds"] > 0 else ""
    text = f"animated {done} of {n_jobs} files into {out_dir}{where}{rate}"
    if result["skipped"]:
        text += f"; {result['skipped']} already done (--resume)"
    if result["failed"]:
        text += f"; {result['failed']} failed (see {result['manifest']})"
    return text

