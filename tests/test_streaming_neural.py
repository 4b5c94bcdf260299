"""Streaming neural models (torchlip.streaming.neural): the unidirectional encoder with a bounded lookahead
against its own definition, the stream against the offline synthesizer of the same model, block sizes,
latency, mixed ensembles, and the offline model with this encoder trained and loaded."""

import math

import numpy as np
import pytest
import torch

from torchlip.corpus import open_corpus
from torchlip.features import load_audio
from torchlip.features.frontend import FeatureConfig, waveform_features
from torchlip.nn import NeuralConfig, NeuralLipModel, NeuralLipSynthesizer
from torchlip.nn.encoders import DelayedRecurrentEncoder, extend_last
from torchlip.streaming import NotStreamableError, StageLags, StreamLags, stream

SR = 16000


@pytest.fixture(scope="module")
def audio():
    """A demo utterance's audio at 16 kHz (about 1.7 s of real speech), cut to 1.2 s to keep the tests fast."""
    a = load_audio(open_corpus("demo")["vtl0131"].files[0])
    w = a.waveform if a.waveform.dim() == 1 else a.waveform.mean(0)
    from torchlip.features.audio import resample

    return resample(w.float(), a.sample_rate, SR)[: int(1.2 * SR)]


def _neural(audio, encoder="lstm", lookahead=3, head="regression", gv=False, seed=0):
    """A neural model with random weights and its input normalisation fitted on the test audio."""
    torch.manual_seed(seed)
    cfg = NeuralConfig(encoder=encoder, lookahead=lookahead, head=head, hidden=8, layers=2, dropout=0.0,
                       global_variance=gv)
    fc = FeatureConfig()
    m = NeuralLipModel(2, cfg, fc.windows, fc.speech_dim, fc.lf0_dim)
    s = waveform_features(audio, SR, fc)
    m.in_mean.copy_(torch.cat([s.speech.mean(0), s.lf0[s.lf0_voiced[:, 0], 0].mean().repeat(3)]))
    m.in_std.copy_(torch.cat([s.speech.std(0), torch.ones(3)]).clamp_min(1e-3))
    m.out_mean.copy_(torch.tensor([10.0, 50.0, 0.0, 0.0, 0.0, 0.0]))
    m.out_std.copy_(torch.tensor([3.0, 2.0, 0.8, 0.5, 0.4, 0.3]))
    m.gv_mean.copy_(torch.tensor([6.0, 2.0]))
    m.gv_var.copy_(torch.tensor([4.0, 1.0]))
    synth = NeuralLipSynthesizer(m.eval(), fc, ("opening", "width"), 100.0)
    synth.speech_margin = None  # offline: the whole input as one piece, as the stream sees it
    return synth


def _run(s, x, block):
    """Push ``x`` in blocks (an int or "random"), flush: the trajectory and, per push, (samples in, frames out)."""
    x = x.numpy()
    sizes = np.random.default_rng(2).integers(0, 700, len(x)) if block == "random" else np.full(len(x), block)
    ends = np.minimum(np.cumsum(sizes), len(x))
    ends = ends[: int(np.searchsorted(ends, len(x))) + 1]
    frames = [s.push(x[a:b]) for a, b in zip(np.concatenate([[0], ends[:-1]]), ends)]
    marks = list(zip(ends.tolist(), np.cumsum([len(f) for f in frames]).tolist()))
    return torch.cat([f.trajectory for f in frames] + [s.flush().trajectory]), marks


# ------------------------------------------------------------------------------------------------ the encoder


@pytest.mark.parametrize("kind", ["lstm", "gru"])
def test_delayed_encoder_reads_no_more_than_its_lookahead(kind):
    torch.manual_seed(0)
    enc = DelayedRecurrentEncoder(5, 6, 2, 0.0, kind, lookahead=3).eval()
    x = torch.randn(2, 11, 5)
    lengths = torch.tensor([11, 7])
    with torch.no_grad():
        y = enc(x, lengths)
        # the definition: the RNN over the sequence and 3 repeats of its last frame, read 3 steps late
        for b, T in enumerate(lengths.tolist()):
            seq = torch.cat([x[b, :T], x[b, T - 1:T].repeat(3, 1)])
            ref, _ = enc.rnn(seq[None])
            torch.testing.assert_close(y[b, :T], ref[0, 3:], rtol=0, atol=1e-6)
        assert bool((y[1, 7:] == 0).all())  # padding stays zero
        # changing frame t + 4 and later leaves frames <= t alone; frame t + 3 changes frame t
        x2 = x.clone()
        x2[0, 8:] += 1.0
        y2 = enc(x2, lengths)
        torch.testing.assert_close(y2[0, :5], y[0, :5], rtol=0, atol=0)
        assert float((y2[0, 5] - y[0, 5]).abs().max()) > 1e-4
    ext = extend_last(x, lengths, 2)
    assert ext.shape == (2, 13, 5) and torch.equal(ext[1, 7], x[1, 6]) and torch.equal(ext[1, 8], x[1, 6])
    assert bool((ext[1, 9:] == 0).all())


@pytest.mark.parametrize("kind", ["lstm", "gru"])
def test_numpy_steps_are_the_torch_rnn(kind):
    from torchlip.streaming.neural import rnn_steps, rnn_weights

    torch.manual_seed(1)
    rnn = {"lstm": torch.nn.LSTM, "gru": torch.nn.GRU}[kind](5, 7, num_layers=2, batch_first=True)
    x = torch.randn(3, 9, 5)
    with torch.no_grad():
        ref, ref_state = rnn(x)
        w = rnn_weights(rnn)
        a, st = rnn_steps(w, kind == "lstm", x[:, :4].numpy(), None)  # in two pieces, the state carried
        b, st = rnn_steps(w, kind == "lstm", x[:, 4:].numpy(), st)
    np.testing.assert_allclose(np.concatenate([a, b], 1), ref.numpy(), rtol=0, atol=1e-5)
    for got, want in zip(st if kind == "lstm" else (st,), ref_state if kind == "lstm" else (ref_state,)):
        np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=1e-5)


def test_config_keeps_the_bilstm_by_default_and_checks_the_lookahead():
    cfg = NeuralConfig()
    assert cfg.encoder == "bilstm" and cfg.lookahead == 0
    with pytest.raises(ValueError, match="lookahead.*unidirectional"):
        NeuralConfig(encoder="bilstm", lookahead=2).validate()
    with pytest.raises(ValueError, match="lookahead"):
        NeuralConfig(encoder="lstm", lookahead=-1).validate()
    m = NeuralLipModel(2, NeuralConfig(encoder="lstm", lookahead=4, hidden=8))
    assert isinstance(m.encoder, DelayedRecurrentEncoder) and m.encoder.out_dim == 8


# ------------------------------------------------------------------------------------------------ the stream


@pytest.mark.parametrize("encoder,head,gv", [("lstm", "regression", False), ("gru", "mlpg", False),
                                             ("lstm", "mlpg", True)])
def test_whole_input_reproduces_offline(audio, encoder, head, gv):
    synth = _neural(audio, encoder, 3, head, gv)
    off = synth.synth(audio, SR).trajectory
    s = stream(synth, SR, None)
    assert math.isinf(s.latency)
    tr, marks = _run(s, audio, 480)
    assert all(n == 0 for _, n in marks)
    assert tr.shape == off.shape
    torch.testing.assert_close(tr, off, rtol=0, atol=2e-3)


def _stream_features(synth, audio, lg):
    """The streaming front end's own frames (its greedy pitch path included) through the feature windows and
    MSD streams of :func:`waveform_features`: ``(speech, lf0, voiced)``."""
    from torchlip.features.f0 import f0_msd_streams
    from torchlip.streaming.frontend import StreamingFrontEnd
    from torchlip.windows import apply_windows

    fe = StreamingFrontEnd(synth.feature_config, analysis=lg.analysis, loud_lag=lg.loudness, path_lag=lg.path)
    x = audio.numpy()
    fr = [fe.push(x[i: i + 160]) for i in range(0, len(x), 160)] + [fe.flush()]
    ceps = torch.from_numpy(np.concatenate([f.ceps for f in fr]))
    f0 = torch.from_numpy(np.concatenate([f.f0 for f in fr]))
    voiced = torch.from_numpy(np.concatenate([f.voiced for f in fr]))
    msd = f0_msd_streams(f0, voiced, synth.feature_config.windows)
    return apply_windows(ceps, synth.feature_config.windows), msd.values, msd.voiced


def _offline_of_stream_front_end(synth, audio, lg):
    """The offline network on the streaming front end's own frames."""
    speech, lf0, voiced = _stream_features(synth, audio, lg)
    return synth.synth_features([speech], [lf0], [voiced])[0].trajectory


@pytest.mark.parametrize("head", ["regression", "mlpg"])
def test_enough_lookahead_for_the_encoder_is_offline_exactly(audio, head):
    # the windows' frame and all L = 4 frames in budget: every frame is the offline network's on the same
    # front-end frames (the MLPG head's window waits for the end here, so that the encoder alone is compared)
    synth = _neural(audio, "lstm", 4, head)
    lg = StreamLags(analysis=400, stages=StageLags(context=5, mlpg=1 << 30 if head == "mlpg" else 0))
    s = stream(synth, SR, lags=lg)
    tr, marks = _run(s, audio, 160)
    if head == "regression":
        assert s.latency == pytest.approx((400 + 5 * 160) / SR) and marks[-1][1] > 0
    torch.testing.assert_close(tr, _offline_of_stream_front_end(synth, audio, lg), rtol=0, atol=2e-3)


@pytest.mark.parametrize("lookahead", [0.1, 0.03])
@pytest.mark.parametrize("head", ["regression", "mlpg"])
def test_block_sizes_give_identical_frames(audio, lookahead, head):
    synth = _neural(audio, "lstm", 5, head, gv=head == "mlpg")
    ref = None
    for block in (160, 4096, "random", 37):
        tr, _ = _run(stream(synth, SR, lookahead), audio, block)
        if ref is None:
            ref = tr
        torch.testing.assert_close(tr, ref, rtol=0, atol=1e-4)
    assert ref.shape == (1 + len(audio) // 160, 2) and torch.isfinite(ref).all()


@pytest.mark.parametrize("lookahead", [0.1, 0.05, 0.02])
def test_frames_come_out_within_the_latency(audio, lookahead):
    synth = _neural(audio, "lstm", 6, "regression")
    s = stream(synth, SR, lookahead)
    assert 0 < s.latency <= lookahead + 1e-9
    lat = int(round(s.latency * SR))
    tr, marks = _run(s, audio, "random")
    for n_in, n_out in marks:
        due = min((n_in - lat) // 160 + 1, 1 + n_in // 160) if n_in >= lat else 0
        assert n_out == max(due, 0), (n_in, n_out, due)
    ad = s._adapter
    if lookahead == 0.02:  # no frame of future left: the windows and the encoder read the last frame repeated
        assert (ad.w_lag, ad.e_lag) == (0, 0) and torch.isfinite(tr).all()
        return
    # with the encoder's whole lookahead in budget (100 ms: the window's frame and 6), the frames are offline's
    if lookahead == 0.1:
        assert (ad.w_lag, ad.e_lag) == (1, 6)
        torch.testing.assert_close(tr, _offline_of_stream_front_end(synth, audio, s.lags), rtol=0, atol=2e-3)
        return
    # shorter (50 ms: the window's frame and e < 6 of the encoder's): frame t is the network's output after
    # inputs x_0 .. x_{t+e} and 6 - e repeats of x_{t+e}, the network run afresh on that sequence per frame
    from torchlip.nn.functional import normalize_inputs

    e = ad.e_lag
    assert ad.w_lag == 1 and 0 < e < 6
    m = synth.model
    speech, lf0, voiced = _stream_features(synth, audio, s.lags)
    X = normalize_inputs(speech, lf0, voiced, m.in_mean, m.in_std)
    T = X.shape[0]
    with torch.no_grad():
        for t in range(0, T, 7):
            j = min(t + e, T - 1)
            seq = torch.cat([X[: j + 1], X[j: j + 1].repeat(6 - (j - t), 1)])
            h, _ = m.encoder.rnn(seq[None])
            ref = m.out_mean[:2] + m.static_scale * m.head(h[0, -1])
            torch.testing.assert_close(tr[t], ref, rtol=0, atol=2e-3)


@pytest.fixture(scope="module")
def trained_mixed(tmp_path_factory):
    """A tiny ensemble of one joint model and one neural model with the streaming encoder, trained on the demo
    corpus (the neural member through train_neural, as every neural model is trained)."""
    from torchlip.config import config_from_dict
    from torchlip.ensemble.train import train_ensemble

    tmp = tmp_path_factory.mktemp("stream-neural")
    cfg = config_from_dict({
        "model": {"kind": "ensemble"},
        "corpus": {"root": "demo", "test_glob": ["vtl014[01]"], "max_utterances": 10},
        "features": {"cache": str(tmp / "cache"), "motion": ["opening", "protrusion"]},
        "ensemble": {"members": ["joint", "neural"], "seeds": 1, "weights": [0.5, 0.5], "spread": "gv", "workers": 1},
        "joint": {"components": 4, "context": 2, "pca": 8, "iterations": 25, "hmm_iterations": 2},
        "neural": {"encoder": "lstm", "lookahead": 2, "hidden": 8, "layers": 2, "head": "regression", "epochs": 3,
                   "batch_size": 4, "buckets": 1, "validation_fraction": 0.2, "patience": 0, "progress": False}},
        "<test>")
    train_ensemble(cfg, tmp / "ens", log=lambda s: None, progress=False)
    return tmp / "ens"


@pytest.mark.slow
def test_trained_lstm_member_and_mixed_ensemble_stream(trained_mixed, audio):
    import json

    from torchlip.synthesis import LipSynthesizer

    ens = LipSynthesizer.load(trained_mixed)
    kinds = [m.kind for m in ens.members]
    assert kinds == ["joint", "neural"]
    neural = ens.members[1]
    cfg = json.loads((trained_mixed / "members" / "neural-0" / "model.json").read_text())["config"]["neural"]
    assert cfg["encoder"] == "lstm" and cfg["lookahead"] == 2
    assert isinstance(neural.model.encoder, DelayedRecurrentEncoder) and neural.model.encoder.lookahead == 2
    again = LipSynthesizer.load(trained_mixed / "members" / "neural-0")
    torch.testing.assert_close(again.synth(audio, SR).trajectory, neural.synth(audio, SR).trajectory, rtol=0, atol=0)
    for synth in (neural, ens):
        synth.speech_margin = None
        off = synth.synth(audio, SR).trajectory
        whole, _ = _run(stream(synth, SR, None), audio, 800)
        torch.testing.assert_close(whole, off, rtol=0, atol=5e-3)
        a, marks = _run(stream(synth, SR, 0.1), audio, 160)
        b, _ = _run(stream(synth, SR, 0.1), audio, "random")
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4)
        assert a.shape == off.shape and float(np.corrcoef(a[:, 0], off[:, 0])[0, 1]) > 0.5
    # the ensemble's latency is its slowest member's; its frames are out by then
    s = stream(ens, SR, 0.1)
    assert s.latency <= 0.1 and s.latency == pytest.approx(max(
        stream(m, SR, lags=s.lags).latency for m in ens.members))
    # fused per frame: with spread "none", the joint member's and the neural member's streams averaged
    from torchlip.ensemble.synthesizer import EnsembleLipSynthesizer

    plain = EnsembleLipSynthesizer(ens.members, [0.5, 0.5], "none")
    lg = stream(ens, SR, 0.1).lags
    fused, _ = _run(stream(plain, SR, lags=lg), audio, 160)
    alone = sum(_run(stream(m, SR, lags=lg), audio, 160)[0] for m in ens.members) / 2
    torch.testing.assert_close(fused, alone, rtol=0, atol=1e-4)


def test_bidirectional_encoders_are_refused(audio):
    for enc in ("bilstm", "bigru"):
        synth = _neural(audio, enc, 0)
        with pytest.raises(NotStreamableError, match=f"{enc}.*cannot stream.*lstm"):
            stream(synth)
