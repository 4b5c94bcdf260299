"""Several speakers: pooled corpora (train.py --data A --data B), per-speaker normalisation of the speech and lip
features (torchlip.corpus.speakers), MAP adaptation of the joint model (torchlip.joint.adapt) and
train.py --adapt (torchlip.adaptation).

Two "speakers" are made from the built-in demo corpus: A, a copy of some of its utterances, and B, the same
utterances and audio with the lip markers scaled by 1.5 and moved by 5 mm, so that one voice has two lip
ranges: B's lips are an exact affine map of A's, which the oracles use, and a model that pools them without
per-speaker normalisation cannot tell them apart. The speech side is tested on the same audio at another gain
through a pre-emphasis filter (a spectral tilt), and a third speaker C with both is the adaptation's."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch

from fixture_models import train_py

IDS = [f"vtl{k:04d}" for k in list(range(12)) + [140, 141]]
SCALE, OFFSET = 1.5, 5.0


def make_speaker(dst: Path, ids, speaker: str, prefix: str, scale=1.0, offset=0.0, gain=1.0, tilt=0.0) -> Path:
    """A generic-layout folder of demo utterances ``ids`` as ``prefix + id``: markers ``scale * m + offset``,
    audio ``gain * (x[n] - tilt x[n-1])``, ``corpus.json`` ``speaker``."""
    from torchlip.corpus import DEMO_CORPUS

    (dst / "audio").mkdir(parents=True)
    (dst / "motion").mkdir()
    meta = json.loads((DEMO_CORPUS / "corpus.json").read_text())
    meta.update(speaker=speaker, name=f"demo-{speaker}")
    (dst / "corpus.json").write_text(json.dumps(meta))
    for i in ids:
        x, sr = sf.read(DEMO_CORPUS / "audio" / f"{i}.wav", dtype="float64")
        sf.write(dst / "audio" / f"{prefix}{i}.wav", gain * np.concatenate([x[:1], x[1:] - tilt * x[:-1]]), sr,
                 subtype="FLOAT")
        m = np.load(DEMO_CORPUS / "motion" / f"{i}.npy")
        np.save(dst / "motion" / f"{prefix}{i}.npy", (m.astype(np.float64) * scale + offset).astype(np.float32))
    return dst


TINY = """
[model]
kind = "joint"
[corpus]
root = "demo"
test_glob = ["*vtl014[01]"]
[features]
cache = "{cache}"
[joint]
components = 4
context = 2
pca = 8
iterations = 25
transitions = "ergodic"
hmm_iterations = 2
"""


# --- the functional core --------------------------------------------------------------------------------------


def test_window_affine_is_the_windows_of_the_mapped_statics():
    from torchlip.corpus.speakers import window_affine, window_sums
    from torchlip.windows import DELTA_WINDOWS, apply_windows

    g = torch.Generator().manual_seed(0)
    x = torch.randn(50, 3, generator=g, dtype=torch.float64)
    a, b = torch.tensor([1.5, 0.2, 3.0], dtype=torch.float64), torch.tensor([5.0, -1.0, 0.5], dtype=torch.float64)
    got = window_affine(apply_windows(x, DELTA_WINDOWS), a, b, window_sums(DELTA_WINDOWS))
    want = apply_windows(x * a + b, DELTA_WINDOWS)
    # the edges: apply_windows replicates the boundary frame, so the mapped windows are exact there too
    assert torch.allclose(got, want, atol=1e-12)


@pytest.mark.slow  # the front end on 12 recordings
def test_speech_normalisation_takes_out_gain_and_tilt(tmp_path):
    """The same utterances at another gain and through a spectral tilt: mapped with each voice's own moments,
    the cepstra and log energy of the two agree far better than as recorded (an unseen voice normalised from
    its audio alone)."""
    from torchlip.corpus import DEMO_CORPUS
    from torchlip.corpus.speakers import SpeakerNorm, SpeakerStats, speech_moments
    from torchlip.features.frontend import FeatureConfig, waveform_features

    fc = FeatureConfig()
    a, b = [], []
    for i in IDS[:6]:
        x, sr = sf.read(DEMO_CORPUS / "audio" / f"{i}.wav", dtype="float32")
        y = 0.3 * np.concatenate([x[:1], x[1:] - 0.7 * x[:-1]]).astype(np.float32)
        a.append(waveform_features(torch.from_numpy(x), sr, fc))
        b.append(waveform_features(torch.from_numpy(y), sr, fc))
    S = fc.speech_dim // 3
    ref = SpeakerStats(*speech_moments([s.speech for s in a], [s.lf0 for s in a], [s.lf0_voiced for s in a], S))
    norm = SpeakerNorm({}, ref, [1.0, 0.0, 0.0])
    raw = na = 0.0
    for sa, sb in zip(a, b):
        v = sa.lf0_voiced[:, 0] & sb.lf0_voiced[:, 0]
        xa, _ = norm.normalize_streams(sa.speech, sa.lf0, sa.lf0_voiced, norm.from_audio([s.speech for s in a], [s.lf0 for s in a], [s.lf0_voiced for s in a]))
        xb, _ = norm.normalize_streams(sb.speech, sb.lf0, sb.lf0_voiced, norm.from_audio([s.speech for s in b], [s.lf0 for s in b], [s.lf0_voiced for s in b]))
        raw += float((sa.speech[v, :S] - sb.speech[v, :S]).abs().mean())
        na += float((xa[v, :S] - xb[v, :S]).abs().mean())
    assert na < raw / 2.5, (raw, na)  # measured: 11.9 -> 3.7 on these six utterances


def test_map_means_is_the_conjugate_gaussian_posterior_mean():
    """Oracle: the posterior mean of mu under the prior N(mu0, Sigma / tau) and frames o_t ~ N(mu, Sigma) weighted
    by gamma_t, by a dense solve of the posterior precision with a full covariance (which MAP's closed form does not
    need); tau = 0 is the weighted mean, a large tau the prior."""
    from torchlip.joint.adapt import map_means

    g = torch.Generator().manual_seed(1)
    M, F, N = 3, 4, 40
    mu0 = torch.randn(M, F, generator=g, dtype=torch.float64)
    o = torch.randn(N, F, generator=g, dtype=torch.float64) * 2 + 1
    gamma = torch.softmax(torch.randn(N, M, generator=g, dtype=torch.float64), -1)
    tau = 7.5
    got = map_means(mu0, gamma.sum(0), gamma.T @ o, tau)
    for m in range(M):
        A = torch.randn(F, F, generator=g, dtype=torch.float64)
        sigma_inv = torch.linalg.inv(A @ A.T + F * torch.eye(F, dtype=torch.float64))
        prec = tau * sigma_inv + gamma[:, m].sum() * sigma_inv
        rhs = tau * sigma_inv @ mu0[m] + sigma_inv @ (gamma[:, m, None] * o).sum(0)
        assert torch.allclose(got[m], torch.linalg.solve(prec, rhs), atol=1e-10)
    ml = map_means(mu0, gamma.sum(0), gamma.T @ o, 0.0)
    assert torch.allclose(ml, (gamma.T @ o) / gamma.sum(0)[:, None], atol=1e-12)
    assert torch.allclose(map_means(mu0, gamma.sum(0), gamma.T @ o, 1e12), mu0, atol=1e-9)
    with pytest.raises(ValueError, match="tau"):
        map_means(mu0, gamma.sum(0), gamma.T @ o, -1.0)


def test_map_covariances_oracle():
    """Oracle: the brute-force sums over frames of the MAP covariance formula; tau -> 0 gives the weighted
    maximum likelihood covariance about the MAP (= weighted) mean, a large tau the prior."""
    from torchlip.joint.adapt import map_covariances, map_means

    g = torch.Generator().manual_seed(2)
    M, F, N = 2, 3, 30
    mu0 = torch.randn(M, F, generator=g, dtype=torch.float64)
    A = torch.randn(M, F, F, generator=g, dtype=torch.float64)
    cov0 = A @ A.transpose(-1, -2) + torch.eye(F, dtype=torch.float64)
    o = torch.randn(N, F, generator=g, dtype=torch.float64)
    gamma = torch.softmax(torch.randn(N, M, generator=g, dtype=torch.float64), -1)
    occ, first, second = gamma.sum(0), gamma.T @ o, torch.einsum("nm,nf,ng->mfg", gamma, o, o)
    tau = 4.0
    mu = map_means(mu0, occ, first, tau)
    got = map_covariances(cov0, mu0, mu, occ, first, second, tau)
    for m in range(M):
        d = mu0[m] - mu[m]
        scatter = sum(gamma[t, m] * torch.outer(o[t] - mu[m], o[t] - mu[m]) for t in range(N))
        want = (tau * (cov0[m] + torch.outer(d, d)) + scatter) / (tau + occ[m])
        assert torch.allclose(got[m], want, atol=1e-10)
        assert bool((torch.linalg.eigvalsh(got[m]) > 0).all())
    ml_mu = map_means(mu0, occ, first, 0.0)
    ml = map_covariances(cov0, mu0, ml_mu, occ, first, second, 1e-9)
    for m in range(M):
        w = gamma[:, m] / occ[m]
        assert torch.allclose(ml[m], torch.cov(o.T, correction=0, aweights=w), atol=1e-6)
    big = map_covariances(cov0, mu0, map_means(mu0, occ, first, 1e12), occ, first, second, 1e12)
    assert torch.allclose(big, cov0, atol=1e-8)
    with pytest.raises(ValueError, match="tau"):
        map_covariances(cov0, mu0, mu, occ, first, second, 0.0)


def test_speaker_statistics_round_trip_and_malformed():
    from torchlip.corpus.speakers import SpeakerNorm, SpeakerStats

    t = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    st = SpeakerStats(t(1.0, 2.0), t(0.5, 1.0), 10, t(3.0), t(2.0), 8)
    norm = SpeakerNorm({"A": st}, st, [1.0, 0.0, 0.0], ["opening"])
    back = SpeakerNorm.from_dict(json.loads(json.dumps(norm.to_dict())))
    assert back.to_dict() == norm.to_dict()
    bad = norm.to_dict()
    bad["speakers"]["A"]["lip_std"] = [0.0]
    with pytest.raises(ValueError, match="non-positive"):
        SpeakerNorm.from_dict(bad)
    with pytest.raises(ValueError, match="knows the speakers"):
        norm.stats("Z")


def test_pooled_folders_errors(tmp_path):
    """A missing folder, an utterance id in two folders, folders with different lip features: one clear error."""
    from torchlip.corpus import CorpusError
    from torchlip.corpus.cache import UtteranceFeatures
    from torchlip.corpus.readers import open_corpora
    from torchlip.corpus.speakers import fit_speaker_norm
    from torchlip.windows import DELTA_WINDOWS

    a = make_speaker(tmp_path / "A", IDS[:2], "A", "")
    b = make_speaker(tmp_path / "B", IDS[1:3], "B", "")
    with pytest.raises(CorpusError, match="vtl0001.*in both"):
        open_corpora([a, b])
    with pytest.raises(CorpusError, match="not a directory"):
        open_corpora([a, tmp_path / "missing"])
    assert [u.speaker for u in open_corpora([a, make_speaker(tmp_path / "C", IDS[:1], "C", "c_")])] == ["A", "A", "C"]

    def feats(uid, names):
        T = 20
        lips = torch.zeros(T, 3 * len(names))
        return UtteranceFeatures(uid, torch.zeros(T, 39), torch.zeros(T, 3), torch.ones(T, 3, dtype=torch.bool),
                                 lips, torch.ones(T, dtype=torch.bool),
                                 tuple(p + n for p in ("", "d_", "dd_") for n in names))

    import torchlip

    with pytest.raises(ValueError, match="'hmm' kind trains on one folder"):
        torchlip.train("default", data=[a, b], out=tmp_path / "never")
    assert not (tmp_path / "never").exists()
    with pytest.raises(ValueError, match="speaker 'B' .*protrusion.*same lip features"):
        fit_speaker_norm({"A": [feats("a1", ["opening", "width"])], "B": [feats("b1", ["opening", "protrusion"])]},
                         DELTA_WINDOWS, "A + B")


# --- trained end to end ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pooled(tmp_path_factory):
    """A and B (see the module docstring), a tiny joint model trained on both with and without per-speaker
    normalisation."""
    tmp = tmp_path_factory.mktemp("speakers")
    a = make_speaker(tmp / "A", IDS, "A", "a_")
    b = make_speaker(tmp / "B", IDS, "B", "b_", scale=SCALE, offset=OFFSET)
    toml = tmp / "tiny.toml"
    toml.write_text(TINY.format(cache=tmp / "cache"))
    out = {"dir": tmp, "A": a, "B": b, "toml": toml}
    for name, mode in (("norm", "auto"), ("plain", "none")):
        r = train_py(["--config", str(toml), "--data", str(a), "--data", str(b), "--out", str(tmp / name), "--quiet",
                      "--no-eval", "--set", f'corpus.speaker_norm="{mode}"'], cwd=tmp)
        assert r.returncode == 0, r.stderr[-2000:]
        out[name] = tmp / name
    return out


@pytest.mark.slow
def test_pooled_model_records_each_speakers_moments(pooled):
    from torchlip.corpus import FeatureCache, FeatureConfig
    from torchlip.corpus.readers import open_corpora

    meta = json.loads((pooled["norm"] / "model.json").read_text())
    sp = meta["corpus"]["speakers"]
    assert sorted(sp["speakers"]) == ["A", "B"] and meta["corpus"]["roots"] == [str(pooled["A"]), str(pooled["B"])]
    assert set(meta["corpus"]["test_ids"]) == {"a_vtl0140", "a_vtl0141", "b_vtl0140", "b_vtl0141"}
    assert "speakers" not in json.loads((pooled["plain"] / "model.json").read_text())["corpus"]
    # oracle: the moments recomputed from the cached features of each speaker's training utterances
    corpus = open_corpora([pooled["A"], pooled["B"]])
    cache = FeatureCache(pooled["dir"] / "cache", FeatureConfig())
    for spk in ("A", "B"):
        fs = [cache.get(corpus[i]) for i in meta["corpus"]["train_ids"] if corpus[i].speaker == spk]
        y = torch.cat([f.lips[f.lips_valid.bool(), :2].double() for f in fs])
        assert np.allclose(sp["speakers"][spk]["lip_mean"], y.mean(0).numpy(), rtol=1e-6)
        assert np.allclose(sp["speakers"][spk]["lip_std"], y.std(0, unbiased=False).numpy(), rtol=1e-5)
        x = torch.cat([f.speech[f.lf0_voiced[:, 0], :13].double() for f in fs])
        assert np.allclose(sp["speakers"][spk]["speech_mean"][:13], x.mean(0).numpy(), rtol=1e-6, atol=1e-6)
    a, b = sp["speakers"]["A"], sp["speakers"]["B"]
    assert np.allclose(b["lip_mean"], SCALE * np.array(a["lip_mean"]) + [0.0, OFFSET], atol=1e-3)
    assert np.allclose(b["lip_std"], SCALE * np.array(a["lip_std"]), rtol=1e-4)


@pytest.mark.slow
def test_pooled_model_maps_each_speakers_range_back(pooled):
    """The same speech given as A's voice, its lips mapped to A's and to B's range: B's = 1.5 A's + (0, 5 mm)
    exactly (B's lips are that map of A's); on the held-out utterances, scored as evaluate.py does, B's
    synthesis is that map of A's too, while the model trained without per-speaker normalisation gives both the
    same lips."""
    from torchlip.corpus.readers import open_corpora
    from torchlip.evaluation.data import synthesize_pairs
    from torchlip.synthesis import LipSynthesizer

    corpus = open_corpora([pooled["A"], pooled["B"]])
    audio = corpus["a_vtl0140"].load_audio()
    synth = LipSynthesizer.load(pooled["norm"], speaker="A")
    ya = synth.synth(audio.waveform, audio.sample_rate)
    synth.set_speaker("A", "B")
    yb = synth.synth(audio.waveform, audio.sample_rate)
    assert torch.allclose(yb.trajectory.double(), SCALE * ya.trajectory.double() + torch.tensor([0.0, OFFSET]),
                          atol=1e-3)
    assert yb.lip_calibration["opening"] != ya.lip_calibration["opening"]
    with pytest.raises(ValueError, match="knows the speakers"):
        synth.set_speaker("Z")

    def outputs(model):
        """``{id: synthesised (T, 2)}`` of the held-out utterances as evaluate.py scores them (the speaker of
        each utterance its folder's)."""
        s = LipSynthesizer.load(model)
        meta = json.loads((model / "model.json").read_text())
        test = corpus.select(["?_vtl014?"])
        return {p.id: p.synthesised.double() for p in synthesize_pairs(s, meta, test, pooled["dir"] / "cache",
                                                                        progress=False)}

    norm, plain = outputs(pooled["norm"]), outputs(pooled["plain"])
    assert len(norm) == len(plain) == 4
    for i in ("vtl0140", "vtl0141"):
        a, b = norm["a_" + i], norm["b_" + i]
        assert torch.allclose(b, SCALE * a + torch.tensor([0.0, OFFSET], dtype=torch.float64), atol=1e-3)
        # without it, one voice gets one lip range: B's lips are A's, 5 mm of protrusion and a third of the
        # opening's range short
        assert torch.allclose(plain["b_" + i], plain["a_" + i], atol=1e-4)


@pytest.mark.slow
def test_adapt_to_a_new_speaker(pooled, tmp_path):
    tmp = pooled["dir"]
    c = make_speaker(tmp_path / "C", IDS[:8] + IDS[-2:], "C", "c_", scale=0.8, offset=-3.0, gain=2.0, tilt=0.3)
    r = train_py(["--adapt", str(pooled["norm"]), "--data", str(c), "--out", str(tmp_path / "adapted"),
                  "--set", 'corpus.test_glob=["c_vtl014?"]'], cwd=tmp)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "held-out (2 utterances)" in r.stdout
    meta = json.loads((tmp_path / "adapted" / "model.json").read_text())
    assert sorted(meta["corpus"]["speakers"]["speakers"]) == ["A", "B", "C"]
    assert meta["training"]["method"] == "map" and meta["training"]["adapted_from"] == str(pooled["norm"])
    from safetensors.torch import load_file  # the means moved, the covariances did not

    before = load_file(str(pooled["norm"] / "model.safetensors"))
    after = load_file(str(tmp_path / "adapted" / "model.safetensors"))
    assert not torch.allclose(before["means"], after["means"])
    assert not torch.allclose(before["covariances"], after["covariances"])
    assert torch.equal(before["log_transitions"], after["log_transitions"])
    r = train_py(["--adapt", str(pooled["norm"]), "--data", str(c), "--out", str(tmp_path / "means"), "--no-eval",
                  "--map-means-only", "--tau", "5", "--set", 'corpus.test_glob=["c_vtl014?"]'], cwd=tmp)
    assert r.returncode == 0, r.stderr[-2000:]
    means_only = load_file(str(tmp_path / "means" / "model.safetensors"))
    assert torch.equal(before["covariances"], means_only["covariances"])
    assert json.loads((tmp_path / "means" / "model.json").read_text())["training"]["tau"] == 5.0
    # a model trained without per-speaker normalisation cannot be adapted: one line, status 2
    r = train_py(["--adapt", str(pooled["plain"]), "--data", str(c), "--out", str(tmp_path / "no")], cwd=tmp)
    assert r.returncode == 2 and r.stderr.startswith("train.py: ") and "per-speaker" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "no").exists()


TINY_ENSEMBLE = """
[model]
kind = "ensemble"
[ensemble]
members = ["joint", "neural"]
seeds = 1
weights = [0.5, 0.5]
workers = 1
[corpus]
root = "demo"
test_glob = ["*vtl014[01]"]
[features]
cache = "{cache}"
[joint]
components = 4
context = 2
pca = 8
iterations = 25
[neural]
hidden = 8
layers = 1
epochs = 2
head = "regression"
progress = false
"""


@pytest.mark.slow
def test_pooled_ensemble_adapts_every_member(pooled, tmp_path):
    """An ensemble of a joint and a neural member pooled over A and B keeps each range (B's = the map of A's), and
    --adapt adapts both members: MAP for the joint one, two epochs from the pooled weights for the neural one."""
    from safetensors.torch import load_file

    from torchlip.corpus.readers import open_corpora
    from torchlip.synthesis import LipSynthesizer

    toml = tmp_path / "ens.toml"
    toml.write_text(TINY_ENSEMBLE.format(cache=pooled["dir"] / "cache"))
    r = train_py(["--config", str(toml), "--data", str(pooled["A"]), "--data", str(pooled["B"]), "--out",
                  str(tmp_path / "ens"), "--quiet", "--no-eval"], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    meta = json.loads((tmp_path / "ens" / "model.json").read_text())
    assert sorted(meta["corpus"]["speakers"]["speakers"]) == ["A", "B"]
    audio = open_corpora([pooled["A"]])["a_vtl0140"].load_audio()
    synth = LipSynthesizer.load(tmp_path / "ens", speaker="A")
    ya = synth.synth(audio.waveform, audio.sample_rate).trajectory.double()
    synth.set_speaker("A", "B")
    yb = synth.synth(audio.waveform, audio.sample_rate).trajectory.double()
    assert torch.allclose(yb, SCALE * ya + torch.tensor([0.0, OFFSET], dtype=torch.float64), atol=1e-3)

    c = make_speaker(tmp_path / "C", IDS[:6] + IDS[-2:], "C", "c_", scale=0.8, offset=-3.0, gain=2.0, tilt=0.3)
    r = train_py(["--adapt", str(tmp_path / "ens"), "--data", str(c), "--out", str(tmp_path / "adapted"),
                  "--adapt-epochs", "2", "--set", 'corpus.test_glob=["c_vtl014?"]'], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "held-out (2 utterances)" in r.stdout
    out = json.loads((tmp_path / "adapted" / "model.json").read_text())
    assert sorted(out["corpus"]["speakers"]["speakers"]) == ["A", "B", "C"]
    for e in out["members"]:
        m = json.loads((tmp_path / "adapted" / e["dir"] / "model.json").read_text())
        assert m["training"]["adapted_from"] == str(tmp_path / "ens" / e["dir"])
        assert m["training"]["method"] == ("map" if e["kind"] == "joint" else "fine-tune")
        assert "C" in m["corpus"]["speakers"]["speakers"]
        before = load_file(str(tmp_path / "ens" / e["dir"] / "model.safetensors"))
        after = load_file(str(tmp_path / "adapted" / e["dir"] / "model.safetensors"))
        assert any(not torch.equal(before[k], after[k]) for k in before)
        if e["kind"] == "neural":  # the pooled normalisation is kept
            assert torch.equal(before["in_mean"], after["in_mean"]) and torch.equal(before["out_std"], after["out_std"])
    LipSynthesizer.load(tmp_path / "adapted", speaker="C")
