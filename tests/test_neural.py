"""The neural lip model (torchlip.nn): heads, masking, training, checkpoints/resume, model directories."""

import json
import math
import shutil

import numpy as np
import pytest
import torch

from torchlip.config import ConfigError, config_from_dict
from torchlip.functional import global_variance, mlpg
from torchlip.nn import NeuralConfig, NeuralLipModel, NeuralLipSynthesizer
from torchlip.nn.encoders import reverse_padded
from torchlip.nn.functional import mge_loss
from torchlip.modeldir import save_module_files
from torchlip.features.lips import motion_columns as select_lip_columns
from torchlip.nn.train import LengthBucketSampler, checkpoint_path, train_neural
from torchlip.synthesis import LipSynthesizer, ModelFormatError

TEST_GLOB = ["vtl013?", "vtl014?"]


def _batch(B=3, T=12, lengths=(12, 7, 4), seed=0):
    g = torch.Generator().manual_seed(seed)
    sp = torch.randn(B, T, 39, generator=g)
    f0 = torch.randn(B, T, 3, generator=g) + 5.0
    vo = torch.rand(B, T, 3, generator=g) > 0.3
    f0 = torch.where(vo, f0, torch.zeros_like(f0))
    return sp, f0, vo, torch.tensor(lengths)


def _model(**kw):
    torch.manual_seed(0)
    kw.setdefault("hidden", 8)
    kw.setdefault("layers", 2)
    kw.setdefault("dropout", 0.0)
    if kw.get("encoder") == "conformer":
        kw.setdefault("conformer_heads", 2)
        kw.setdefault("conformer_kernel", 3)
    m = NeuralLipModel(2, NeuralConfig(**kw))
    m.out_mean.copy_(torch.tensor([10.0, 1.0, 0.0, 0.0, 0.0, 0.0]))
    m.out_std.copy_(torch.tensor([3.0, 0.5, 0.4, 0.1, 0.3, 0.1]))
    return m


def _cfg(cache, **neural):
    n = dict(hidden=16, layers=1, epochs=2, batch_size=4, buckets=2, validation_fraction=0.25, patience=0,
             progress=False, dropout=0.1)
    n.update(neural)
    return config_from_dict({"model": {"kind": "neural"},
                             "corpus": {"root": "demo", "test_glob": TEST_GLOB, "max_utterances": 8},
                             "features": {"cache": str(cache)}, "neural": n}, "<test>")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("neural_cache")


@pytest.fixture(scope="module")
def trained(tmp_path_factory, cache):
    out = tmp_path_factory.mktemp("neural_model") / "model"
    train_neural(_cfg(cache), out, log=lambda s: None)
    return out


def _weights(model_dir):
    from safetensors.torch import load_file

    return load_file(str(model_dir / "model.safetensors"))


# ------------------------------------------------------------------------------------------------- network


@pytest.mark.parametrize("encoder", ["bilstm", "bigru", "conformer"])
@pytest.mark.parametrize("head", ["mlpg", "regression"])
@pytest.mark.slow
def test_shapes_and_padding(encoder, head):
    m = _model(encoder=encoder, head=head).eval()
    sp, f0, vo, L = _batch()
    out = m(sp, f0, vo, L)
    assert out.trajectory.shape == (3, 12, 2)
    for b, T in enumerate(L.tolist()):
        assert bool((out.trajectory[b, T:] == 0).all())
        # an utterance's output does not depend on what it is batched (and padded) with
        one = m(sp[b:b + 1, :T], f0[b:b + 1, :T], vo[b:b + 1, :T], L[b:b + 1]).trajectory[0]
        torch.testing.assert_close(out.trajectory[b, :T], one, atol=1e-5, rtol=1e-5)
    if head == "mlpg":
        assert out.mean.shape == out.precision.shape == (3, 12, 6)
        assert bool((out.precision[0] > 0).all())
    else:
        assert out.mean is None and out.precision is None
        with pytest.raises(RuntimeError, match="regression head"):
            m.statistics(sp, f0, vo, L)


def test_reverse_padded_is_its_own_inverse():
    x = torch.arange(2 * 5, dtype=torch.float32).reshape(2, 5, 1)
    L = torch.tensor([5, 3])
    r = reverse_padded(x, L)
    assert r[1, :, 0].tolist() == [7.0, 6.0, 5.0, 8.0, 9.0]
    assert torch.equal(reverse_padded(r, L), x)


@pytest.mark.slow
def test_mlpg_head_output_is_mlpg_of_its_statistics():
    m = _model()
    sp, f0, vo, L = _batch()
    out = m(sp, f0, vo, L)
    mean, prec = m.statistics(sp, f0, vo, L)
    torch.testing.assert_close(out.mean, mean)
    torch.testing.assert_close(out.trajectory, mlpg(mean, prec, m.windows, lengths=L))
    # the MLPG output is smoother than the static means themselves (the Δ/Δ² rows pull it)
    assert not torch.allclose(out.trajectory[0], mean[0, :, :2], atol=1e-3)
    # log-precisions are bounded
    h = m.encode(sp, f0, vo, L)
    h[..., 6:] = 1e3
    p = torch.exp(torch.full((6,), 6.0)) / m.out_std ** 2
    from torchlip.nn.functional import head_statistics

    _, prec_big = head_statistics(h[..., :6], h[..., 6:], m.out_mean, m.out_std, 6.0)
    torch.testing.assert_close(prec_big[0, 0], p)


@pytest.mark.parametrize("head,loss", [("mlpg", "mge"), ("mlpg", "trajectory"), ("regression", "mge")])
@pytest.mark.slow
def test_gradient_reaches_the_encoder(head, loss):
    m = _model(head=head, loss=loss, encoder="bilstm")
    sp, f0, vo, L = _batch()
    y = torch.randn(3, 12, 2) * 3 + 10
    valid = torch.ones(3, 12, dtype=torch.bool)
    value = m.loss(sp, f0, vo, L, y, valid)
    assert torch.isfinite(value)
    value.backward()
    for name, p in m.encoder.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    assert float(m.head.weight.grad.abs().sum()) > 0


def test_loss_ignores_padding_and_invalid_lip_frames():
    m = _model()
    sp, f0, vo, L = _batch()
    y = torch.randn(3, 12, 2)
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[0, 3:6] = False
    base = m.loss(sp, f0, vo, L, y, valid)
    y2 = y.clone()
    y2[0, 3:6] = 1e6  # invalid lip data
    y2[2, 4:] = -1e6  # padding (length 4)
    torch.testing.assert_close(m.loss(sp, f0, vo, L, y2, valid), base)
    y3 = y.clone()
    y3[1, 2] += 1.0
    assert float(m.loss(sp, f0, vo, L, y3, valid).detach()) != float(base.detach())
    # trajectory loss: invalid frames are cut out of the model
    mt = _model(loss="trajectory")
    torch.testing.assert_close(mt.loss(sp, f0, vo, L, y2, valid), mt.loss(sp, f0, vo, L, y, valid))
    # the plain masked MSE
    c = torch.zeros(1, 3, 1)
    t = torch.tensor([[[1.0], [2.0], [100.0]]])
    assert float(mge_loss(c, t, torch.tensor([[True, True, False]]), torch.tensor([1.0]))) == pytest.approx(2.5)


def test_global_variance_widens_the_trajectory():
    m = _model().eval()
    sp, f0, vo, L = _batch(B=1, T=40, lengths=(40,))
    plain = m(sp, f0, vo, L).trajectory
    v0 = global_variance(plain)[0]
    m.gv_mean.copy_(v0 * 4)
    m.gv_var.copy_(v0 * 0.01)
    gv = m(sp, f0, vo, L, gv=True).trajectory
    assert bool((global_variance(gv)[0] > 2 * v0).all())


# ------------------------------------------------------------------------------------------------- data


def test_bucket_sampler():
    lengths = [5, 100, 7, 98, 50, 52, 6, 99, 51, 8]
    s = LengthBucketSampler(lengths, batch_size=2, buckets=3, seed=1)
    s.set_epoch(1)
    a = list(s)
    assert sorted(i for b in a for i in b) == list(range(10))
    assert len(a) == len(s)
    for b in a:  # a batch stays within a bucket of similar lengths
        ls = [lengths[i] for i in b]
        assert max(ls) - min(ls) <= 10
    s.set_epoch(1)
    assert list(s) == a
    epochs = []
    for e in range(2, 6):
        s.set_epoch(e)
        epochs.append(list(s))
    assert any(x != a for x in epochs)


def test_select_lip_columns():
    names = ("opening", "protrusion", "d_opening", "d_protrusion", "dd_opening", "dd_protrusion")
    assert select_lip_columns(names, ["opening"]) == [0, 2, 4]
    assert select_lip_columns(names, ["protrusion", "opening"]) == [1, 0, 3, 2, 5, 4]
    with pytest.raises(ValueError, match="width"):
        select_lip_columns(names, ["width"])


# ------------------------------------------------------------------------------------------------- config


@pytest.mark.parametrize("key,value,match", [
    ("hidden", 0, "hidden"),
    ("encoder", "transformer", "encoder"),
    ("head", "mdn", "head"),
    ("loss", "l1", "loss"),
    ("dropout", 1.5, "dropout"),
    ("validation_fraction", 1.0, "validation_fraction"),
    ("conformer_kernel", 4, "conformer_kernel"),
    ("epochs", "ten", "epochs"),
    ("learning_rate", -1.0, "learning_rate"),
    ("no_such_key", 1, "no_such_key"),
])
def test_bad_config_values_are_named(key, value, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict({"model": {"kind": "neural"}, "neural": {key: value}}, "<t>")


def test_conformer_width_must_divide_heads():
    with pytest.raises(ConfigError, match="hidden"):
        config_from_dict({"model": {"kind": "neural"}, "neural": {"encoder": "conformer", "hidden": 10,
                                                                  "conformer_heads": 4}}, "<t>")


def test_shipped_configs():
    from pathlib import Path

    from torchlip.config import load_config

    root = Path(__file__).resolve().parent.parent / "configs"
    a, b = load_config(root / "neural.toml"), load_config(root / "bilstm.toml")
    assert a.model.kind == b.model.kind == "neural"
    assert (a.neural.head, b.neural.head) == ("mlpg", "regression")
    assert a.corpus.test_glob == b.corpus.test_glob == TEST_GLOB
    da, db = a.neural.to_dict(), b.neural.to_dict()
    assert {k for k in da if da[k] != db[k]} == {"head"}
    # every key is documented in neural.toml
    text = (root / "neural.toml").read_text()
    for k in da:
        line = next(line for line in text.splitlines() if line.startswith(k + " "))
        assert "#" in line, k


# ------------------------------------------------------------------------------------------------- training


@pytest.mark.slow
def test_same_seed_same_weights(tmp_path, cache, trained):
    out = tmp_path / "again"
    train_neural(_cfg(cache), out, log=lambda s: None)
    a, b = _weights(trained), _weights(out)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    other = tmp_path / "other"
    train_neural(_cfg(cache, seed=1), other, log=lambda s: None)
    c = _weights(other)
    assert any(not torch.equal(a[k], c[k]) for k in a)


class _Crash(Exception):
    pass


@pytest.mark.parametrize("warp", [0.0, 0.2])
@pytest.mark.slow
def test_resume_gives_the_uninterrupted_model(tmp_path, cache, warp):
    cfg = _cfg(cache, epochs=3, time_warp=warp)
    full = tmp_path / "full"
    train_neural(cfg, full, log=lambda s: None)

    split = tmp_path / "split"

    def crash_after_two(line):
        if line.startswith("epoch 2/"):
            raise _Crash

    with pytest.raises(_Crash):
        train_neural(cfg, split, log=crash_after_two)
    assert checkpoint_path(split).is_file() and not split.exists()  # the model dir appears only at the end
    lines = []
    train_neural(cfg, split, resume=True, log=lines.append)
    assert any("resuming" in s and "epoch 2" in s for s in lines)
    assert sum(s.startswith("epoch ") for s in lines) == 1  # only epoch 3 ran
    a, b = _weights(full), _weights(split)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ha = json.loads((full / "model.json").read_text())["training"]["history"]
    hb = json.loads((split / "model.json").read_text())["training"]["history"]
    assert [(h["train"], h["valid"]) for h in ha] == [(h["train"], h["valid"]) for h in hb]
    assert not checkpoint_path(split).parent.exists() and not checkpoint_path(full).parent.exists()

    # a checkpoint of a different run is refused, naming what differs
    other = tmp_path / "other"
    with pytest.raises(_Crash):
        train_neural(cfg, other, log=crash_after_two)
    with pytest.raises(ValueError, match="hidden"):
        train_neural(_cfg(cache, epochs=3, hidden=8, time_warp=warp), other, resume=True, log=lambda s: None)


def test_time_warp_resamples_every_stream():
    from torchlip.nn.train import time_warp

    T = 21
    ramp = torch.arange(T, dtype=torch.float32)[:, None]
    valid = torch.ones(T, dtype=torch.bool)
    valid[10] = False
    voiced = torch.zeros(T, 3, dtype=torch.bool)
    voiced[5:15] = True
    item = {"id": "u", "speech": ramp.expand(-1, 39).clone(), "lf0": 2 * ramp.expand(-1, 3).clone(),
            "y": -ramp.expand(-1, 2).clone(), "voiced": voiced, "valid": valid}
    assert time_warp(item, 1.0) is item
    out = time_warp(item, 41 / 21)  # 41 frames, every other one halfway between two originals
    assert out["speech"].shape == (41, 39) and out["lf0"].shape == (41, 3) and out["y"].shape == (41, 2)
    torch.testing.assert_close(out["speech"][:, 0], torch.linspace(0, 20, 41))  # linear streams stay linear
    torch.testing.assert_close(out["y"][:, 1], -torch.linspace(0, 20, 41))
    assert out["valid"].tolist() == [not (19 <= t <= 21) for t in range(41)]  # frames touching frame 10
    assert out["voiced"][:, 0].tolist() == [9 <= t <= 28 for t in range(41)]  # nearer frame (ties: later)
    short = time_warp(item, 0.5)
    assert short["speech"].shape[0] == 10 and bool(torch.isfinite(short["speech"]).all())
    with pytest.raises(ConfigError, match="time_warp"):
        config_from_dict({"model": {"kind": "neural"}, "neural": {"time_warp": 0.7}}, "<t>")


@pytest.mark.slow
def test_training_learns(tmp_path, cache):
    """Loss goes down and the opening synthesised for training utterances follows the reference."""
    from torchlip.corpus import FeatureCache, open_corpus
    from torchlip.metrics import correlation

    cfg = _cfg(cache, hidden=32, epochs=12, validation_fraction=0.0, learning_rate=0.01)
    out = tmp_path / "learn"
    train_neural(cfg, out, log=lambda s: None)
    meta = json.loads((out / "model.json").read_text())
    hist = [h["train"] for h in meta["training"]["history"]]
    assert len(hist) == 12 and hist[-1] < 0.5 * hist[0]
    synth = LipSynthesizer.load(out)
    train_c, _ = open_corpus("demo").split(TEST_GLOB)
    fc = FeatureCache(cache, cfg.features.feature_config())
    rs = []
    for u in train_c[:4]:
        f = fc.get(u)
        o = synth.synth_features([f.speech], [f.lf0], [f.lf0_voiced])[0]
        rs.append(float(correlation(f.lips[:, 0], o.trajectory[:, 0])))
    assert min(rs) > 0.3 and sum(rs) / len(rs) > 0.5, rs


# ------------------------------------------------------------------------------------------------- model dirs


@pytest.mark.slow
def test_model_dir_contents(trained):
    meta = json.loads((trained / "model.json").read_text())
    assert meta["format"] == "torchlip.model" and meta["version"] == 1 and meta["kind"] == "neural"
    assert meta["lip_names"] == ["opening", "protrusion"] and meta["frame_rate"] == 100.0
    c = meta["corpus"]
    assert c["root"] == "demo" and c["test_glob"] == TEST_GLOB
    assert len(c["train_ids"]) == 8 and len(c["test_ids"]) == 20
    assert not set(c["test_ids"]) & set(c["train_ids"])
    assert set(meta["training"]["valid_ids"]) <= set(c["train_ids"])
    assert meta["config"]["neural"]["hidden"] == 16
    test = meta["metrics"]["test"]  # evaluate.py's summary of the held-out split
    assert math.isfinite(test["rmse"]["opening"]) and test["n_utterances"] == 20
    assert {"closure_score", "closure_f1", "correlation", "per_utterance_mean"} <= set(test)


@pytest.mark.slow
def test_load_and_synth_a_demo_waveform(trained):
    from torchlip.corpus import open_corpus
    from torchlip.features import load_audio

    synth = LipSynthesizer.load(trained)
    assert isinstance(synth, NeuralLipSynthesizer)
    assert NeuralLipSynthesizer.load(trained).lip_names == ("opening", "protrusion")
    utt = open_corpus("demo")["vtl0131"]
    audio = load_audio(utt.files[0])
    threads = torch.get_num_threads()
    out = synth.synth(audio.waveform, audio.sample_rate)
    assert torch.get_num_threads() == threads  # the model's thread setting is scoped to the call
    T = round(audio.waveform.shape[-1] / audio.sample_rate * 100)
    assert out.trajectory.shape[1] == 2 and abs(out.n_frames - T) <= 3
    assert bool(torch.isfinite(out.trajectory).all()) and out.units == []
    assert out.variance.shape == out.trajectory.shape and bool((out.variance > 0).all())
    # a batch gives the same result as one at a time, and loading again gives identical output
    w2 = audio.waveform[..., : audio.waveform.shape[-1] // 2]
    both = synth.synth([audio.waveform, w2], audio.sample_rate)
    torch.testing.assert_close(both[0].trajectory, out.trajectory, atol=1e-5, rtol=1e-5)
    again = LipSynthesizer.load(trained).synth(audio.waveform, audio.sample_rate)
    assert torch.equal(again.trajectory, out.trajectory)
    # one operation, two names: synth (tensors) and synth_file (a file); the 0.1 names are gone
    assert torch.equal(synth.synth_file(utt.files[0]).trajectory, out.trajectory)
    assert not callable(synth) and not hasattr(synth, "synthesize") and not hasattr(synth, "synthesize_file")


@pytest.mark.parametrize("head", ["mlpg", "regression"])
@pytest.mark.slow
def test_save_load_identical(tmp_path, trained, head):
    meta = json.loads((trained / "model.json").read_text())
    meta["config"]["neural"].update(head=head, hidden=8, layers=2, dropout=0.0, encoder="bigru")
    m = _model(head=head, hidden=8, encoder="bigru").eval()
    m.in_mean.normal_()
    d = tmp_path / head
    save_module_files(d, m, meta, "neural")
    loaded = LipSynthesizer.load(d)
    sp, f0, vo, L = _batch()
    ref = m(sp, f0, vo, L).trajectory
    got = loaded.model(sp, f0, vo, L).trajectory
    assert torch.equal(ref, got)
    res = loaded.synth_features([sp[0]], [f0[0]], [vo[0]])[0]
    torch.testing.assert_close(res.trajectory, ref[0].detach(), atol=1e-5, rtol=1e-5)  # batch of 1 vs 3
    assert (res.variance is None) == (head == "regression")


@pytest.mark.slow
def test_bad_model_dirs_are_refused(tmp_path, trained):
    def copy(name):
        d = tmp_path / name
        shutil.copytree(trained, d)
        return d

    d = copy("garbled")
    (d / "model.json").write_text("{not json")
    with pytest.raises(ModelFormatError, match="JSON"):
        LipSynthesizer.load(d)

    d = copy("foreign")
    (d / "model.json").write_text(json.dumps({"format": "other.tool", "version": 1, "kind": "neural"}))
    with pytest.raises(ModelFormatError, match="not a torchlip model"):
        LipSynthesizer.load(d)

    d = copy("noconfig")
    meta = json.loads((d / "model.json").read_text())
    del meta["config"]
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFormatError, match="config"):
        LipSynthesizer.load(d)

    d = copy("badneural")
    meta = json.loads((d / "model.json").read_text())
    meta["config"]["neural"]["encoder"] = "rnn"
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFormatError, match="encoder") as e:
        LipSynthesizer.load(d)
    assert str(e.value).count(str(d / "model.json")) == 1  # the file named once

    d = copy("mismatch")
    meta = json.loads((d / "model.json").read_text())
    meta["lip_names"] = ["opening"]
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFormatError, match="weights do not fit"):
        LipSynthesizer.load(d)

    d = copy("noweights")
    (d / "model.safetensors").unlink()
    with pytest.raises(ModelFormatError, match="model.safetensors"):
        LipSynthesizer.load(d)

    d = copy("badweights")
    (d / "model.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(ModelFormatError, match="safetensors"):
        LipSynthesizer.load(d)


@pytest.mark.slow
def test_train_py_quiet_silences_the_epoch_bars(tmp_path):
    import subprocess
    import sys

    from fixture_models import REPO

    r = subprocess.run([sys.executable, str(REPO / "train.py"), "--config", str(REPO / "configs" / "bilstm.toml"),
                        "--out", str(tmp_path / "m"), "--quiet", "--no-eval", "--set", "corpus.max_utterances=6",
                        "--set", "neural.epochs=1", "--set", "neural.hidden=8", "--set", "neural.layers=1",
                        "--set", f'features.cache="{tmp_path / "cache"}"'], capture_output=True, text=True,
                       cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "epoch 1/1" in r.stdout  # the log line
    assert "batch/s" not in r.stderr and "s/batch" not in r.stderr and "epoch 1/1:" not in r.stderr  # no bar


def test_correlation_loss_against_numpy():
    from torchlip.nn.functional import correlation_loss

    g = torch.Generator().manual_seed(5)
    B, T, D = 3, 40, 2
    y = torch.randn(B, T, D, generator=g, dtype=torch.float64).cumsum(1)
    c = y + torch.randn(B, T, D, generator=g, dtype=torch.float64)
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[0, 30:] = False  # padding / missing lips
    valid[1, 5:9] = False
    valid[2, 1:] = False  # one valid frame: left out
    want = []
    for b in range(2):
        m = valid[b].numpy()
        for d in range(D):
            want.append(1.0 - np.corrcoef(c[b, m, d].numpy(), y[b, m, d].numpy())[0, 1])
    got = correlation_loss(c, y, valid, eps=0.0)
    assert float(got) == pytest.approx(float(np.mean(want)), abs=1e-12)
    c2 = torch.where(valid[..., None], c, torch.full_like(c, 1e6))  # invalid frames do not count
    assert float(correlation_loss(c2, y, valid, eps=0.0)) == pytest.approx(float(got), abs=1e-9)
    assert float(correlation_loss(3.0 * y - 7.0, y, valid)) == pytest.approx(0.0, abs=1e-6)  # offset and scale free
    still = torch.zeros_like(y, requires_grad=True)
    flat = correlation_loss(still, y, valid)  # a still output: r = 0, finite gradients
    flat.backward()
    assert float(flat.detach()) == pytest.approx(1.0) and bool(torch.isfinite(still.grad).all())
    assert float(correlation_loss(c, y, torch.zeros(B, T, dtype=torch.bool))) == 0.0
    with pytest.raises(ConfigError, match="correlation_weight"):
        config_from_dict({"model": {"kind": "neural"}, "neural": {"correlation_weight": 0.5, "loss": "trajectory"}},
                         "<t>")
