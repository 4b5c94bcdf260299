from pathlib import Path

import math
import pytest
import torch

from torchlip.features import lip_features
from torchlip.units import MotionUnits, kmeans, two_vis_from_opening
from torchlip.windows import apply_windows

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def shared_data():
    if not DATA.is_dir():
        pytest.skip(f"real corpora not found at {DATA}")
    pytest.importorskip("scipy.io", reason="SciPy is needed for the STEM .mat files")
    return DATA


def _synthetic(n_utts=6, seed=0):
    """Piecewise-constant lip targets (3 known units) joined by smooth transitions, plus noise."""
    g = torch.Generator().manual_seed(seed)
    targets = torch.tensor([[5.0, 50.0], [15.0, 40.0], [28.0, 55.0]])  # (opening, width) per unit
    feats, truth = [], []
    for _ in range(n_utts):
        units = torch.randint(0, 3, (12,), generator=g)
        units[1:] = torch.where(units[1:] == units[:-1], (units[1:] + 1) % 3, units[1:])
        durs = torch.randint(8, 25, (12,), generator=g)
        lab = torch.repeat_interleave(units, durs)
        x = targets[lab]
        k = torch.tensor([1, 4, 6, 4, 1.0]) / 16
        xs = torch.nn.functional.conv1d(torch.nn.functional.pad(x.T[:, None], (2, 2), mode="replicate"), k.view(1, 1, 5))[:, 0].T
        xs = xs + 0.3 * torch.randn(xs.shape, generator=g)
        feats.append(apply_windows(xs, ((0, 0, (1.0,)), (1, 1, (-0.5, 0.0, 0.5)))))
        truth.append(lab)
    return feats, truth


def test_two_vis_from_opening_threshold():
    o = torch.cat([torch.full((50,), 4.0), torch.full((30,), 20.0), torch.full((20,), 5.0)])
    lab, thr = two_vis_from_opening(o)
    assert 4.5 < thr < 20
    assert lab.tolist() == [0] * 50 + [1] * 30 + [0] * 20
    v = torch.ones(100, dtype=torch.bool)
    v[50:80] = False
    with pytest.raises(ValueError):
        two_vis_from_opening(o[:1])
    lab2, _ = two_vis_from_opening(o, threshold=10.0)
    assert torch.equal(lab2, lab)


def test_kmeans_finds_separated_clusters():
    g = torch.Generator().manual_seed(0)
    c = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    x = torch.cat([c[i] + 0.5 * torch.randn(100, 2, generator=g) for i in range(3)])
    centres, lab = kmeans(x, 3, seed=1)
    assert torch.cdist(centres, c).min(-1).values.max() < 0.3


def test_motion_units_recover_known_segmentation():
    feats, truth = _synthetic()
    mu = MotionUnits(3, states_per_unit=3, n_iter=10, seed=0).fit(feats)
    acc = []
    for f, t in zip(feats, truth):
        p = mu.predict(f)
        acc.append((p == t).double().mean())  # units ordered by opening = the truth's order
    assert torch.stack(acc).mean() > 0.9
    segs = mu.segments(feats[0])
    assert all(s.label in mu.names for s in segs) and segs[0].start == 0.0
    # deterministic for a seed
    mu2 = MotionUnits(3, states_per_unit=3, n_iter=10, seed=0).fit(feats)
    assert torch.equal(mu2.predict(feats[1]), mu.predict(feats[1]))


def test_masked_frames_carry_no_evidence():
    feats, truth = _synthetic(3)
    v = [torch.ones(f.shape[0], dtype=torch.bool) for f in feats]
    f0 = feats[0].clone()
    f0[20:30] = 1e6  # junk where masked
    v[0][20:30] = False
    mu = MotionUnits(3, 3, seed=0).fit([f0] + feats[1:], v)
    assert torch.isfinite(mu.mu).all() and mu.mu.abs().max() < 100


@pytest.mark.parametrize("K", [2, 6])
@pytest.mark.slow
def test_real_stem_units(shared_data, K):
    from torchlip.corpus import open_corpus

    c = open_corpus(shared_data / "stem-e2va")
    feats, valid = [], []
    for u in c.utterances[:12]:
        m = u.load_motion()
        lf = lip_features(**m.lip_markers(), capture_rate=m.rate, frame_rate=100.0,
                          windows=((0, 0, (1.0,)), (1, 1, (-0.5, 0.0, 0.5))))
        feats.append(lf.values)
        valid.append(lf.valid)
    if K == 2:  # opening and its delta: the 2-unit inventory is about opening only
        feats = [f[:, [0, 2]] for f in feats]
    mu = MotionUnits(K, seed=0).fit(feats, valid)
    units = torch.cat([mu.predict(f, v) for f, v in zip(feats, valid)])
    counts = torch.bincount(units, minlength=K)
    assert (counts > 0).all()
    assert torch.all(mu.mu[1:, 0] >= mu.mu[:-1, 0])  # ordered by opening
    if K == 2:
        o = torch.cat([f[:, 0] for f in feats])
        two, _ = two_vis_from_opening(o)
        assert (two == units).double().mean() > 0.8
