"""The joint-density GMM / ergodic joint HMM lip model (torchlip.joint): EM, conditioning, the HMM form,
model directories, train.py end to end."""

import itertools
import json
import shutil

import numpy as np
import pytest
import torch

from torchlip.config import ConfigError, config_from_dict, load_config
from torchlip.functional import forward_backward
from torchlip.joint import JointConfig, JointDensityModel, JointLipSynthesizer
from torchlip.joint import functional as JF
from torchlip.modeldir import save_module_files
from torchlip.synthesis import LipSynthesizer, ModelFormatError

from fixture_models import REPO, TINY_JOINT, train_py

F64 = torch.float64


def _spd(F, g, scale=1.0):
    A = torch.randn(F, F, generator=g, dtype=F64)
    return scale * (A @ A.T / F + 0.2 * torch.eye(F, dtype=F64))


def _sample_gmm(weights, means, covs, N, seed=0):
    g = torch.Generator().manual_seed(seed)
    comp = torch.multinomial(torch.tensor(weights, dtype=F64), N, replacement=True, generator=g)
    L = torch.linalg.cholesky(covs)
    x = torch.randn(N, means.shape[1], generator=g, dtype=F64)
    return means[comp] + torch.einsum("nij,nj->ni", L[comp], x), comp


@pytest.fixture(scope="module")
def known():
    """Three full-covariance components in 3-D, well apart, and 6000 frames drawn from them."""
    g = torch.Generator().manual_seed(1)
    means = torch.tensor([[0.0, 0.0, 0.0], [6.0, 1.0, -2.0], [-3.0, 7.0, 3.0]], dtype=F64)
    covs = torch.stack([_spd(3, g), _spd(3, g, 2.0), _spd(3, g, 0.5)])
    weights = [0.5, 0.3, 0.2]
    x, comp = _sample_gmm(weights, means, covs, 6000)
    return torch.tensor(weights, dtype=F64), means, covs, x, comp


# ------------------------------------------------------------------------------------------------ the maths


def test_log_densities_match_torch_distributions(known):
    _, means, covs, x, _ = known
    got = JF.gaussian_log_densities(x[:50], means, JF.precision_cholesky(covs))
    ref = torch.stack([torch.distributions.MultivariateNormal(means[m], covs[m]).log_prob(x[:50])
                       for m in range(3)], 1)
    torch.testing.assert_close(got, ref, atol=1e-10, rtol=1e-10)


def test_m_step_and_densities_against_per_component_formulas():
    """The blocked second-moment forms (all components in one product, about a reference point) against the
    textbook per-component sums, on data far from the origin (a 1000-unit offset and a 1e-3 spread must not
    cancel) and across more frames than one block."""
    g = torch.Generator().manual_seed(3)
    N, F, M = 9000, 5, 4
    x = 1000.0 + torch.randn(N, F, generator=g, dtype=F64) * torch.tensor([1.0, 0.5, 2.0, 1e-3, 1.0], dtype=F64)
    resp = torch.softmax(torch.randn(N, M, generator=g, dtype=F64), -1)
    fw = torch.rand(N, generator=g, dtype=F64)
    got = JF.gmm_m_step(x, resp, 1e-6, frame_weights=fw)
    r = resp * fw[:, None]
    for m in range(M):
        nk = r[:, m].sum()
        mu = (r[:, m, None] * x).sum(0) / nk
        d = x - mu
        cov = (r[:, m, None] * d).T @ d / nk + 1e-6 * torch.eye(F, dtype=F64)
        torch.testing.assert_close(got.means[m], mu, atol=1e-9, rtol=1e-12)
        torch.testing.assert_close(got.covariances[m], cov, atol=1e-12, rtol=1e-7)
    ll = JF.gaussian_log_densities(x[:3000], got.means, JF.precision_cholesky(got.covariances))
    ref = torch.stack([torch.distributions.MultivariateNormal(got.means[m], got.covariances[m]).log_prob(x[:3000])
                       for m in range(M)], 1)
    torch.testing.assert_close(ll, ref, atol=1e-7, rtol=1e-9)


@pytest.mark.slow
def test_em_log_likelihood_is_non_decreasing(known):
    x = known[3]
    for floor in (1e-12, 1e-3):
        em = JF.fit_gmm(x, 5, floor=floor, iterations=40, tolerance=0.0, seed=3)
        h = np.array(em.history)
        assert len(h) == 41 and np.isfinite(h).all()
        # plain EM cannot decrease the likelihood; the covariance floor perturbs it by at most ~floor
        assert np.diff(h).min() >= -(1e-9 if floor < 1e-9 else 1e-4), np.diff(h).min()
        assert h[-1] > h[0]


def test_fit_recovers_a_known_mixture(known):
    weights, means, covs, x, _ = known
    em = JF.fit_gmm(x, 3, floor=1e-6, seed=0)
    assert em.converged
    got = em.gmm
    perm = min(itertools.permutations(range(3)), key=lambda p: float((got.means[list(p)] - means).abs().sum()))
    p = list(perm)
    torch.testing.assert_close(got.log_weights[p].exp(), weights, atol=0.03, rtol=0)
    torch.testing.assert_close(got.means[p], means, atol=0.12, rtol=0)
    for m in range(3):
        err = torch.linalg.matrix_norm(got.covariances[p[m]] - covs[m]) / torch.linalg.matrix_norm(covs[m])
        assert float(err) < 0.12, (m, float(err))
    # and the fitted mixture explains the data about as well as the true one
    true = JF.GMM(weights.log(), means, covs)
    assert em.history[-1] >= float(JF.gmm_e_step(x, true)[0].mean()) - 1e-3


def test_seeded_fit_is_reproducible(known):
    x = known[3][:1500]
    a = JF.fit_gmm(x, 4, seed=7, iterations=15)
    b = JF.fit_gmm(x, 4, seed=7, iterations=15)
    assert all(torch.equal(u, v) for u, v in zip(a.gmm, b.gmm))


def test_conditioning_matches_dense_gaussian_conditioning():
    """E[y | z] and Cov[y | z] of each component against the precision-matrix form computed by hand:
    with Λ = Σ⁻¹, E[y | z] = μ_y - Λ_yy⁻¹ Λ_yz (z - μ_z) and Cov[y | z] = Λ_yy⁻¹."""
    g = torch.Generator().manual_seed(0)
    M, P, Q = 3, 4, 3
    covs = torch.stack([_spd(P + Q, g) for _ in range(M)])
    means = torch.randn(M, P + Q, generator=g, dtype=F64)
    gmm = JF.GMM(torch.log(torch.tensor([0.2, 0.5, 0.3], dtype=F64)), means, covs)
    cond = JF.condition(gmm, P)
    z = torch.randn(6, P, generator=g, dtype=F64)
    mean, var = JF.conditional_statistics(z, cond)
    for m in range(M):
        lam = torch.linalg.inv(covs[m])
        lyy_inv = torch.linalg.inv(lam[P:, P:])
        ref = means[m, P:] - (lyy_inv @ lam[P:, :P] @ (z - means[m, :P]).T).T
        torch.testing.assert_close(mean[:, m], ref, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(cond.covariances[m], lyy_inv, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(var[m], torch.diagonal(lyy_inv), atol=1e-10, rtol=1e-10)
    # the speech marginal is the sub-block
    ref_lp = torch.stack([torch.distributions.MultivariateNormal(means[m, :P], covs[m, :P, :P]).log_prob(z)
                          for m in range(M)], 1)
    torch.testing.assert_close(JF.gaussian_log_densities(z, cond.z_means, cond.z_precision_cholesky), ref_lp)


def test_mixture_statistics_are_precision_weighted():
    post = torch.tensor([[1.0, 0.0], [0.25, 0.75]], dtype=F64)
    means = torch.tensor([[[1.0], [5.0]], [[2.0], [4.0]]], dtype=F64)  # (T=2, M=2, Q=1)
    var = torch.tensor([[1.0], [0.5]], dtype=F64)
    m, p = JF.mixture_statistics(post, means, var)
    torch.testing.assert_close(p[:, 0], torch.tensor([1.0, 0.25 + 1.5], dtype=F64))
    torch.testing.assert_close(m[:, 0], torch.tensor([1.0, (0.25 * 2 + 1.5 * 4) / 1.75], dtype=F64))


def test_pca_whitens_and_is_orthonormal():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(500, 6, generator=g, dtype=F64) @ torch.randn(6, 6, generator=g, dtype=F64)
    mean, comp, scale = JF.fit_pca(x, 4)
    z = JF.apply_pca(x, mean, comp, scale)
    torch.testing.assert_close(comp @ comp.T, torch.eye(4, dtype=F64), atol=1e-10, rtol=0)
    torch.testing.assert_close(z.T @ z / 500, torch.eye(4, dtype=F64), atol=1e-8, rtol=0)
    ev = torch.linalg.eigvalsh(torch.cov(x.T, correction=0)).flip(0)[:4]
    torch.testing.assert_close(scale ** 2, ev, atol=1e-8, rtol=1e-8)
    with pytest.raises(ValueError, match="components"):
        JF.fit_pca(x, 7)


def test_context_frames_and_interpolation():
    x = torch.arange(5, dtype=F64)[:, None]
    c = JF.context_frames(x, 1)
    torch.testing.assert_close(c[:, 0], torch.tensor([0, 0, 1, 2, 3], dtype=F64))
    torch.testing.assert_close(c[:, 2], torch.tensor([1, 2, 3, 4, 4], dtype=F64))
    # stride: block j holds frame t + (j - k) * stride, clamped to the ends
    c2 = JF.context_frames(torch.arange(7, dtype=F64)[:, None], 2, stride=3)
    T = torch.arange(7)
    for j in range(5):
        torch.testing.assert_close(c2[:, j], (T + (j - 2) * 3).clamp(0, 6).to(F64))
    with pytest.raises(ValueError, match="stride"):
        JF.context_frames(x, 1, stride=0)
    lf0 = torch.tensor([0.0, 5.0, 0.0, 0.0, 6.5, 0.0])
    v = torch.tensor([False, True, False, False, True, False])
    ref = np.interp(np.arange(6), np.flatnonzero(v.numpy()), lf0.numpy()[v.numpy()])
    np.testing.assert_allclose(JF.interpolate_unvoiced(lf0, v).numpy(), ref)
    assert float(JF.interpolate_unvoiced(lf0, torch.zeros(6, dtype=torch.bool)).abs().sum()) == 0.0


# ------------------------------------------------------------------------------------------------ HMM form


def _emissions(known, T=40):
    weights, means, covs, x, _ = known
    le = JF.gaussian_log_densities(x[:T], means, JF.precision_cholesky(covs))
    return weights.log(), le


def test_forward_backward_with_weight_rows_is_the_gmm(known):
    logw, le = _emissions(known)
    M = logw.shape[0]
    fb = forward_backward(le[None], logw[None].expand(M, M), logw)
    gamma = fb.state_posteriors[0]
    torch.testing.assert_close(gamma.sum(-1), torch.ones(le.shape[0], dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(gamma, torch.softmax(le + logw, -1), atol=1e-10, rtol=0)


def test_forward_backward_near_identity_is_one_state_per_utterance(known):
    """a_ii = 1 - ε: the posteriors sum to one at every frame and tend to the utterance-level posterior
    ∝ w_m Π_t p(z_t | m), the same at every frame — not the per-frame GMM posteriors."""
    logw, le = _emissions(known, T=6)
    le = 0.02 * le  # overlapping components (a few nats apart over the utterance), so staying wins
    M = logw.shape[0]
    eps = 1e-12
    A = torch.full((M, M), eps / (M - 1), dtype=F64).fill_diagonal_(1 - eps)
    gamma = forward_backward(le[None], A.log(), logw).state_posteriors[0]
    torch.testing.assert_close(gamma.sum(-1), torch.ones(6, dtype=F64), atol=1e-12, rtol=0)
    whole = torch.softmax(logw + le.sum(0), -1)
    torch.testing.assert_close(gamma, whole.expand_as(gamma), atol=1e-6, rtol=0)
    assert float((gamma - torch.softmax(le + logw, -1)).abs().max()) > 0.1  # unlike the per-frame posteriors
    # a single frame has no transitions: there the HMM posterior is the GMM posterior, whatever A is
    g1 = forward_backward(le[None, :1], A.log(), logw).state_posteriors[0]
    torch.testing.assert_close(g1, torch.softmax(le[:1] + logw, -1), atol=1e-12, rtol=0)


def test_baum_welch_learns_sticky_transitions():
    """Sequences of a 2-state HMM that stays (a_ii = 0.95): one Baum-Welch pass from the GMM (rows = weights)
    already makes the chain sticky, and the likelihood does not decrease over iterations."""
    g = torch.Generator().manual_seed(0)
    B, T = 8, 200
    states = torch.zeros(B, T, dtype=torch.long)
    states[:, 0] = torch.randint(2, (B,), generator=g)
    for t in range(1, T):
        flip = torch.rand(B, generator=g) < 0.05
        states[:, t] = torch.where(flip, 1 - states[:, t - 1], states[:, t - 1])
    means = torch.tensor([[-1.0], [1.0]], dtype=F64)
    x = means[states] + torch.randn(B, T, 1, generator=g, dtype=F64)
    covs = torch.ones(2, 1, 1, dtype=F64)
    U = JF.precision_cholesky(covs)
    le = torch.stack([JF.gaussian_log_densities(x[b], means, U) for b in range(B)])
    logw = torch.log(torch.tensor([0.5, 0.5], dtype=F64))
    log_a, log_pi = logw[None].expand(2, 2).clone(), logw.clone()
    hist = []
    for _ in range(6):
        ll, gamma, xi, first = JF.baum_welch_statistics(le, log_a, log_pi)
        hist.append(float(ll.sum()))
        torch.testing.assert_close(gamma.sum(-1), torch.ones(B, T, dtype=F64), atol=1e-10, rtol=0)
        log_a = torch.log(xi / xi.sum(-1, keepdim=True))
        log_pi = torch.log(first / first.sum())
    assert np.diff(hist).min() >= -1e-8
    assert float(torch.diagonal(log_a.exp()).min()) > 0.9


def _tiny_model(transitions="none", seed=0):
    """A JointDensityModel with parameters fitted on synthetic data (2 speech statics, 1 lip feature)."""
    g = torch.Generator().manual_seed(seed)
    cfg = JointConfig(context=1, pca=4, components=3, transitions=transitions, global_variance=False)
    model = JointDensityModel(1, cfg, 2)
    x = torch.randn(400, 2, generator=g, dtype=F64)
    ctx = JF.context_frames(x, 1)
    pm, pc, ps = JF.fit_pca(ctx, 4)
    z = JF.apply_pca(ctx, pm, pc, ps)
    from torchlip.windows import apply_windows

    y = apply_windows(torch.tanh(x[:, :1] + x[:, 1:]).cumsum(0) / 10)
    em = JF.fit_gmm(torch.cat([z, (y - y.mean(0)) / y.std(0)], 1), 3, iterations=20, seed=seed)
    vals = dict(in_mean=torch.zeros(2), in_std=torch.ones(2), pca_mean=pm, pca_components=pc, pca_scale=ps,
                out_mean=y.mean(0), out_std=y.std(0), log_weights=em.gmm.log_weights, means=em.gmm.means,
                covariances=em.gmm.covariances, log_transitions=em.gmm.log_weights[None].expand(3, 3),
                log_initial=em.gmm.log_weights, gv_mean=torch.ones(1), gv_variance=torch.ones(1))
    for k, v in vals.items():
        getattr(model, k).copy_(v)
    return model.refresh().eval(), x


def test_model_ergodic_with_weight_rows_equals_the_gmm():
    model, x = _tiny_model()
    z = model.project(x[:50])
    torch.testing.assert_close(model.posteriors(z, "ergodic"), model.posteriors(z, "none"), atol=1e-10, rtol=0)
    a = model(x[:50], transitions="none")
    b = model(x[:50], transitions="ergodic")
    assert a.trajectory.shape == (50, 1) and bool(torch.isfinite(a.trajectory).all())
    torch.testing.assert_close(a.trajectory, b.trajectory, atol=1e-8, rtol=0)


def test_model_save_load_is_bit_identical(tmp_path):
    model, x = _tiny_model()
    from torchlip.features.frontend import FeatureConfig

    fc = FeatureConfig()
    features = json.loads(fc.to_json())
    cfg = config_from_dict({"model": {"kind": "joint"}, "joint": model.config.to_dict()}, "<t>")
    meta = {"format": "torchlip.model", "version": 1, "kind": "joint", "config": cfg.to_dict(),
            "features": features, "lip_names": ["opening"], "frame_rate": 100.0, "input_dim": 2}
    save_module_files(tmp_path / "m", model, meta, "joint")
    loaded = LipSynthesizer.load(tmp_path / "m")
    assert isinstance(loaded, JointLipSynthesizer)
    for tr in ("none", "ergodic"):
        assert torch.equal(model(x, transitions=tr).trajectory, loaded.model(x, transitions=tr).trajectory)
    assert all(v.dtype == F64 for v in loaded.model.state_dict().values())


# ------------------------------------------------------------------------------------------------ config


def test_config_section():
    cfg = config_from_dict({"model": {"kind": "joint"}}, "<t>")
    assert cfg.joint == JointConfig() and cfg.neural is None
    assert config_from_dict({}, "<t>").joint is None
    with pytest.raises(ConfigError, match=r"\[joint\]: unknown key\(s\) \['mixtures_'\]"):
        config_from_dict({"model": {"kind": "joint"}, "joint": {"mixtures_": 3}}, "<t>")
    with pytest.raises(ConfigError, match="transitions"):
        config_from_dict({"model": {"kind": "joint"}, "joint": {"transitions": "left-right"}}, "<t>")
    with pytest.raises(ConfigError, match="components"):
        config_from_dict({"model": {"kind": "joint"}, "joint": {"components": 0}}, "<t>")
    with pytest.raises(ConfigError, match="expected an integer"):
        config_from_dict({"model": {"kind": "joint"}, "joint": {"pca": 1.5}}, "<t>")
    shipped = load_config(REPO / "configs" / "stem-e2va.toml")  # an ensemble whose joint members read [joint]
    stem = load_config(REPO / "configs" / "stem-e2va-units.toml")
    assert shipped.model.kind == "ensemble" and shipped.joint.components == 32
    assert shipped.corpus.test_glob == stem.corpus.test_glob and shipped.features.motion == ["opening", "width"]
    over = load_config(REPO / "configs" / "stem-e2va.toml", overrides=["joint.transitions=ergodic"])
    assert over.joint.transitions == "ergodic"


# ------------------------------------------------------------------------------------------------ end to end

@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("joint")
    toml = tmp / "tiny.toml"
    toml.write_text(TINY_JOINT.format(cache=tmp / "cache", transitions="ergodic"))
    r = train_py(["--config", str(toml), "--out", str(tmp / "model")], tmp)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "held-out (2 utterances)" in r.stdout  # train.py scored it with the evaluation code
    return tmp / "model", r.stdout


@pytest.mark.slow
def test_train_py_end_to_end(trained):
    from torchlip.corpus import open_corpus
    from torchlip.features import load_audio

    model_dir, stdout = trained
    meta = json.loads((model_dir / "model.json").read_text())
    assert meta["kind"] == "joint" and meta["lip_names"] == ["opening", "protrusion"]
    assert sorted(p.name for p in model_dir.iterdir()) == ["model.json", "model.safetensors"]
    assert not set(meta["corpus"]["test_ids"]) & set(meta["corpus"]["train_ids"])
    bw = meta["training"]["baum_welch_log_likelihood"]
    assert len(bw) == 3 and np.diff(bw).min() >= -1e-6  # Baum-Welch on top of the GMM did not lose likelihood
    assert bw[0] == pytest.approx(meta["training"]["em_log_likelihood"][-1], abs=1e-9)  # starts at the GMM
    synth = LipSynthesizer.load(model_dir)
    assert isinstance(synth, JointLipSynthesizer) and synth.transitions == "ergodic"
    audio = load_audio(open_corpus("demo")["vtl0140"].files[0])
    out = synth.synth(audio.waveform, audio.sample_rate)
    T = round(audio.waveform.shape[-1] / audio.sample_rate * 100)
    assert out.trajectory.shape[1] == 2 and abs(out.n_frames - T) <= 3 and out.frame_rate == 100.0
    assert bool(torch.isfinite(out.trajectory).all()) and out.units == []
    assert out.states.shape == (out.n_frames,) and bool((out.variance > 0).all())
    # loading again, or saving the loaded model and loading that, gives bit-identical trajectories
    again = LipSynthesizer.load(model_dir).synth(audio.waveform, audio.sample_rate)
    assert torch.equal(again.trajectory, out.trajectory)
    copy = model_dir.parent / "resaved"
    save_module_files(copy, synth.model, meta, "joint")
    assert torch.equal(LipSynthesizer.load(copy).synth(audio.waveform, audio.sample_rate).trajectory, out.trajectory)
    # a batch gives what one at a time gives; the per-frame form of the same model is another trajectory
    both = synth.synth([audio.waveform, audio.waveform[: audio.waveform.shape[-1] // 2]], audio.sample_rate)
    assert torch.equal(both[0].trajectory, out.trajectory)
    plain = LipSynthesizer.load(model_dir, transitions="none", global_variance=False)
    assert not torch.equal(plain.synth(audio.waveform, audio.sample_rate).trajectory, out.trajectory)
    with pytest.raises(TypeError, match="unexpected"):
        LipSynthesizer.load(model_dir, recognizer="pocketsphinx")


@pytest.mark.slow
def test_damaged_model_dirs_are_refused(tmp_path, trained):
    model_dir, _ = trained

    def copy(name):
        d = tmp_path / name
        shutil.copytree(model_dir, d)
        return d, json.loads((d / "model.json").read_text())

    d, meta = copy("badjoint")
    meta["config"]["joint"]["transitions"] = "sideways"
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFormatError, match="transitions"):
        LipSynthesizer.load(d)
    d, meta = copy("mismatch")
    meta["config"]["joint"]["components"] = 5
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFormatError, match="do not fit"):
        LipSynthesizer.load(d)
    d, _ = copy("badweights")
    (d / "model.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(ModelFormatError, match="safetensors"):
        LipSynthesizer.load(d)


@pytest.mark.slow
def test_no_usable_utterances_is_a_clear_error(tmp_path):
    from torchlip.corpus import open_corpus

    demo = open_corpus("demo")
    (tmp_path / "data" / "audio").mkdir(parents=True)
    ids = ["vtl0001", "vtl0002", "vtl0140"]
    for i in ids:  # audio only: no utterance has lip motion
        shutil.copy(demo[i].files[0], tmp_path / "data" / "audio" / f"{i}.wav")
    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_JOINT.format(cache=tmp_path / "cache", transitions="none"))
    r = train_py(["--config", str(toml), "--data", str(tmp_path / "data"), "--out", str(tmp_path / "m"),
                   "--no-eval"], tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "train.py:" in r.stderr and "vtl0001" in r.stderr and "no lip motion" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "m").exists()


@pytest.mark.slow
def test_too_few_frames_for_the_mixture_is_a_clear_error(tmp_path):
    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_JOINT.format(cache=tmp_path / "cache", transitions="none").replace("components = 4",
                                                                                        "components = 5000"))
    r = train_py(["--config", str(toml), "--out", str(tmp_path / "m"), "--no-eval",
                   "--set", "corpus.max_utterances=2"], tmp_path)
    assert r.returncode == 2 and "5000-component mixture" in r.stderr, r.stderr[-2000:]


# ------------------------------------------------------------------------------------------------ real speech

STEM = REPO.parent / "shared" / "data" / "stem-e2va"


@pytest.mark.skipif(not (STEM / "wavfiles").is_dir(), reason="../shared/data/stem-e2va is not here")
@pytest.mark.slow
def test_stem_speaker_tiny(tmp_path):
    """Texts 01-03 of speaker CXY, text 14 held out: the model trains on EMA lips with dropouts masked, and its
    held-out opening follows the recorded one (r > 0)."""
    root = tmp_path / "stem"
    (root / "wavfiles").mkdir(parents=True)
    (root / "matfiles").mkdir()
    for wav in sorted((STEM / "wavfiles").glob("*.wav")):
        if wav.stem[-2:] in ("01", "02", "03", "14"):
            shutil.copy(wav, root / "wavfiles")
            shutil.copy(STEM / "matfiles" / f"{wav.stem}.mat", root / "matfiles")
    r = train_py(["--config", str(REPO / "configs" / "stem-e2va.toml"), "--data", str(root), "--out",
                   str(tmp_path / "m"), "--set", 'model.kind="joint"', "--set", "joint.components=4", "--set", "joint.pca=12",
                   "--set", "joint.transitions=ergodic", "--set", f'features.cache="{tmp_path / "cache"}"'],
                  REPO, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta["lip_names"] == ["opening", "width"]
    assert meta["metrics"]["test"]["per_utterance_mean"]["correlation"]["opening"] > 0.0


def test_utterance_normalisation_of_the_speech_statics():
    from torchlip.config import ConfigError, load_config
    from torchlip.joint.model import speech_statics

    g = torch.Generator().manual_seed(0)
    T = 50
    speech = torch.randn(T, 39, generator=g) + 3.0
    lf0 = torch.randn(T, 3, generator=g) + 5.0
    voiced = torch.ones(T, 3, dtype=torch.bool)
    voiced[10:20] = False
    plain = speech_statics(speech, lf0, voiced, 12)
    cmn = speech_statics(speech, lf0, voiced, 12, "utterance")
    assert cmn.shape == plain.shape == (T, 15)
    torch.testing.assert_close(cmn[:, :-1].mean(0), torch.zeros(14, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(cmn[:, :-1], plain[:, :-1] - plain[:, :-1].mean(0))
    assert torch.equal(cmn[:, -1], plain[:, -1])  # the voicing flag is kept as it is
    with pytest.raises(ConfigError, match="normalize"):
        load_config("configs/stem-e2va.toml", overrides=['joint.normalize="speaker"'])


@pytest.mark.slow
def test_generic_config_trains_an_unlabelled_corpus(tmp_path):
    """configs/generic.toml is the recipe for any corpus without labels: a generic-layout folder with audio and
    motion only trains its ensemble (joint + BiLSTM members); `--set model.kind="hmm"` on the same folder asks
    for labels by name."""
    from torchlip.corpus import open_demo_corpus

    demo = open_demo_corpus().root
    root = tmp_path / "mine"
    (root / "audio").mkdir(parents=True)
    (root / "motion").mkdir()
    shutil.copy(demo / "corpus.json", root / "corpus.json")
    for i in range(12):
        shutil.copy(demo / "audio" / f"vtl{i:04d}.wav", root / "audio")
        shutil.copy(demo / "motion" / f"vtl{i:04d}.npy", root / "motion")
    sets = ["--set", 'corpus.test_glob=["vtl000[01]"]', "--set", 'features.motion=["opening"]',
            "--set", f'features.cache="{tmp_path / "cache"}"', "--set", "joint.components=4", "--set", "joint.context=2",
            "--set", "joint.pca=8", "--set", "joint.iterations=20", "--set", "ensemble.seeds=1", "--set", "neural.epochs=2",
            "--set", "neural.hidden=8", "--set", "neural.progress=false"]
    r = train_py(["--config", str(REPO / "configs" / "generic.toml"), "--data", str(root), "--out",
                   str(tmp_path / "model"), "--no-eval", *sets], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads((tmp_path / "model" / "model.json").read_text())
    assert meta["kind"] == "ensemble" and len(meta["corpus"]["train_ids"]) == 10
    assert [m["dir"] for m in meta["members"]] == ["members/joint-0", "members/neural-0"]
    r = train_py(["--config", str(REPO / "configs" / "generic.toml"), "--data", str(root), "--out",
                   str(tmp_path / "hmm"), "--no-eval", "--set", 'model.kind="hmm"', *sets[:6]], tmp_path)
    assert r.returncode != 0 and "label" in r.stderr.lower()
    assert not (tmp_path / "hmm").exists()


def test_voicing_distances_against_brute_force():
    from torchlip.joint.model import voicing_distances

    g = torch.Generator().manual_seed(3)
    for T, p in ((1, 0.5), (40, 0.3), (200, 0.05), (30, 0.0), (30, 1.0)):
        v = torch.rand(T, generator=g) < p
        for limit in (1, 7, 50):
            got = voicing_distances(v, limit) * limit
            on = [i for i in range(T) if v[i]]
            for t in range(T):
                nxt = min([i - t for i in on if i >= t], default=limit)
                prv = min([t - i for i in on if i <= t], default=limit)
                assert got[t].tolist() == pytest.approx([min(nxt, limit), min(prv, limit)], abs=1e-9), (T, p, limit, t)


@pytest.mark.slow
def test_position_statics_are_appended_and_read_at_synthesis(tmp_path):
    """joint.position > 0 adds the two voicing distances to the statics; the model trains and synthesises with
    them (its input has two more columns), and 0 leaves the statics as they were."""
    from torchlip.joint.model import speech_statics, voicing_distances

    T = 30
    speech, lf0 = torch.randn(T, 39), torch.randn(T, 3)
    voiced = torch.zeros(T, 3, dtype=torch.bool)
    voiced[10:20] = True
    plain = speech_statics(speech, lf0, voiced, 12)
    pos = speech_statics(speech, lf0, voiced, 12, position=8)
    assert pos.shape == (T, plain.shape[1] + 2)
    assert torch.equal(pos[:, :-2], plain) and torch.equal(pos[:, -2:], voicing_distances(voiced[:, 0], 8))
    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_JOINT.format(cache=tmp_path / "cache", transitions="none") + "position = 8\n")
    r = train_py(["--config", str(toml), "--out", str(tmp_path / "model"), "--no-eval"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads((tmp_path / "model" / "model.json").read_text())
    assert meta["input_dim"] == plain.shape[1] + 2 and meta["config"]["joint"]["position"] == 8
    from torchlip.corpus import open_demo_corpus

    audio = next(iter(open_demo_corpus())).load_audio()
    out = LipSynthesizer.load(tmp_path / "model").synth(audio.waveform, audio.sample_rate)
    assert bool(torch.isfinite(out.trajectory).all())
    with pytest.raises(ConfigError, match="position"):
        config_from_dict({"model": {"kind": "joint"}, "joint": {"position": -1}}, "<t>")
