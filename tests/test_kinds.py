"""The model-kind contract: a kind registered from inside a test trains, saves, loads, synthesises, evaluates,
resumes and joins an ensemble through the public entry points alone; every real kind passes the same steps."""

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

import torchlip
from torchlip.config import ConfigError, Section, config_from_dict, load_config
from torchlip.kinds import ModelKind, get_kind, kind_names, register_kind, unregister_kind
from torchlip.synthesis import FrameSynthesizer, LipSynthesizer, Synthesis, load_module_files

from fixture_models import REPO

pytestmark = pytest.mark.slow


# --- a fifth kind, defined here: ridge regression from the speech statics to the static lips ----------------


@dataclass
class RidgeConfig(Section):
    ridge: float = 1.0  # the L2 penalty on the weights (standardised inputs)
    seed: int = 0  # (a frame-level kind's section has a seed: an ensemble offsets it per member)

    def validate(self) -> None:
        if self.ridge <= 0:
            raise ValueError(f"ridge = {self.ridge!r}: must be > 0")


class RidgeModel(torch.nn.Module):
    def __init__(self, n_in: int, n_out: int):
        super().__init__()
        self.register_buffer("weight", torch.zeros(n_in + 1, n_out, dtype=torch.float64))
        self.register_buffer("gv_mean", torch.ones(n_out, dtype=torch.float64))


def _inputs(speech, lf0, voiced):
    x = torch.cat([speech.double(), lf0.double() * voiced.double(), voiced.double()], -1)
    return torch.cat([x, torch.ones(x.shape[0], 1, dtype=torch.float64)], -1)


class RidgeSynthesizer(FrameSynthesizer):
    kind = "ridge"

    def __init__(self, model, feature_config, lip_names, frame_rate, meta=None):
        self.model, self.feature_config, self.lip_names = model, feature_config, tuple(lip_names)
        self.frame_rate, self.meta = float(frame_rate), meta or {}

    @classmethod
    def _load(cls, model_dir, meta, **kwargs):
        model, fc = load_module_files(model_dir, meta, "ridge",
                                      lambda sec, m, fc: RidgeModel(fc.speech_dim + 2 * fc.lf0_dim, len(m["lip_names"])))
        return cls(model, fc, meta["lip_names"], meta["frame_rate"], meta)

    def synth_features(self, speech, lf0, voiced):
        return [Synthesis((_inputs(s, f, v) @ self.model.weight).float(), self.lip_names, self.frame_rate)
                for s, f, v in zip(speech, lf0, voiced)]


def train_ridge(cfg, out, *, resume=False, log=print, progress=True, splits=None):
    from torchlip.corpus import frame_items, screened_splits
    from torchlip.evaluation.heldout import evaluate_split
    from torchlip.evaluation.report import to_json
    from torchlip.io import atomic_dir
    from torchlip.modeldir import model_meta

    sec = cfg.kind_section("ridge")
    splits = splits if splits is not None else screened_splits(cfg, log)
    motion, fc = list(cfg.features.motion), splits.feature_config
    items = frame_items(splits.train, motion)
    X = torch.cat([_inputs(it["speech"], it["lf0"], it["voiced"])[it["valid"]] for it in items])
    Y = torch.cat([it["y"][it["valid"], : len(motion)].double() for it in items])
    model = RidgeModel(X.shape[1] - 1, len(motion))
    eye = torch.eye(X.shape[1], dtype=torch.float64) * sec.ridge
    model.weight.copy_(torch.linalg.solve(X.T @ X + eye, X.T @ Y))
    model.gv_mean.copy_(torch.stack([it["y"][it["valid"], : len(motion)].double().var(0, unbiased=False)
                                     for it in items]).mean(0))
    synth = RidgeSynthesizer(model, fc, motion, 1.0 / fc.frame_shift)
    metrics = evaluate_split(synth, frame_items(splits.test, motion))
    synth.meta = model_meta("ridge", cfg, features=json.loads(fc.to_json()), lip_names=motion,
                            frame_rate=1.0 / fc.frame_shift, corpus=splits.record(),
                            screening=splits.screening, metrics={"test": to_json(metrics)},
                            training={"resumed": resume})
    with atomic_dir(Path(out)) as tmp:
        synth.save(tmp)
    return Path(out)


@pytest.fixture
def ridge_kind():
    register_kind(ModelKind("ridge", train=train_ridge, synthesizer=RidgeSynthesizer, section="ridge",
                            config=RidgeConfig, frame_level=True))
    yield get_kind("ridge")
    unregister_kind("ridge")


def _ridge_config(cache, **ridge):
    return config_from_dict({"model": {"kind": "ridge"}, "ridge": ridge,
                             "corpus": {"root": "demo", "test_glob": ["vtl014[01]"], "max_utterances": 8},
                             "features": {"cache": str(cache)}}, "<ridge>")


def _tensors(model_dir):
    from safetensors.torch import load_file

    return {p.relative_to(model_dir).as_posix(): load_file(str(p)) for p in sorted(Path(model_dir).rglob("*.safetensors"))}


def test_a_kind_registered_in_a_test_runs_through_every_public_entry_point(ridge_kind, hmm_model, tmp_path):
    cache = hmm_model.parent / "cache"
    cfg = _ridge_config(cache, ridge=0.5)
    assert "ridge" in kind_names() and cfg.ridge == RidgeConfig(ridge=0.5)  # its section is typed and checked
    with pytest.raises(ConfigError, match=r"\[ridge\] ridge = -1.0: must be > 0"):
        _ridge_config(cache, ridge=-1.0)
    with pytest.raises(ConfigError, match=r"\[ridge\] ridge: expected a number"):
        _ridge_config(cache, ridge="high")

    out = torchlip.train(cfg, out=tmp_path / "ridge", log=lambda m: None)  # train
    synth = LipSynthesizer.load(out)  # load through the registry
    assert isinstance(synth, RidgeSynthesizer) and synth.lip_names == ("opening", "protrusion")
    utt = next(u for u in torchlip.open_corpus("demo") if u.id == "vtl0140")
    res = synth.synth_file(utt.files[0])  # synthesise through the shared front end and speech chunks
    assert res.trajectory.shape[1] == 2 and torch.isfinite(res.trajectory).all()
    meta = json.loads((out / "model.json").read_text())
    assert meta["kind"] == "ridge" and meta["config"]["ridge"] == {"ridge": 0.5, "seed": 0}
    assert meta["metrics"]["test"]["n_utterances"] == 2  # evaluated on its held-out split while training

    first = _tensors(out)["model.safetensors"]
    resumed = torchlip.train(cfg, out=tmp_path / "ridge", resume=True, log=lambda m: None)  # resume
    assert json.loads((resumed / "model.json").read_text())["training"] == {"resumed": True}
    assert all(torch.equal(first[k], v) for k, v in _tensors(resumed)["model.safetensors"].items())

    # evaluate.py scores it like any kind
    from torchlip.evaluation.cli import main as evaluate

    assert evaluate(["--model", str(out), "--out", str(tmp_path / "report"), "--figures", "0", "--no-progress"]) == 0
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert report["model"]["kind"] == "ridge" and report["n_utterances"] == 2
    assert report["correlation"]["opening"] > 0.3  # a real model: it tracks the opening on held-out speech

    # an ensemble of two ridge members (seeds 0 and 1) trains and loads with no ensemble code knowing the kind
    ens = config_from_dict({"model": {"kind": "ensemble"}, "ensemble": {"members": ["ridge"], "seeds": 2,
                                                                        "spread": "gv", "workers": 1},
                            "ridge": {"ridge": 0.5}, "corpus": cfg.corpus.__dict__, "features": {"cache": str(cache)}})
    edir = torchlip.train(ens, out=tmp_path / "ens", log=lambda m: None)
    esynth = LipSynthesizer.load(edir)
    assert [m.kind for m in esynth.members] == ["ridge", "ridge"]
    assert [e["dir"] for e in json.loads((edir / "model.json").read_text())["members"]] == ["members/ridge-0",
                                                                                              "members/ridge-1"]
    assert torch.isfinite(esynth.synth_file(utt.files[0]).trajectory).all()

    # saving a loaded model gives back the same folder's tensors
    synth.save(tmp_path / "copy")
    copied = _tensors(tmp_path / "copy")["model.safetensors"]
    assert copied.keys() == first.keys() and all(torch.equal(first[k], v) for k, v in copied.items())


def test_a_kind_without_a_trainer_or_registered_twice_is_refused(ridge_kind):
    with pytest.raises(ValueError, match="already registered"):
        register_kind(ModelKind("ridge", train=train_ridge, synthesizer=RidgeSynthesizer))
    with pytest.raises(ValueError, match="section \\[ridge\\] belongs to kind 'ridge'"):
        register_kind(ModelKind("other", train=train_ridge, synthesizer=RidgeSynthesizer, section="ridge",
                                config=RidgeConfig))
    with pytest.raises(ValueError, match="expected letters"):
        ModelKind("two words", train=None, synthesizer=RidgeSynthesizer)
    with pytest.raises(ValueError, match="unknown model kind 'nosuch'"):
        get_kind("nosuch")
    with pytest.raises(ValueError, match="cannot be trained"):
        get_kind("test-replay").trainer()


# --- the same contract over every real kind -------------------------------------------------------------------


TINY = {
    "hmm": ["training.init_iterations=1", "training.embedded_iterations=1", "training.tied_iterations=1",
            "training.mixup_iterations=0", "model.mixtures={ speech = 1, lf0 = 1, lips = 1 }",
            "model.recognition_mixtures={ speech = 1, lf0 = 1 }", 'recognition.engine="hmm"'],
    "neural": ["model.kind=\"neural\"", "neural.hidden=8", "neural.layers=1", "neural.epochs=2", "neural.patience=0"],
    "joint": ["model.kind=\"joint\"", "joint.components=4", "joint.context=2", "joint.pca=8", "joint.iterations=10",
              'joint.transitions="ergodic"', "joint.hmm_iterations=1"],
    "ensemble": ["ensemble.seeds=1", "ensemble.workers=1", "neural.hidden=8", "neural.layers=1", "neural.epochs=2",
                 "neural.patience=0", "joint.components=4", "joint.context=2", "joint.pca=8", "joint.iterations=10",
                 "joint.hmm_iterations=1"],
}
RECIPE = {"hmm": "default", "neural": "neural", "joint": "stem-e2va", "ensemble": "stem-e2va"}


def test_every_real_kind_has_a_contract_test():
    assert set(TINY) == set(kind_names()) - {"test-replay"}


@pytest.mark.parametrize("kind", list(TINY))
def test_every_kind_trains_saves_loads_synthesises_evaluates_and_resumes(kind, hmm_model, tmp_path):
    cache = hmm_model.parent / "cache"
    sets = ['corpus.root="demo"', 'corpus.test_glob=["vtl014[01]"]', "corpus.max_utterances=8",
            f'features.cache="{cache}"', 'features.motion=["opening", "protrusion"]'] + TINY[kind]
    cfg = load_config(RECIPE[kind], overrides=sets)
    assert cfg.model.kind == kind
    out = torchlip.train(cfg, out=tmp_path / kind, progress=False, log=lambda m: None)
    synth = LipSynthesizer.load(out)
    assert synth.kind == kind and isinstance(synth, get_kind(kind).synthesizer_class())
    utt = next(u for u in torchlip.open_corpus("demo") if u.id == "vtl0140")
    res = synth.synth_file(utt.files[0])
    assert res.trajectory.shape[1] == len(synth.lip_names) and torch.isfinite(res.trajectory).all()
    synth.save(tmp_path / "saved")  # the kind's writer: the loaded model written back reads the same
    again = LipSynthesizer.load(tmp_path / "saved").synth_file(utt.files[0])
    assert torch.equal(again.trajectory, res.trajectory)
    from torchlip.evaluation.heldout import held_out

    assert held_out(out)["summary"]["n_utterances"] == 2
    resumed = torchlip.train(cfg, out=tmp_path / f"{kind}-again", resume=True, progress=False, log=lambda m: None)
    assert _tensors(resumed).keys() == _tensors(out).keys()
    for name, tensors in _tensors(out).items():  # deterministic: a resumed (or repeated) run is the same model
        assert all(torch.equal(tensors[k], _tensors(resumed)[name][k]) for k in tensors), name


def test_kinds_that_cannot_run_under_torchrun_say_so(ridge_kind, monkeypatch, tmp_path, capsys):
    """Every shipped kind splits its work over torchrun processes; a kind registered with distributed=False (the
    ridge kind here) is refused with one line from rank 0, before any process group or training."""
    from torchlip.training import main

    assert all(get_kind(k).distributed for k in ("hmm", "neural", "joint", "ensemble"))
    assert not ridge_kind.distributed
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match=r"kind = 'ridge' does not train under torchrun \(only \['hmm', 'neural'"):
        torchlip.train(_ridge_config(tmp_path / "cache"), out=tmp_path / "m")
    toml = tmp_path / "ridge.toml"
    toml.write_text('[model]\nkind = "ridge"\n[corpus]\nroot = "demo"\ntest_glob = ["vtl014[01]"]\n'
                    f'[features]\ncache = "{tmp_path / "cache"}"\n')
    for rank, lines in (("0", 1), ("1", 0)):
        monkeypatch.setenv("RANK", rank)
        assert main(["--config", str(toml), "--out", str(tmp_path / "e")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == lines and all("kind = 'ridge' does not train under torchrun" in e for e in err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ridge.toml"]  # no model, no checkpoint, no cache


def test_fit_on_tensors_gives_the_model_train_gives_on_the_corpus(hmm_model, tmp_path):
    """The estimator path: waveforms and static lips in memory train the same joint model as the corpus does."""
    from torchlip.corpus import FeatureCache

    cache = hmm_model.parent / "cache"
    sets = [f'features.cache="{cache}"', 'corpus.root="demo"', 'corpus.test_glob=["vtl014[01]"]',
            "corpus.max_utterances=6", 'features.motion=["opening", "protrusion"]',
            'model.kind="joint"', "joint.components=4", "joint.context=2", "joint.pca=8", "joint.iterations=10",
            'joint.transitions="ergodic"', "joint.hmm_iterations=1"]
    cfg = load_config("stem-e2va", overrides=sets)
    ref = LipSynthesizer.load(torchlip.train(cfg, out=tmp_path / "corpus", log=lambda m: None))
    corpus = torchlip.open_corpus("demo")
    train_ids = json.loads((tmp_path / "corpus" / "model.json").read_text())["corpus"]["train_ids"]
    fc = cfg.features.feature_config()
    feats = FeatureCache(str(cache), fc)
    audio, lips = [], []
    for uid in train_ids:
        utt = corpus[[u.id for u in corpus].index(uid)]
        a = utt.load_audio()
        f = feats.get(utt)
        audio.append(a.waveform)
        lips.append(f.lips[:, :2])  # the statics: opening, protrusion
    fitted = torchlip.fit(cfg, audio, lips, sample_rate=a.sample_rate, lip_names=("opening", "protrusion"),
                          log=lambda m: None)
    assert fitted.kind == "joint"
    # the same model to rounding: the corpus computes its deltas before rounding the lips to float32, fit after
    for k, v in ref.model.state_dict().items():
        torch.testing.assert_close(fitted.model.state_dict()[k], v, rtol=1e-4, atol=1e-5, msg=k)
    utt = next(u for u in corpus if u.id == "vtl0140")
    torch.testing.assert_close(fitted.synth_file(utt.files[0]).trajectory, ref.synth_file(utt.files[0]).trajectory,
                               rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="lips\\[0\\]: 5 frames for"):
        torchlip.fit(cfg, audio[:2], [lips[0][:5], lips[1]], sample_rate=a.sample_rate, lip_names=("opening", "protrusion"))
    with pytest.raises(ValueError, match="learns from labelled utterances"):
        torchlip.fit("default", audio, lips, sample_rate=a.sample_rate, lip_names=("opening", "protrusion"))


def test_train_py_help_is_plain_text_and_names_the_recipes(capsys):
    from torchlip.training import main

    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert ":func:" not in out and "``" not in out and "stem-e2va" in out
