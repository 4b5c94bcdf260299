"""Streaming synthesis (torchlip.streaming): the stream against the offline synthesizer, its stages against
their offline counterparts and dense oracles, block-size independence, latency, flush and the errors."""

import math

import numpy as np
import pytest
import torch

import torchlip
from torchlip.features.audio import resample
from torchlip.features.frontend import FeatureConfig, waveform_features
from torchlip.functional import forward_backward, mlpg
from torchlip.joint import functional as JF
from torchlip.joint.config import JointConfig
from torchlip.joint.model import JointDensityModel, speech_statics
from torchlip.joint.synthesizer import JointLipSynthesizer
from torchlip.streaming import NotStreamableError, stream
from torchlip.streaming.frontend import StreamingCepstrum, StreamingFrontEnd
from torchlip.streaming.mlpg import RunningScale, SlidingMLPG, window_solve
from torchlip.streaming.posteriors import fixed_lag_posteriors
from torchlip.streaming.resample import StreamingResampler
from torchlip.windows import DELTA_WINDOWS

from mlpg_oracle import dense_normal_equations

SR = 16000


def _speech(seconds=1.6, seed=0, sr=SR):
    """A voiced harmonic signal with a rising F0, a pause and noise: pitch, cepstra and voicing all change."""
    g = torch.Generator().manual_seed(seed)
    n = int(seconds * sr)
    t = torch.arange(n, dtype=torch.float64) / sr
    f0 = 110 + 60 * t / seconds
    phase = 2 * math.pi * torch.cumsum(f0, 0) / sr
    x = sum((0.5 / k) * torch.sin(k * phase) for k in range(1, 12))
    env = ((t > 0.15) & (t < 0.7)) | ((t > 0.95) & (t < seconds - 0.1))
    x = x * env * (0.6 + 0.4 * torch.sin(2 * math.pi * 3 * t))
    x = x + 0.01 * torch.randn(n, generator=g, dtype=torch.float64)
    return (0.3 * x).float()


def _joint_synth(transitions="ergodic", gv=True, context=3, seed=0, audio=None):
    """A joint model with random, valid parameters (no training): standardisation and PCA fitted on the
    test audio's statics, a random full-covariance mixture and ergodic transitions."""
    g = torch.Generator().manual_seed(seed)
    fc = FeatureConfig()
    cfg = JointConfig(context=context, pca=8, components=4, transitions=transitions, global_variance=gv)
    m = JointDensityModel(2, cfg, fc.n_ceps + 3, DELTA_WINDOWS)
    s = waveform_features(_speech() if audio is None else audio, SR, fc)
    x = speech_statics(s.speech, s.lf0, s.lf0_voiced, fc.n_ceps)
    m.in_mean.copy_(x.mean(0))
    m.in_std.copy_(x.std(0).clamp_min(1e-3))
    xs = JF.context_frames((x - m.in_mean) / m.in_std, context, 1)
    mean, comp, scale = JF.fit_pca(xs, 8)
    m.pca_mean.copy_(mean)
    m.pca_components.copy_(comp)
    m.pca_scale.copy_(scale)
    M, F = 4, 8 + 6
    B = torch.randn(M, F, F, generator=g, dtype=torch.float64) * 0.3
    m.covariances.copy_(B @ B.transpose(-1, -2) + torch.eye(F, dtype=torch.float64))
    m.means.copy_(torch.randn(M, F, generator=g, dtype=torch.float64))
    m.log_weights.copy_(torch.log_softmax(torch.randn(M, generator=g, dtype=torch.float64), 0))
    A = torch.rand(M, M, generator=g, dtype=torch.float64) + 4 * torch.eye(M, dtype=torch.float64)
    m.log_transitions.copy_(torch.log(A / A.sum(1, keepdim=True)))
    m.log_initial.copy_(torch.full((M,), -math.log(M), dtype=torch.float64))
    m.out_mean.copy_(torch.tensor([10.0, 50.0, 0, 0, 0, 0], dtype=torch.float64))
    m.out_std.copy_(torch.tensor([3.0, 2.0, 1.0, 1.0, 0.5, 0.5], dtype=torch.float64))
    m.gv_mean.copy_(torch.tensor([6.0, 2.0], dtype=torch.float64))
    m.gv_variance.copy_(torch.tensor([4.0, 1.0], dtype=torch.float64))
    m.refresh()
    synth = JointLipSynthesizer(m, fc, ("opening", "width"), 100.0, meta={"lip_calibration": {"opening": {}}})
    synth.speech_margin = None  # offline: the whole input as one piece, as the stream sees it
    return synth


def _run(s, x, block):
    """Push ``x`` in blocks (an int, or "random"), flush; the frames and, per push, (samples in, frames out)."""
    x = x.numpy() if isinstance(x, torch.Tensor) else x
    rng = np.random.default_rng(1)
    outs, marks, i, n_out = [], [], 0, 0
    while i < len(x):
        n = int(rng.integers(0, 900)) if block == "random" else block
        f = s.push(x[i: i + n])
        i += n
        n_out += len(f)
        outs.append(f)
        marks.append((min(i, len(x)), n_out))
    outs.append(s.flush())
    return outs, marks


def _traj(outs):
    return torch.cat([o.trajectory for o in outs])


# ------------------------------------------------------------------------------------------------ front end


def test_frontend_matches_offline_features():
    x = _speech(1.0)
    off = waveform_features(x, SR)
    for lag in (1 << 30, 0):
        fe = StreamingFrontEnd(FeatureConfig(), loud_lag=lag, path_lag=lag)
        parts = [fe.push(x[i: i + 300].numpy()) for i in range(0, len(x), 300)] + [fe.flush()]
        ceps = torch.from_numpy(np.concatenate([p.ceps for p in parts]))
        f0 = torch.from_numpy(np.concatenate([p.f0 for p in parts]))
        v = torch.from_numpy(np.concatenate([p.voiced for p in parts]))
        assert ceps.shape == (off.speech.shape[0], 13)
        # the cepstra read no future beyond their window: the offline numbers at any lag (float32 rounding)
        torch.testing.assert_close(ceps, off.speech[:, :13], rtol=1e-5, atol=2e-3)
        if lag:  # the pitch path with the whole input in view: the offline track, exactly
            assert torch.equal(v, off.lf0_voiced[:, 0])
            torch.testing.assert_close(torch.log(f0[v]), off.lf0[v, 0], rtol=0, atol=1e-6)
        else:  # greedy decisions: most frames agree
            assert float((v == off.lf0_voiced[:, 0]).float().mean()) > 0.9


def test_cepstrum_of_a_signal_shorter_than_one_window():
    from torchlip.features.speech import mel_cepstrum

    x = _speech(0.012)  # 192 samples: torch.stft pads with zeros, not by reflection
    c = StreamingCepstrum(SR)
    assert c.push(x.numpy()).shape == (0, 13)
    torch.testing.assert_close(torch.from_numpy(c.flush()), mel_cepstrum(x, SR), rtol=1e-5, atol=1e-3)


def test_resampler_matches_offline():
    x = _speech(0.5, sr=48000)
    r = StreamingResampler(48000, SR)
    rng = np.random.default_rng(0)
    out, i = [], 0
    while i < len(x):
        n = int(rng.integers(0, 2000))
        out.append(r.push(x[i: i + n].numpy()))
        i += n
    out.append(r.flush())
    y = torch.from_numpy(np.concatenate(out))
    torch.testing.assert_close(y, resample(x, 48000, SR), rtol=0, atol=1e-5)


# ------------------------------------------------------------------------------------------------ stages


def test_fixed_lag_posteriors_against_forward_backward_of_the_prefix():
    g = torch.Generator().manual_seed(0)
    T, M = 30, 5
    le = torch.randn(T, M, generator=g, dtype=torch.float64) * 3
    A = torch.log_softmax(torch.randn(M, M, generator=g, dtype=torch.float64), 1)
    pi = torch.log_softmax(torch.randn(M, generator=g, dtype=torch.float64), 0)
    full = forward_backward(le[None], A, pi).state_posteriors[0]
    torch.testing.assert_close(fixed_lag_posteriors(le, A, pi, T), full, rtol=0, atol=1e-10)
    lag = 3
    got = fixed_lag_posteriors(le, A, pi, lag)
    for t in range(T):  # oracle: offline forward-backward of frames 0 .. t + lag
        b = min(t + lag, T - 1)
        ref = forward_backward(le[None, : b + 1], A, pi).state_posteriors[0, t]
        torch.testing.assert_close(got[t], ref, rtol=0, atol=1e-10)


def test_sliding_mlpg_against_dense_conditional_solves():
    g = torch.Generator().manual_seed(0)
    T, D = 40, 2
    mean = torch.randn(T, 3 * D, generator=g, dtype=torch.float64)
    prec = torch.rand(T, 3 * D, generator=g, dtype=torch.float64) + 0.1
    whole = SlidingMLPG(D, DELTA_WINDOWS, lag=T)
    c_all = np.concatenate([whole.push(mean.numpy(), prec.numpy()), whole.flush()])
    torch.testing.assert_close(torch.from_numpy(c_all), mlpg(mean, prec), rtol=0, atol=1e-10)
    lag = 4
    s = SlidingMLPG(D, DELTA_WINDOWS, lag=lag)
    got = np.concatenate([s.push(mean[i: i + 7].numpy(), prec[i: i + 7].numpy()) for i in range(0, T, 7)] + [s.flush()])
    assert got.shape == (T, D)
    for d in range(D):
        cols = [d, D + d, 2 * D + d]
        for t in range(T - lag - 1):  # oracle: the dense system of frames 0 .. t + lag, the past fixed to the output
            R, r, _ = dense_normal_equations(mean[: t + lag + 1, cols], prec[: t + lag + 1, cols], DELTA_WINDOWS)
            past = torch.from_numpy(got[:t, d])
            rhs = r[t:] - R[t:, :t] @ past
            ref = torch.linalg.solve(R[t:, t:], rhs)[0]
            assert abs(float(ref) - got[t, d]) < 1e-9
    # the flush solves the rest at once: the conditional mode given the given-out past
    t = T - lag
    R, r, _ = dense_normal_equations(mean[:, [0, 2, 4]], prec[:, [0, 2, 4]], DELTA_WINDOWS)
    ref = torch.linalg.solve(R[t:, t:], r[t:] - R[t:, :t] @ torch.from_numpy(got[:t, 0]))
    torch.testing.assert_close(torch.from_numpy(got[t:, 0]), ref, rtol=0, atol=1e-9)
    # window_solve without a fixed past is MLPG
    torch.testing.assert_close(torch.from_numpy(window_solve(mean.numpy(), prec.numpy(), DELTA_WINDOWS)), mlpg(mean, prec),
                               rtol=0, atol=1e-10)


def test_running_scale_is_the_formula():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(50, 2, generator=g, dtype=torch.float64) * torch.tensor([2.0, 0.5], dtype=torch.float64) + 3
    target = np.array([9.0, 1.0])
    y = RunningScale(target, prior=10).push(x.numpy())
    for t in (0, 7, 49):
        m = x[: t + 1].mean(0).numpy()
        v = (((x[: t + 1].numpy() - m) ** 2).sum(0) + 10 * target) / (t + 1 + 10)
        np.testing.assert_allclose(y[t], m + np.sqrt(target / v) * (x[t].numpy() - m), rtol=1e-12)


# ------------------------------------------------------------------------------------------------ the stream


@pytest.mark.parametrize("transitions,gv", [("ergodic", True), ("none", False)])
def test_whole_utterance_lookahead_reproduces_offline(transitions, gv):
    x = _speech()
    synth = _joint_synth(transitions, gv)
    off = synth.synth(x, SR).trajectory
    s = stream(synth, sample_rate=SR, lookahead=None)
    assert math.isinf(s.latency)
    outs, marks = _run(s, x, 160)
    assert all(n == 0 for _, n in marks)  # nothing before the end of the input
    torch.testing.assert_close(_traj(outs), off, rtol=0, atol=5e-3)


def test_other_sample_rate_reproduces_offline():
    x = _speech(1.0, sr=48000)
    synth = _joint_synth(audio=resample(x, 48000, SR))
    off = synth.synth(x, 48000).trajectory
    outs, _ = _run(stream(synth, sample_rate=48000, lookahead=None), x, 480)
    torch.testing.assert_close(_traj(outs), off, rtol=0, atol=5e-3)


@pytest.mark.parametrize("lookahead", [0.1, 0.02])
def test_block_sizes_give_identical_frames(lookahead):
    x = _speech(0.6)
    synth = _joint_synth()
    ref = None
    for block in (160, 4096, "random", 1):
        outs, _ = _run(stream(synth, SR, lookahead), x[:4800] if block == 1 else x, block)
        if block == 1:  # one sample at a time: the first 0.3 s (the frames that are out by then)
            tr = _traj(outs)[: len(_traj(outs)) - len(outs[-1])]
            torch.testing.assert_close(tr, ref[: len(tr)], rtol=0, atol=1e-4)
            continue
        tr = _traj(outs)
        if ref is None:
            ref = tr
        else:
            torch.testing.assert_close(tr, ref, rtol=0, atol=1e-4)
        starts = [o.start for o in outs]
        assert starts == sorted(starts) and starts[0] == 0


def test_long_input_in_large_blocks_gives_identical_frames():
    """Past the bookkeeping's pruning (over 64 frames held): an ergodic model's predicted MLPG tail reads the
    posterior of each window's last frame whatever the block size (a block of 1 s brings 100 frames at once)."""
    x = _speech(3.0)
    synth = _joint_synth()
    ref = _traj(_run(stream(synth, SR, 0.1), x, 160)[0])
    assert ref.shape[0] > 256
    for block in (1600, 16000, "random"):
        torch.testing.assert_close(_traj(_run(stream(synth, SR, 0.1), x, block)[0]), ref, rtol=0, atol=1e-4)


def test_frames_come_out_within_the_latency_and_flush_gives_the_rest():
    x = _speech()
    synth = _joint_synth()
    s = stream(synth, SR, 0.1)
    assert 0 < s.latency <= 0.1
    lat = int(round(s.latency * SR))
    outs, marks = _run(s, x, "random")
    for n_in, n_out in marks:
        due = min((n_in - lat) // 160 + 1, 1 + n_in // 160) if n_in >= lat else 0
        assert n_out == max(due, 0), (n_in, n_out, due)  # every frame whose audio + latency is in, no more
    total = 1 + len(x) // 160
    tr = _traj(outs)
    assert tr.shape == (total, 2) and torch.isfinite(tr).all()
    assert len(outs[-1]) == total - marks[-1][1]
    times = torch.cat([o.times for o in outs])
    torch.testing.assert_close(times, torch.arange(total, dtype=torch.float64) / 100)
    assert outs[-1].names == ("opening", "width") and s.names == ("opening", "width") and s.frame_rate == 100.0
    assert s.calibration == {"opening": {}}
    # at 48 kHz the resampler's latency is part of s.latency: every frame is out once its audio + latency is in
    x48 = resample(x, SR, 48000)
    s48 = stream(synth, 48000, 0.1)
    assert s48.latency <= 0.1
    _, marks48 = _run(s48, x48, "random")
    for n_in, n_out in marks48:
        due = sum(1 for t in range(1 + (n_in * SR // 48000) // 160) if t / 100 + s48.latency <= n_in / 48000 - 1e-9)
        assert n_out >= due, (n_in, n_out, due)
    # the streamed trajectory follows the offline one
    off = synth.synth(x, SR).trajectory
    assert float(np.corrcoef(tr[:, 0], off[:, 0])[0, 1]) > 0.5


def test_lookahead_split_and_session_statistics():
    from torchlip.streaming import allocate_lags

    synth = _joint_synth()
    for la in (0.02, 0.05, 0.1, 0.2, 1.0):
        lg = allocate_lags(la, synth)
        s = stream(synth, SR, la)
        assert s.latency <= la + 1e-9
        # the latency is the sum of the stages' lags: the pitch analysis, then whole frames
        assert s.latency == pytest.approx((lg.analysis + 160 * (lg.loudness + lg.path + lg.stages.total)) / SR)
        assert lg.stages.context <= 3
        assert stream(synth, 48000, la).latency <= la + 1e-9  # the resampler's latency included
    x1, x2 = _speech(0.6, seed=1), _speech(0.8, seed=2)
    s = stream(synth, SR, 0.1)
    _run(s, x1, 160)
    s.reset(keep_statistics=True)  # one session: the running GV statistics go on
    carried = _traj(_run(s, x2, 160)[0])
    s.reset(keep_statistics=False)
    fresh = _traj(_run(s, x2, 160)[0])
    torch.testing.assert_close(fresh, _traj(_run(stream(synth, SR, 0.1), x2, 160)[0]), rtol=0, atol=1e-6)
    assert float((carried - fresh).abs().max()) > 1e-3


def test_ensemble_of_joint_members_streams():
    from torchlip.ensemble.synthesizer import EnsembleLipSynthesizer

    x = _speech(0.6)
    members = [_joint_synth(seed=0), _joint_synth(seed=1)]
    for spread in ("gv", "members", "none"):
        ens = EnsembleLipSynthesizer(members, [0.6, 0.4], spread)
        ens.speech_margin = None
        off = ens.synth(x, SR).trajectory
        outs, _ = _run(stream(ens, SR, None), x, 160)
        torch.testing.assert_close(_traj(outs), off, rtol=0, atol=5e-3)
        a = _traj(_run(stream(ens, SR, 0.1), x, 160)[0])
        b = _traj(_run(stream(ens, SR, 0.1), x, "random")[0])
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4)
        assert a.shape == off.shape
    # one MLPG over the members side by side (and the HMM's predicted tail) = each member streamed alone, averaged
    from torchlip.streaming import StageLags, StreamLags

    lg = StreamLags(401, 0, 0, StageLags(0, 2, 0, 3, 10))
    ens = EnsembleLipSynthesizer(members, [0.5, 0.5], "none")
    fused = _traj(_run(stream(ens, SR, lags=lg), x, 160)[0])
    alone = sum(_traj(_run(stream(m, SR, lags=lg), x, 160)[0]) for m in members) / 2
    torch.testing.assert_close(fused, alone, rtol=0, atol=1e-4)


def test_kinds_that_cannot_stream_say_why():
    from torchlip.nn.config import NeuralConfig
    from torchlip.nn.model import NeuralLipModel
    from torchlip.nn.synthesizer import NeuralLipSynthesizer

    neural = NeuralLipSynthesizer(NeuralLipModel(2, NeuralConfig(hidden=4, layers=1)), FeatureConfig(), ("opening", "width"), 100.0)
    with pytest.raises(NotStreamableError, match="bilstm.*cannot stream.*whole utterance"):
        stream(neural)
    synth = _joint_synth()
    synth.model.config.normalize = "utterance"
    with pytest.raises(NotStreamableError, match="normalize.*whole utterance"):
        stream(synth)
    from torchlip.ensemble.synthesizer import EnsembleLipSynthesizer

    with pytest.raises(NotStreamableError, match="neural"):
        stream(EnsembleLipSynthesizer([_joint_synth(), neural], [0.5, 0.5], "none"))
    from torchlip.system.synthesizer import HMMLipSynthesizer

    with pytest.raises(NotStreamableError, match="hmm kind cannot stream.*whole utterance"):
        stream(HMMLipSynthesizer.__new__(HMMLipSynthesizer))  # refused on its kind, before anything is read
    from torchlip.corpus.speakers import SpeakerNorm, SpeakerStats

    pooled = _joint_synth()  # a model of several speakers: its speakers' moments are not applied by the stream
    st = SpeakerStats(torch.zeros(3), torch.ones(3), 10)
    pooled.speakers = SpeakerNorm({"A": st, "B": st}, st, [1.0])
    with pytest.raises(NotStreamableError, match="per-speaker normalisation"):
        stream(pooled)
    with pytest.raises(NotStreamableError, match="per-speaker normalisation"):
        stream(EnsembleLipSynthesizer([_joint_synth(), pooled], [0.5, 0.5], "none"))


def test_bad_input_is_refused():
    synth = _joint_synth()
    with pytest.raises(ValueError, match="lookahead"):
        stream(synth, SR, 0.005)
    with pytest.raises(ValueError, match="sample_rate"):
        stream(synth, 0)
    with pytest.raises(TypeError, match="model"):
        stream(42)
    s = stream(synth, SR, 0.1)
    with pytest.raises(ValueError, match="1-D"):
        s.push(np.zeros((2, 160), dtype=np.float32))
    with pytest.raises(ValueError, match="floating"):
        s.push(np.zeros(160, dtype=np.int16))
    with pytest.raises(ValueError, match="NaN"):
        s.push(np.full(160, np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="no audio"):
        s.flush()
    assert len(s.push(np.zeros(0, dtype=np.float32))) == 0
    s.push(_speech(0.3))
    s.flush()
    with pytest.raises(ValueError, match="reset"):
        s.push(np.zeros(160, dtype=np.float32))
    s.reset()
    assert len(s.push(_speech(0.3))) > 0


def test_model_folder_and_top_level_export(tmp_path):
    import json

    synth = _joint_synth()
    synth.meta = {"format": "torchlip.model", "version": 1, "kind": "joint", "lip_names": ["opening", "width"],
                  "frame_rate": 100.0, "input_dim": 15, "features": json.loads(FeatureConfig().to_json()),
                  "config": {"joint": synth.model.config.to_dict()},
                  "lip_calibration": {"opening": {"closed": 1.0, "rest": 5.0, "open": 12.0}}}
    synth.save(tmp_path / "m")
    x = _speech(0.6)
    s = torchlip.stream(tmp_path / "m", sample_rate=SR, lookahead=0.1)
    assert isinstance(s, torchlip.LipStream) and s.calibration["opening"]["open"] == 12.0
    outs, _ = _run(s, x, 160)
    ref, _ = _run(stream(synth, SR, 0.1), x, 160)
    torch.testing.assert_close(_traj(outs), _traj(ref), rtol=0, atol=1e-6)
    assert isinstance(outs[0], torchlip.StreamFrames)
    # the avatar weights of a block are those of its frames (frame-local mappings)
    from torchlip.animation.blendshapes import arkit_weights
    from torchlip.animation.visemes import viseme_weights

    f = next(o for o in outs if len(o) > 1)
    torch.testing.assert_close(f.arkit(s.calibration), arkit_weights(f.trajectory, f.names, s.calibration))
    torch.testing.assert_close(f.visemes(s.frame_rate, s.calibration),
                               viseme_weights(f.trajectory, f.names, s.frame_rate, s.calibration))
    assert f.arkit(s.calibration).shape == (len(f), 52) and f.visemes().shape == (len(f), 15)


def test_pitch_path_step_is_the_offline_recursion():
    from torchlip.features.f0 import _pitch_path
    from torchlip.streaming.pitch import path_step

    rng = np.random.default_rng(0)
    T, K = 60, 5
    local = rng.uniform(0, 1, (1, T, K + 1))
    local[0, rng.uniform(size=T) < 0.2, 2] = np.inf  # candidates that are not dips
    logf = rng.uniform(6, 9, (1, T, K))
    ref = _pitch_path(local, logf, 0.5, 0.15)[0]
    acc, backs = local[0, 0].copy(), []
    for t in range(1, T):
        acc, back = path_step(acc, logf[0, t - 1], local[0, t], logf[0, t], K, 0.5, 0.15)
        backs.append(back)
    cur, path = int(np.argmin(acc)), []
    for t in range(T - 1, -1, -1):
        path.append(cur)
        if t:
            cur = int(backs[t - 1][cur])
    assert path[::-1] == ref.tolist()
