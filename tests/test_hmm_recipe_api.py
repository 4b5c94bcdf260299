"""The library functions the training recipe is a schedule of: the ``reduce`` hook, HInit one round at a time,
HERest's report and transition tying, the statistics of cloned states, the MLPG refinement with torch.optim,
and the module graph (no import cycles between the recipe and the refinement, the readers and the generator)."""

import ast
import math
from pathlib import Path

import pytest
import torch

from torchlip.hmm import (GaussianMixturePool, HMMSet, MSDPool, MultiStreamHMM, Reestimation, accumulate,
                          clone_statistics, flat_start, global_statistics, herest, hinit, stream_log_likelihoods,
                          tie_transitions)

D64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def data(seed, B=4, T=30, L=3, num_units=3):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(T // 2, T + 1, (B,), generator=g)
    lengths[0] = T
    x = torch.randn(B, T, 2, generator=g, dtype=D64) + torch.linspace(-2, 2, T, dtype=D64)[None, :, None]
    v = torch.rand(B, T, generator=g) < 0.6
    f0 = torch.where(v[..., None], torch.randn(B, T, 1, generator=g, dtype=D64) * 0.5 + 5.0,
                     torch.tensor(float("nan"), dtype=D64))
    units = torch.randint(0, num_units, (B, L), generator=g)
    return {"features": {"speech": x, "f0": f0}, "units": units, "lengths": lengths,
            "unit_lengths": torch.full((B,), L)}


def model(num_units=3, E=2, M=1):
    hs = HMMSet([E] * num_units, max_skip=1, dtype=D64)
    return MultiStreamHMM(hs, {"speech": GaussianMixturePool(hs.num_states, M, 2, dtype=D64),
                               "f0": MSDPool(hs.num_states, M, 1, dtype=D64)})


def test_reduce_hook_sees_every_accumulator_and_a_process_without_data_contributes_zeros():
    batches = [data(0), data(1)]
    ref = model()
    flat_start(ref, batches)
    # two "processes" with the same data: a reduce that doubles every accumulator changes nothing
    twice = model()
    flat_start(twice, batches, reduce=lambda ts: [t.mul_(2) for t in ts])
    for a, b in zip(ref.state_dict().values(), twice.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
    m, v = global_statistics(batches, "speech")
    m2, v2 = global_statistics(batches, "speech", reduce=lambda ts: [t.mul_(3) for t in ts])
    torch.testing.assert_close((m, v), (m2, v2), rtol=1e-12, atol=0)
    h = herest(ref, batches, 2)
    h2 = herest(twice, batches, 2, reduce=lambda ts: [t.mul_(2) for t in ts])
    assert h == pytest.approx(h2, rel=1e-12)
    # without batches: zeros go into the reduction (which here supplies the other process's statistics)
    other = accumulate(twice, *(batches[0][k] for k in ("features", "units", "lengths", "unit_lengths")))
    empty = model()
    empty.load_state_dict(twice.state_dict())
    herest(empty, [], 1, reduce=lambda ts: [t.add_(o) for t, o in zip(ts, other.tensors())])
    alone = model()
    alone.load_state_dict(twice.state_dict())
    herest(alone, [batches[0]], 1)
    for a, b in zip(alone.state_dict().values(), empty.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="no data"):
        herest(alone, [], 1)


@pytest.mark.slow
def test_hinit_one_round_at_a_time_equals_hinit():
    g = torch.Generator().manual_seed(0)
    segs = []
    for u in (0, 1):
        x = torch.cat([torch.full((10, 2), 4.0 * u), torch.full((14, 2), 4.0 * u + 2)])[None].repeat(5, 1, 1)
        x = (x + 0.3 * torch.randn(x.shape, generator=g)).double()
        f0 = torch.full((5, 24, 1), 5.0, dtype=D64) + 0.1 * torch.randn(5, 24, 1, generator=g, dtype=D64)
        segs.append({"features": {"speech": x, "f0": f0}, "units": torch.full((5, 1), u)})
    a, b = model(2), model(2)
    flat_start(a, segs)
    b.load_state_dict(a.state_dict())
    reports = []
    history = hinit(a, segs, 3)
    stepwise = []
    hinit(b, segs, 0, report=reports.append)
    for _ in range(3):
        stepwise += hinit(b, segs, 1, uniform=False, report=reports.append)
    assert stepwise == history and len(reports) == 4
    assert [r.log_likelihood for r in reports[1:]] == history
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_reestimation_report_and_per_stream_log_likelihood():
    batch = data(2)
    m = model(M=1)
    flat_start(m, [batch])
    herest(m, [batch], 2)
    st = accumulate(m, batch["features"], batch["units"], batch["lengths"], batch["unit_lengths"])
    # oracle for one stream: sum_t sum_j L_j(t) log N(o_t; mu_j, var_j) from the posteriors themselves
    _, post = m.component_posteriors(batch["features"], batch["units"], batch["lengths"], batch["unit_lengths"])
    pool = m.streams["speech"]
    x = batch["features"]["speech"]
    inside = torch.arange(x.shape[1])[None, :] < batch["lengths"][:, None]
    with torch.no_grad():
        lp = pool(x)  # (B, T, S): log N for M = 1
    expect = float((post["speech"][..., 0] * lp * inside[..., None]).sum())
    got = stream_log_likelihoods(m, st)
    assert got["speech"] == pytest.approx(expect, rel=1e-9)
    reports = []
    hist = herest(m, [batch], 1, report=reports.append)
    (r,) = reports
    assert isinstance(r, Reestimation) and r.log_likelihood == hist[0]
    assert r.num_frames == int(batch["lengths"].sum()) and r.num_sequences == 4 and r.num_rejected == 0
    assert set(r.streams) == {"speech", "f0"}
    assert r.streams["speech"] == pytest.approx(expect / r.num_frames, rel=1e-9)


def test_tied_transitions_are_equal_within_a_group():
    batch = data(3)
    m = model()
    flat_start(m, [batch])
    groups = torch.tensor([0, 1, 0, 1, 2, 3])  # units 0 and 1 share their transitions
    herest(m, [batch], 1, tie=groups)
    band = m.hmm_set.log_transitions.detach()
    assert torch.equal(band[0], band[2]) and torch.equal(band[1], band[3])
    # the same as summing the counts by hand
    s = accumulate(m, batch["features"], batch["units"], batch["lengths"], batch["unit_lengths"])
    tr = s.transitions.clone()
    tie_transitions(s, groups)
    torch.testing.assert_close(s.transitions[0], tr[0] + tr[2])
    with pytest.raises(ValueError, match="groups"):
        tie_transitions(s, torch.tensor([0, 1]))


def test_clone_statistics_sum_over_the_clones_of_a_unit_to_its_statistics():
    batch = data(4, L=4)
    m = model(M=1)
    flat_start(m, [batch])
    herest(m, [batch], 2)
    # clone every label position of every sequence separately (4 sequences x 4 labels)
    B, L = batch["units"].shape
    clones = torch.arange(B * L).reshape(B, L)
    cs = clone_statistics(m, [dict(batch, clones=clones)], B * L)
    E = 2
    st = accumulate(m, batch["features"], batch["units"], batch["lengths"], batch["unit_lengths"])
    unit_of_clone = batch["units"].reshape(-1)
    for name in ("speech", "f0"):
        c = cs[name]
        assert c.occupancy.shape == (B * L * E,)
        for u in range(3):
            for e in range(E):
                rows = (unit_of_clone == u).nonzero()[:, 0] * E + e
                j = u * E + e
                torch.testing.assert_close(c.occupancy[rows].sum(), st.streams[name].occupancy[j, 0], rtol=1e-9, atol=1e-9)
                torch.testing.assert_close(c.first[rows].sum(0), st.streams[name].first[j, 0], rtol=1e-9, atol=1e-9)
                torch.testing.assert_close(c.second[rows].sum(0), st.streams[name].second[j, 0], rtol=1e-9, atol=1e-9)
                if name == "f0":
                    torch.testing.assert_close(c.space[rows].sum(0), st.streams[name].space[j], rtol=1e-9, atol=1e-9)
    assert cs["speech"].space is None
    with pytest.raises(ValueError, match="clones"):
        clone_statistics(m, [batch], 4)


@pytest.mark.slow
def test_refinement_steps_one_at_a_time_equal_one_call_and_lower_the_error():
    from types import SimpleNamespace

    from torchlip.system.refine import refine
    from torchlip.windows import DELTA_WINDOWS

    g = torch.Generator().manual_seed(0)
    J, D = 3, 2
    targets, alignment = [], []
    for T in (40, 33):
        q = (torch.arange(T) * J // T).long()
        c = torch.sin(torch.linspace(0, 3, T))[:, None].repeat(1, D) + 0.05 * torch.randn(T, D, generator=g)
        c[5:8] = float("nan")  # a sensor dropout
        targets.append(c)
        alignment.append(q)

    def pool():
        p = GaussianMixturePool(J, 1, 3 * D, dtype=torch.float32)
        p.set_variance_floor(torch.full((3 * D,), 1.0), 0.01)
        with torch.no_grad():
            p.log_variances.fill_(math.log(0.5))
        return p

    cfg = SimpleNamespace(method="mge", learning_rate=0.05, variances=True)
    a, b = pool(), pool()
    values, state = refine(a, alignment, targets, DELTA_WINDOWS, cfg, iterations=6)
    stepwise, st = [], None
    for _ in range(6):
        (v,), st = refine(b, alignment, targets, DELTA_WINDOWS, cfg, state=st)
        stepwise.append(v)
    assert stepwise == values and values[-1] < values[0]
    assert torch.equal(a.means, b.means) and torch.equal(a.log_variances, b.log_variances)
    assert set(state) == set(st) and all(torch.equal(state[k], st[k]) for k in state)
    assert float(state["0.step"]) == 6  # torch.optim.Adam's own state
    # means only
    c = pool()
    refine(c, alignment, targets, DELTA_WINDOWS, SimpleNamespace(method="trajectory", learning_rate=0.05, variances=False))
    assert torch.equal(c.log_variances, pool().log_variances) and not torch.equal(c.means, pool().means)


def _imports(path: Path) -> set:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_no_import_cycles_between_recipe_and_refinement_or_readers_and_generator():
    assert "torchlip.system.recipe" not in _imports(ROOT / "torchlip/system/refine.py")
    assert "torchlip.corpus.vtl" not in _imports(ROOT / "torchlip/corpus/readers.py")
    from torchlip.corpus import DEMO_CORPUS, open_demo_corpus
    from torchlip.corpus import vtl

    assert vtl.DEMO_CORPUS == DEMO_CORPUS and vtl.open_demo_corpus is open_demo_corpus


def test_the_maths_layer_imports_no_domain_package():
    """torchlip.functional (and torchlip.windows, its one dependency) import only torch, numpy, numba and each
    other: never the features, corpus, units, LM, HMM or system packages."""
    allowed = ("torchlip.functional", "torchlip.windows")
    for path in sorted((ROOT / "torchlip/functional").glob("*.py")) + [ROOT / "torchlip/windows.py"]:
        own = [m for m in _imports(path) if m.startswith("torchlip") and not m.startswith(allowed)]
        assert own == [], (path.name, own)
