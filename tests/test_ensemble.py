"""Ensembles of frame-level lip models (torchlip.ensemble): the fusion against an explicit computation, the
config, member configs, train.py end to end (members trained in worker processes), resume, errors."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from torchlip.config import ConfigError, config_from_dict, load_config
from torchlip.ensemble import EnsembleConfig, EnsembleLipSynthesizer, fuse_trajectories
from torchlip.ensemble.train import member_configs, train_ensemble
from torchlip.synthesis import LipSynthesizer, ModelFormatError

from fixture_models import REPO, train_py

F64 = torch.float64


# ------------------------------------------------------------------------------------------------ the fusion


def _explicit(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The module docstring's formula, one dimension at a time, in numpy."""
    w = w / w.sum()
    K, T, D = y.shape
    out = np.empty((T, D))
    for d in range(D):
        mean = sum(w[k] * y[k, :, d] for k in range(K))
        target = sum(w[k] * y[k, :, d].std() for k in range(K))
        m = mean.mean()
        out[:, d] = m + (mean - m) * (target / mean.std() if mean.std() > 0 else 1.0)
    return out


def test_fusion_matches_the_explicit_formula():
    g = torch.Generator().manual_seed(0)
    base = torch.randn(1, 200, 3, generator=g, dtype=F64).cumsum(1)
    y = base + 0.7 * torch.randn(4, 200, 3, generator=g, dtype=F64).cumsum(1)  # four correlated members
    w = torch.tensor([0.1, 0.4, 0.2, 0.3], dtype=F64)
    got = fuse_trajectories(y, w)
    np.testing.assert_allclose(got.numpy(), _explicit(y.numpy(), w.numpy()), rtol=1e-12, atol=1e-12)
    # the spread is the members' weighted spread, the mean and the shape are the weighted mean's
    mean = torch.einsum("k,ktd->td", w, y)
    torch.testing.assert_close(got.std(0, unbiased=False), torch.einsum("k,kd->d", w, y.std(1, unbiased=False)))
    torch.testing.assert_close(got.mean(0), mean.mean(0))
    for d in range(3):
        assert np.corrcoef(got[:, d].numpy(), mean[:, d].numpy())[0, 1] == pytest.approx(1.0, abs=1e-12)
    assert bool((got.std(0) > mean.std(0)).all())  # averaging shrank the movement; the fusion restores it
    torch.testing.assert_close(fuse_trajectories(y, w, spread="none"), mean)
    torch.testing.assert_close(fuse_trajectories(y, w * 7.0), got)  # weights are normalised
    torch.testing.assert_close(fuse_trajectories(y), fuse_trajectories(y, torch.ones(4, dtype=F64)))


def test_fusion_of_identical_members_and_still_dimensions():
    g = torch.Generator().manual_seed(1)
    one = torch.randn(50, 2, generator=g, dtype=F64)
    one[:, 1] = 3.25  # a lip feature that does not move
    y = one[None].expand(3, -1, -1)
    for spread in ("members", "none"):
        out = fuse_trajectories(y, [0.2, 0.3, 0.5], spread)
        torch.testing.assert_close(out, one, rtol=1e-12, atol=1e-12)
        assert bool(torch.isfinite(out).all())
    single = fuse_trajectories(one[:1][None])  # one frame: nothing to restore
    torch.testing.assert_close(single, one[:1])


def test_fusion_is_differentiable():
    g = torch.Generator().manual_seed(2)
    y = torch.randn(3, 12, 2, generator=g, dtype=F64, requires_grad=True)
    w = torch.tensor([0.5, 0.3, 0.2], dtype=F64)
    assert torch.autograd.gradcheck(lambda t: fuse_trajectories(t, w), (y,))


@pytest.mark.parametrize("weights, match", [([1.0, -1.0], "non-negative"), ([0.0, 0.0], "positive sum"),
                                            ([1.0], "2 non-negative"), ([1.0, float("nan")], "finite")])
def test_fusion_rejects_bad_weights(weights, match):
    with pytest.raises(ValueError, match=match):
        fuse_trajectories(torch.zeros(2, 5, 1), weights)


def test_fusion_rejects_bad_shapes_and_spread():
    with pytest.raises(ValueError, match=r"\(K, T, D\)"):
        fuse_trajectories(torch.zeros(5, 1))
    with pytest.raises(ValueError, match="at least one member"):
        fuse_trajectories(torch.zeros(0, 5, 1))
    with pytest.raises(ValueError, match="spread"):
        fuse_trajectories(torch.zeros(2, 5, 1), spread="gv")
    with pytest.raises(ValueError, match="target_std"):
        fuse_trajectories(torch.zeros(2, 5, 1), spread="target")  # a target is needed
    with pytest.raises(ValueError, match="target_std"):
        fuse_trajectories(torch.zeros(2, 5, 1), spread="members", target_std=[1.0])  # and only with "target"
    for bad in ([1.0, 2.0], [0.0], [float("nan")], [-1.0]):
        with pytest.raises(ValueError, match="target_std"):
            fuse_trajectories(torch.zeros(2, 5, 1), spread="target", target_std=bad)


def test_fusion_to_a_target_spread():
    g = torch.Generator().manual_seed(3)
    y = torch.randn(3, 80, 2, generator=g, dtype=F64).cumsum(1)
    w = torch.tensor([0.2, 0.5, 0.3], dtype=F64)
    target = torch.tensor([2.5, 0.4], dtype=F64)
    got = fuse_trajectories(y, w, "target", target)
    mean = torch.einsum("k,ktd->td", w, y)
    # the explicit formula: the weighted mean, its deviation from its own mean scaled to the target
    want = mean.mean(0) + (mean - mean.mean(0)) * target / mean.std(0, unbiased=False)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got.std(0, unbiased=False), target)
    # the members' own spread as the target gives spread = "members"
    torch.testing.assert_close(fuse_trajectories(y, w, "target", torch.einsum("k,kd->d", w, y.std(1, unbiased=False))),
                               fuse_trajectories(y, w, "members"))
    assert torch.autograd.gradcheck(lambda t: fuse_trajectories(t, w, "target", target),
                                    (y[:, :10].clone().requires_grad_(),))


# ------------------------------------------------------------------------------------------------ config


def test_config_section_and_member_sections():
    cfg = config_from_dict({"model": {"kind": "ensemble"}}, "<t>")
    assert cfg.ensemble == EnsembleConfig() and cfg.joint is not None and cfg.neural is not None
    only = config_from_dict({"model": {"kind": "ensemble"}, "ensemble": {"members": ["joint"]}}, "<t>")
    assert only.joint is not None and only.neural is None
    assert config_from_dict({"model": {"kind": "joint"}}, "<t>").ensemble is None
    for raw, match in (({"members": ["hmm"]}, "members"), ({"members": []}, "members"),
                       ({"members": ["joint", "joint"]}, "named twice"), ({"seeds": 0}, "seeds"),
                       ({"weights": [1.0]}, "one weight per member kind"), ({"weights": [1.0, -0.5]}, "weights"),
                       ({"spread": "training"}, "spread"), ({"workers": -1}, "workers"), ({"member": ["joint"]}, "unknown key")):
        with pytest.raises(ConfigError, match=match):
            config_from_dict({"model": {"kind": "ensemble"}, "ensemble": raw}, "<t>")
    assert config_from_dict({"model": {"kind": "ensemble"}, "ensemble": {"spread": "gv"}}, "<t>").ensemble.spread == "gv"
    assert EnsembleConfig(seeds=3, weights=[1.0, 3.0]).member_weights() == pytest.approx([1 / 12] * 3 + [0.25] * 3)
    assert EnsembleConfig(seeds=2).member_weights() == pytest.approx([0.25] * 4)


def test_shipped_real_speech_configs_are_the_ensemble():
    for name in ("stem-e2va.toml", "generic.toml"):
        cfg = load_config(REPO / "configs" / name)
        assert cfg.model.kind == "ensemble" and cfg.ensemble.members == ["joint", "neural"]
        assert cfg.ensemble.seeds == 3 and cfg.ensemble.spread == "gv"
        assert cfg.joint.covariance_floor == 0.01 and cfg.neural.head == "regression"
        assert cfg.joint.transitions == "ergodic"  # the joint members are trajectory HMMs
    one = load_config(REPO / "configs" / "stem-e2va.toml", overrides=['model.kind="joint"'])
    assert one.model.kind == "joint" and one.joint.components == 32


def test_member_configs_take_their_kind_and_seed():
    cfg = config_from_dict({"model": {"kind": "ensemble"}, "ensemble": {"seeds": 2, "weights": [3, 1]},
                            "joint": {"seed": 5, "components": 7}, "neural": {"seed": 10}}, "<t>")
    members = member_configs(cfg)
    assert [(n, k, s) for n, k, s, _, _ in members] == [("joint-5", "joint", 5), ("joint-6", "joint", 6),
                                                       ("neural-10", "neural", 10), ("neural-11", "neural", 11)]
    assert [w for _, _, _, w, _ in members] == pytest.approx([0.375, 0.375, 0.125, 0.125])
    for name, kind, seed, _, mc in members:
        assert mc.model.kind == kind and mc.ensemble is None and getattr(mc, kind).seed == seed
        assert getattr(mc, "neural" if kind == "joint" else "joint") is None
    assert members[0][4].joint.components == 7
    assert cfg.joint.seed == 5 and cfg.model.kind == "ensemble"  # the ensemble's own config is left alone


# ------------------------------------------------------------------------------------------------ end to end

TINY = """
[model]
kind = "ensemble"
[ensemble]
members = ["joint", "neural"]
seeds = {seeds}
weights = [0.6, 0.4]
workers = {workers}
[corpus]
root = "demo"
test_glob = ["vtl014[01]"]
max_utterances = 10
[features]
cache = "{cache}"
[joint]
components = 4
context = 2
pca = 8
iterations = 20
[neural]
hidden = 8
layers = 1
epochs = 2
head = "regression"
progress = false
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two models per kind, trained two at a time in worker processes."""
    tmp = tmp_path_factory.mktemp("ensemble")
    toml = tmp / "tiny.toml"
    toml.write_text(TINY.format(seeds=2, workers=2, cache=tmp / "cache"))
    r = train_py(["--config", str(toml), "--out", str(tmp / "model")], tmp)
    assert r.returncode == 0, r.stderr[-3000:]
    return tmp / "model", r.stdout, tmp


@pytest.mark.slow
def test_train_py_writes_one_directory_with_every_member(trained):
    model, stdout, tmp = trained
    assert "4 member models, 2 at a time" in stdout and "held-out (2 utterances)" in stdout
    meta = json.loads((model / "model.json").read_text())
    assert meta["kind"] == "ensemble" and meta["lip_names"] == ["opening", "protrusion"]
    assert [m["dir"] for m in meta["members"]] == ["members/joint-0", "members/joint-1", "members/neural-0",
                                                   "members/neural-1"]
    assert [m["weight"] for m in meta["members"]] == pytest.approx([0.3, 0.3, 0.2, 0.2])
    assert len(meta["corpus"]["train_ids"]) == 10 and meta["corpus"]["test_ids"] == ["vtl0140", "vtl0141"]
    for m in meta["members"]:
        sub = json.loads((model / m["dir"] / "model.json").read_text())
        assert sub["kind"] == m["kind"] and sub["corpus"]["train_ids"] == meta["corpus"]["train_ids"]
        assert sub["config"][m["kind"]]["seed"] == m["seed"]
    assert meta["metrics"]["test"]["n_utterances"] == 2
    assert not (tmp / ".model.checkpoint").exists()  # the members' staging is gone once the model is written
    j0 = (model / "members/joint-0/model.safetensors").read_bytes()
    assert j0 != (model / "members/joint-1/model.safetensors").read_bytes()  # another seed, another model


@pytest.mark.slow
def test_synthesis_is_the_fusion_of_the_members(trained):
    from torchlip.corpus import open_demo_corpus

    model, _, _ = trained
    synth = LipSynthesizer.load(model)
    assert isinstance(synth, EnsembleLipSynthesizer) and synth.kind == "ensemble"
    audio = next(u for u in open_demo_corpus() if u.id == "vtl0140").load_audio()
    out = synth.synth(audio.waveform, audio.sample_rate)
    meta = json.loads((model / "model.json").read_text())
    parts = [LipSynthesizer.load(model / m["dir"]).synth(audio.waveform, audio.sample_rate) for m in meta["members"]]
    T = min(p.trajectory.shape[0] for p in parts)
    want = fuse_trajectories(torch.stack([p.trajectory[:T].double() for p in parts]),
                             [m["weight"] for m in meta["members"]]).float()
    torch.testing.assert_close(out.trajectory, want)
    assert out.lip_names == ("opening", "protrusion") and out.states is None
    assert bool(torch.isfinite(out.trajectory).all())
    assert LipSynthesizer.load(model, threads=1).threads == 1
    with pytest.raises(TypeError, match="unexpected"):
        LipSynthesizer.load(model, transitions="ergodic")
    # spread = "gv": the fused trajectory moves as much as the training utterances did on average: its standard
    # deviation over the utterance is sqrt of the members' weighted global variance, its shape the mean's
    members = [LipSynthesizer.load(model / m["dir"]) for m in meta["members"]]
    weights = [m["weight"] for m in meta["members"]]
    gv = EnsembleLipSynthesizer(members, weights, "gv")
    w = torch.tensor(weights, dtype=F64)
    target = torch.einsum("k,kd->d", w / w.sum(), torch.stack([m.model.gv_mean.double() for m in members])).sqrt()
    torch.testing.assert_close(gv.target_std, target)
    got = gv.synth(audio.waveform, audio.sample_rate).trajectory.double()
    torch.testing.assert_close(got.std(0, unbiased=False), target, rtol=1e-5, atol=1e-6)
    plain = fuse_trajectories(torch.stack([p.trajectory[:T].double() for p in parts]), weights, "none")
    for d in range(2):
        assert np.corrcoef(got[:, d].numpy(), plain[:, d].numpy())[0, 1] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError, match="spread"):
        EnsembleLipSynthesizer(members, weights, "training")


@pytest.mark.slow
def test_evaluate_py_scores_the_ensemble(trained, tmp_path):
    model, _, _ = trained
    r = subprocess.run([sys.executable, str(REPO / "evaluate.py"), "--model", str(model), "--out", str(tmp_path / "rep"),
                        "--no-progress", "--figures", "0"], capture_output=True, text=True, cwd=tmp_path,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["n_utterances"] == 2 and 0.0 <= rep["closure_f1"] <= 1.0


@pytest.mark.slow
def test_resume_keeps_finished_members_and_retrains_changed_ones(trained, tmp_path):
    """An interrupted run leaves its finished members in .OUT.checkpoint/members; --resume keeps those trained
    with the same config and trains the others."""
    model, _, tmp = trained
    cfg = load_config(tmp / "tiny.toml", overrides=["ensemble.seeds=1", "ensemble.workers=1"])
    out = tmp_path / "again"
    stage = tmp_path / ".again.checkpoint" / "members"
    stage.mkdir(parents=True)
    shutil.copytree(model / "members" / "neural-0", stage / "neural-0")
    meta = json.loads((stage / "neural-0" / "model.json").read_text())
    assert meta["config"] == json.loads(json.dumps(member_configs(cfg)[1][4].to_dict()))
    shutil.copytree(model / "members" / "joint-0", stage / "joint-0")  # then a config change makes it stale:
    cfg.joint.components = 3
    lines = []
    train_ensemble(cfg, out, resume=True, log=lines.append)
    assert any("neural-0: finished in an earlier run, kept" in s for s in lines)
    assert not any("joint-0: finished" in s for s in lines) and any("joint-0: training" in s for s in lines)
    assert (out / "members/neural-0/model.safetensors").read_bytes() == \
        (model / "members/neural-0/model.safetensors").read_bytes()
    got = json.loads((out / "members/joint-0/model.json").read_text())
    assert got["config"]["joint"]["components"] == 3
    assert [m["dir"] for m in json.loads((out / "model.json").read_text())["members"]] == \
        ["members/joint-0", "members/neural-0"]


@pytest.mark.slow
def test_a_failing_member_in_a_worker_fails_the_run_cleanly(tmp_path):
    """A member's error, raised in its worker process, is train.py's error (exit 2, the reason named), and no
    model directory is written."""
    toml = tmp_path / "bad.toml"
    toml.write_text(TINY.format(seeds=1, workers=2, cache=tmp_path / "cache")
                    .replace("components = 4", "components = 5000"))
    r = train_py(["--config", str(toml), "--out", str(tmp_path / "model"), "--set", "corpus.max_utterances=2"],
                  tmp_path)
    assert r.returncode == 2 and "5000-component mixture" in r.stderr, r.stderr[-2000:]
    assert not (tmp_path / "model").exists()


@pytest.mark.slow
def test_a_broken_ensemble_directory_is_refused(trained, tmp_path):
    model, _, _ = trained
    bad = tmp_path / "bad"
    shutil.copytree(model, bad)
    meta = json.loads((bad / "model.json").read_text())
    meta["members"][0]["dir"] = "../elsewhere"
    (bad / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFormatError, match="outside the model directory"):
        LipSynthesizer.load(bad)
    meta["members"] = []
    (bad / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFormatError, match="without members"):
        LipSynthesizer.load(bad)
    shutil.rmtree(bad / "members" / "neural-1")
    meta = json.loads((model / "model.json").read_text())
    (bad / "model.json").write_text(json.dumps(meta))
    with pytest.raises(FileNotFoundError, match="neural-1"):
        LipSynthesizer.load(bad)
