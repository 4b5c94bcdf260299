"""Statistics reduced over two gloo processes give the same model as one process on all the data."""

import datetime
import os

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from torchlip.hmm import GaussianMixturePool, HMMSet, MSDPool, MultiStreamHMM, flat_start, herest, split_mixtures

# trains in two gloo processes
pytestmark = pytest.mark.slow

D64 = torch.float64


def batches(seed=0, n=4):
    out = []
    for i in range(n):
        g = torch.Generator().manual_seed(seed + i)
        B, T = 3, 20
        x = torch.randn(B, T, 3, generator=g, dtype=D64) + torch.linspace(-1, 1, T, dtype=D64)[None, :, None]
        v = torch.rand(B, T, generator=g) < 0.7
        f0 = torch.where(v[..., None], torch.randn(B, T, 1, generator=g, dtype=D64) + 4, torch.tensor(float("nan"), dtype=D64))
        out.append({
            "features": {"speech": x, "f0": f0},
            "units": torch.randint(0, 3, (B, 2), generator=g),
            "lengths": torch.randint(12, T + 1, (B,), generator=g),
        })
    return out


def build(data):
    hs = HMMSet([2, 3, 2], max_skip=1, dtype=D64)
    model = MultiStreamHMM(hs, {
        "speech": GaussianMixturePool(hs.num_states, 1, 3, dtype=D64),
        "f0": MSDPool(hs.num_states, 1, 1, dtype=D64),
    })
    flat_start(model, data)
    split_mixtures(model.streams["speech"], 2)
    return model


def train(model, data, distributed):
    return herest(model, data, 3, distributed=distributed)


def _worker(rank, world, init_file, out_dir):
    dist.init_process_group(
        "gloo", init_method=f"file://{init_file}", rank=rank, world_size=world,
        timeout=datetime.timedelta(seconds=60),
    )
    try:
        torch.set_num_threads(1)
        data = batches()
        model = build(data)  # identical initial model everywhere (global statistics of all data)
        history = train(model, data[rank::world], distributed=True)
        if rank == 0:
            tensors = {k: v.detach().clone() for k, v in model.state_dict().items()}
            tensors["history"] = torch.tensor(history, dtype=D64)
            torch.save(tensors, os.path.join(out_dir, "model.pt"))
    finally:
        dist.destroy_process_group()


def test_two_processes_equal_one(tmp_path):
    init_file = tmp_path / "init"
    mp.spawn(_worker, args=(2, str(init_file), str(tmp_path)), nprocs=2, join=True)
    got = torch.load(tmp_path / "model.pt", weights_only=True)
    data = batches()
    model = build(data)
    history = train(model, data, distributed=False)
    torch.testing.assert_close(got.pop("history"), torch.tensor(history, dtype=D64), rtol=1e-12, atol=0)
    ref = model.state_dict()
    assert set(got) == set(ref)
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], rtol=1e-10, atol=1e-12, msg=k)
