"""Every kind trains under torchrun: two processes on loopback (and two one-process "nodes" through the c10d
rendezvous) give the model of one process; a killed process stops the job with one line and ``--resume``
ends with the model of an uninterrupted run; a process that cannot reach the others fails in time, naming
the address.

The sharded maths (k-means++ draws, Lloyd, EM, PCA, the MGE refinement) is first checked in one process with
two threads standing for two processes (a ``reduce`` hook that sums over the threads)."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from torchlip import distributed as TD
from torchlip.joint import functional as JF

from fixture_models import REPO, TINY_HMM, TINY_JOINT

F64 = torch.float64
TORCHRUN = [sys.executable, "-m", "torch.distributed.run"]


# --- the sharded maths, two threads standing for two processes ---------------------------------------------


class ThreadReduce:
    """A ``reduce`` hook per thread that sums the threads' tensors (in thread order: deterministic)."""

    def __init__(self, parts: int):
        self.parts = parts
        self.barrier = threading.Barrier(parts)
        self.slots = [None] * parts

    def hook(self, part: int):
        def reduce(tensors):
            ts = list(tensors)
            self.slots[part] = torch.cat([t.reshape(-1).to(F64) for t in ts]) if ts else torch.zeros(0, dtype=F64)
            self.barrier.wait()
            total = self.slots[0].clone()
            for s in self.slots[1:]:
                total += s
            self.barrier.wait()
            i = 0
            for t in ts:
                t.copy_(total[i: i + t.numel()].reshape(t.shape).to(t.dtype))
                i += t.numel()
        return reduce


def run_parts(parts: int, fn):
    """``[fn(part, reduce) for part in range(parts)]``, each part in its own thread."""
    red = ThreadReduce(parts)
    out, errors = [None] * parts, []

    def work(p):
        try:
            out[p] = fn(p, red.hook(p))
        except BaseException as e:  # noqa: BLE001 - re-raised below
            errors.append(e)
            red.barrier.abort()

    threads = [threading.Thread(target=work, args=(p,)) for p in range(parts)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return out


def _blobs(n=600, seed=0):
    g = torch.Generator().manual_seed(seed)
    centres = torch.randn(5, 4, generator=g, dtype=F64) * 4
    x = centres[torch.randint(5, (n,), generator=g)] + torch.randn(n, 4, generator=g, dtype=F64)
    return x


@pytest.mark.parametrize("parts", [2, 3])
def test_sharded_kmeans_seeds_are_the_rows_one_process_draws(parts):
    x = _blobs()
    cuts = [0, 150, 420, 600] if parts == 3 else [0, 333, 600]
    ref = JF.kmeans_plus_plus(x, 6, torch.Generator().manual_seed(4))

    def seeds(p, reduce):
        shard = JF.Shard(p, parts, cuts[p], x.shape[0])
        return JF.kmeans_plus_plus(x[cuts[p]: cuts[p + 1]], 6, torch.Generator().manual_seed(4), shard=shard,
                                   reduce=reduce)

    for got in run_parts(parts, seeds):
        assert torch.equal(got, ref)  # the same rows, exactly: torch.multinomial's own draw


def test_sharded_gmm_is_the_one_process_gmm_to_rounding():
    x = _blobs(800, seed=1)
    ref = JF.fit_gmm(x, 4, iterations=30, tolerance=0.0, seed=2)
    cuts = [0, 290, 800]

    def fit(p, reduce):
        return JF.fit_gmm(x[cuts[p]: cuts[p + 1]], 4, iterations=30, tolerance=0.0, seed=2,
                          shard=JF.Shard(p, 2, cuts[p], 800), reduce=reduce)

    for em in run_parts(2, fit):
        assert em.iterations == ref.iterations
        torch.testing.assert_close(torch.tensor(em.history), torch.tensor(ref.history), rtol=1e-12, atol=0)
        for a, b in zip(em.gmm, ref.gmm):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)
    with pytest.raises(ValueError, match="give both"):
        JF.fit_gmm(x, 4, shard=JF.Shard(0, 1, 0, 800))


def test_sharded_pca_and_moments_are_the_one_process_ones():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(500, 12, generator=g, dtype=F64) @ torch.randn(12, 12, generator=g, dtype=F64) + 3.0
    mean, comp, scale = JF.fit_pca(x, 5)
    cuts = [0, 123, 500]
    got = run_parts(2, lambda p, r: (JF.sharded_pca(x[cuts[p]: cuts[p + 1]], 5, r),
                                     JF.sharded_moments(x[cuts[p]: cuts[p + 1]], r)))
    for (m, c, s), (mm, sd, n) in got:
        torch.testing.assert_close(m, mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(c, comp, rtol=1e-8, atol=1e-10)  # eigh of the scatter = SVD of the data
        torch.testing.assert_close(s, scale, rtol=1e-10, atol=0)
        torch.testing.assert_close(sd, x.std(0, unbiased=False), rtol=1e-12, atol=0)
        assert n == 500 and torch.allclose(mm, mean, rtol=1e-12)


def test_sharded_mge_refinement_takes_the_one_process_steps():
    from torchlip.joint.refine import refine_conditional
    from torchlip.windows import DELTA_WINDOWS

    g = torch.Generator().manual_seed(3)
    x = _blobs(400, seed=3)
    y = torch.cat([x[:, :2] * 0.5, 0.1 * x[:, 2:]], 1) + 0.1 * torch.randn(400, 4, generator=g, dtype=F64)
    y = torch.cat([y, 0.05 * torch.randn(400, 2, generator=g, dtype=F64)], 1)  # 2 statics x 3 windows
    cond = JF.condition(JF.fit_gmm(torch.cat([x, y], 1), 3, iterations=10, seed=0).gmm, 4)
    lengths = [60, 80, 50, 90, 120]
    zs = list(torch.split(x, lengths))
    post = [torch.softmax(torch.randn(T, 3, generator=g, dtype=F64), -1) for T in lengths]
    ys = [t[:, :2] for t in torch.split(y, lengths)]
    valid = [torch.rand(T, generator=g) < 0.8 for T in lengths]
    ref = refine_conditional(cond, zs, post, ys, valid, DELTA_WINDOWS, epochs=4, lr=0.05)
    share = [[0, 1], [2, 3, 4]]

    def refine(p, reduce):
        pick = lambda xs: [xs[i] for i in share[p]]  # noqa: E731
        return refine_conditional(cond, pick(zs), pick(post), pick(ys), pick(valid), DELTA_WINDOWS, epochs=4,
                                  lr=0.05, reduce=reduce)

    assert ref.history[-1] < ref.history[0]
    for got in run_parts(2, refine):
        torch.testing.assert_close(torch.tensor(got.history), torch.tensor(ref.history), rtol=1e-10, atol=0)
        torch.testing.assert_close(got.conditional.regression, ref.conditional.regression, rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(got.conditional.y_means, ref.conditional.y_means, rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(got.conditional.covariances, ref.conditional.covariances, rtol=1e-9, atol=1e-11)


def test_blocks_are_contiguous_balanced_and_cover_the_list():
    sizes = [5, 1, 1, 1, 9, 2, 2, 3]
    for parts in (1, 2, 3, 8):
        blocks = [TD.block(sizes, k, parts) for k in range(parts)]
        assert [i for b in blocks for i in b] == list(range(len(sizes)))  # in order, each index once
        assert all(len(b) >= 1 for b in blocks)
    totals = [sum(sizes[i] for i in TD.block(sizes, k, 2)) for k in range(2)]
    assert totals == [8, 16] or abs(totals[0] - totals[1]) <= max(sizes)
    assert [list(TD.block([1], k, 2)) for k in range(2)] == [[], [0]]


def test_a_batch_is_dealt_out_with_weights_that_restore_the_batch_gradient():
    from torchlip.nn.train import _deal

    batch = [{"id": i, "valid": torch.tensor([True] * n + [False])} for i, n in enumerate([3, 5, 2])]
    shares = [_deal(batch, p, 2) for p in range(2)]
    assert [[it["id"] for it in m] for m, _ in shares] == [[0, 2], [1]]
    assert [w for _, w in shares] == pytest.approx([2 * 5 / 10, 2 * 5 / 10])  # DDP averages: sum / 2 = 1
    mine, w = _deal(batch[:1], 1, 2)  # a process left without an utterance adds nothing
    assert w == 0.0 and [it["id"] for it in mine] == [0]


def test_one_process_knows_no_group():
    assert TD.world() == 1 and TD.rank() == 0 and TD.is_main() and TD.reduce_hook() is None
    assert TD.broadcast_object({"a": 1}) == {"a": 1} and TD.init_from_env() is None
    with TD.alone():
        assert TD.world() == 1 and TD.group() is None


# --- torchrun, as a user runs it ---------------------------------------------------------------------------

HEADER, JOINT = TINY_JOINT.replace("{transitions}", "ergodic").split("[joint]")  # [model], [corpus], [features]
JOINT = "[joint]" + JOINT
NEURAL = """[neural]
hidden = 8
layers = 1
epochs = {epochs}
patience = 0
batch_size = 3
dropout = 0.0
progress = false
"""
ENSEMBLE = """[ensemble]
members = ["joint", "neural"]
seeds = 1
workers = 1
distribute = "{distribute}"
"""
TINY = {"hmm": TINY_HMM, "joint": HEADER + JOINT, "neural": HEADER.replace('"joint"', '"neural"') + NEURAL,
        "ensemble": HEADER.replace('"joint"', '"ensemble"') + ENSEMBLE + JOINT + NEURAL}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", TORCHLIP_RENDEZVOUS_TIMEOUT="60")
    env.update(extra)
    return env


def _config(tmp: Path, kind: str, cache: Path, epochs=12, distribute="members") -> Path:
    toml = tmp / f"{kind}.toml"
    toml.write_text(TINY[kind].format(cache=cache, epochs=epochs, distribute=distribute))
    return toml


def _train(toml: Path, out: Path, procs: int = 1, *extra, cwd: Path, timeout=300):
    args = [str(REPO / "train.py"), "--config", str(toml), "--out", str(out), "--quiet", "--no-eval", *extra]
    cmd = [sys.executable, *args] if procs == 1 else \
        [*TORCHRUN, f"--nproc_per_node={procs}", "--master_addr=127.0.0.1", f"--master_port={_free_port()}", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, timeout=timeout, env=_env())
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def _scores(model_dir: Path) -> dict:
    from torchlip.evaluation.heldout import held_out

    s = held_out(model_dir)["summary"]
    return {k: s[k] for k in ("rmse", "correlation", "closure_score")}


def _close(a, b, rel):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _close(a[k], b[k], rel)
    else:
        assert a == pytest.approx(b, rel=rel, abs=rel), (a, b)


def _tensors(model_dir: Path) -> dict:
    from safetensors.torch import load_file

    return {str(f.relative_to(model_dir)): load_file(str(f)) for f in sorted(model_dir.rglob("*.safetensors"))}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("distributed-kinds")
    cache = tmp / "cache"
    from torchlip.config import load_config
    from torchlip.corpus.screen import screened_splits

    cfg = load_config(_config(tmp, "joint", cache))
    screened_splits(cfg, lambda m: None)  # the features once, before the runs that compare processes
    return tmp, cache


# held-out scores of 2 processes against 1: HMM and joint (float64 EM) to rounding; the neural model (float32
# gradients summed in another order, 12 epochs, no dropout) within 1e-4; the ensemble deals whole members out:
# the same model
TOLERANCE = {"hmm": 1e-9, "joint": 1e-9, "neural": 1e-4, "ensemble": 0.0}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["hmm", "joint", "neural", "ensemble"])
def test_two_processes_train_the_model_of_one(work, kind):
    tmp, cache = work
    toml = _config(tmp, kind, cache)
    one, two = tmp / f"{kind}-1", tmp / f"{kind}-2"
    _train(toml, one, 1, cwd=tmp)
    r = _train(toml, two, 2, cwd=tmp)
    assert not any(p.name.endswith(".checkpoint") for p in tmp.iterdir())  # removed once the model is written
    assert json.loads((two / "model.json").read_text())["kind"] == kind
    _close(_scores(two), _scores(one), TOLERANCE[kind])
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("model written to")]
    assert len(lines) == 1  # process 0 logs for the job
    if kind == "ensemble":
        a, b = _tensors(one), _tensors(two)
        assert a.keys() == b.keys() and all(torch.equal(a[f][k], b[f][k]) for f in a for k in a[f])
        shares = json.loads((two / "model.json").read_text())["training"]["processes"]
        assert sorted(m for s in shares for m in s["members"]) == ["joint-0", "neural-0"]
        assert [len(s["members"]) for s in shares] == [1, 1]  # each process trained its share


@pytest.mark.slow
def test_data_parallel_ensemble_members(work):
    tmp, cache = work
    toml = _config(tmp, "ensemble", cache, distribute="data")
    one = tmp / "ensemble-1"
    if not one.is_dir():
        _train(toml, one, 1, cwd=tmp)
    two = tmp / "ensemble-data"
    _train(toml, two, 2, cwd=tmp)
    _close(_scores(two), _scores(one), TOLERANCE["neural"])
    shares = json.loads((two / "model.json").read_text())["training"]["processes"]
    assert [len(s["members"]) for s in shares] == [2, 2]  # every member trained by both processes


@pytest.mark.slow
def test_two_nodes_through_the_c10d_rendezvous(work):
    tmp, cache = work
    toml = _config(tmp, "joint", cache)
    one = tmp / "joint-1"
    if not one.is_dir():
        _train(toml, one, 1, cwd=tmp)
    port = _free_port()
    out = tmp / "joint-nodes"
    nodes = [subprocess.Popen([*TORCHRUN, "--nnodes=2", "--nproc_per_node=1", "--rdzv-backend=c10d",
                               f"--rdzv-endpoint=127.0.0.1:{port}", "--rdzv-id=joint-nodes", str(REPO / "train.py"),
                               "--config", str(toml), "--out", str(out), "--quiet", "--no-eval"],
                              cwd=tmp, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [n.communicate(timeout=300) for n in nodes]
    assert all(n.returncode == 0 for n in nodes), [o[1][-2000:] for o in outs]
    _close(_scores(out), _scores(one), TOLERANCE["joint"])


def _children(pid: int) -> list:
    kids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    kids.append(int(p.name))
            except (OSError, ValueError, IndexError):
                pass
    return kids


def _rank_pid(launcher: int, rank: int):
    for pid in _children(launcher):
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"RANK={rank}".encode() in env and b"LOCAL_RANK=" + str(rank).encode() in env:
            return pid
    return None


@pytest.mark.slow
def test_a_killed_process_stops_the_job_and_resume_gives_the_same_model(work):
    tmp, cache = work
    toml = _config(tmp, "neural", cache)
    whole = tmp / "neural-2"  # the uninterrupted run of the same command
    if not whole.is_dir():
        _train(toml, whole, 2, cwd=tmp)
    out = tmp / "neural-killed"
    ckpt = tmp / ".neural-killed.checkpoint" / "state.safetensors"
    cmd = [*TORCHRUN, "--nproc_per_node=2", "--master_addr=127.0.0.1", f"--master_port={_free_port()}",
           str(REPO / "train.py"), "--config", str(toml), "--out", str(out), "--quiet", "--no-eval"]
    job = subprocess.Popen(cmd, cwd=tmp, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline, victim = time.monotonic() + 120, None
    while time.monotonic() < deadline and job.poll() is None:
        if ckpt.is_file() and victim is None:
            victim = _rank_pid(job.pid, 1)
            if victim is not None:
                os.kill(victim, signal.SIGKILL)  # process 1 dies mid-run, after a checkpoint
        time.sleep(0.02)
    stdout, stderr = job.communicate(timeout=60)
    assert victim is not None and job.returncode != 0, stderr[-2000:]
    ours = [ln for ln in stderr.splitlines() if ln.startswith("train.py:")]
    assert len(ours) == 1 and not any("torchlip" in ln for ln in stderr.splitlines() if ln.startswith("  File"))
    assert ("lost contact with another process" in ours[0] or "torchrun stopped the job" in ours[0]) \
        and "the same command with --resume continues" in ours[0], ours
    assert "ChildFailedError" in stderr and "Signal 9 (SIGKILL)" in stderr  # what torchrun itself prints
    assert ckpt.is_file() and not out.exists()
    r = subprocess.run(cmd[:4] + [f"--master_port={_free_port()}"] + cmd[5:] + ["--resume"], capture_output=True,
                       text=True, cwd=tmp, env=_env(), timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming from" in r.stdout
    a, b = _tensors(whole), _tensors(out)
    assert all(torch.equal(a[f][k], b[f][k]) for f in a for k in a[f])  # the model of the uninterrupted run
    history = json.loads((out / "model.json").read_text())["training"]["history"]
    assert [h["epoch"] for h in history] == list(range(1, 13))


@pytest.mark.slow
def test_a_process_that_cannot_reach_the_others_fails_in_time_naming_the_address(tmp_path):
    port = _free_port()  # nobody listens there
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, str(REPO / "train.py"), "--config", "default", "--out", str(tmp_path / "m")],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120,
                       env=_env(RANK="1", LOCAL_RANK="1", WORLD_SIZE="2", MASTER_ADDR="127.0.0.1",
                                MASTER_PORT=str(port), TORCHLIP_RENDEZVOUS_TIMEOUT="3"))
    assert r.returncode == 2 and time.monotonic() - t0 < 60
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and f"127.0.0.1:{port}" in err[0] and "within 3 s" in err[0], r.stderr
    assert not (tmp_path / "m").exists()
