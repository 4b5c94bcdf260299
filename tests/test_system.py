"""The HMM system end to end on (subsets of) the built-in VocalTractLab corpus: training, recognition,
synthesis, persistence, resume after kill -9, two processes, bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchlip import LipSynthesizer, metrics
from torchlip.config import ConfigError, config_from_dict
from torchlip.corpus import DEMO_CORPUS, FeatureCache, open_demo_corpus
from torchlip.synthesis import ModelFormatError
from torchlip.system import HMMSystem, Trainer, TrainingError, checkpoint_dir, chunk_bounds
from torchlip.corpus.labels import phone_units
from torchlip.system.data import contexts

# every test trains a tiny HMM system (the module's fixture or its own)
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
TRAIN_PY = ROOT / "train.py"


def tiny_config(tmp: Path, **over) -> dict:
    """A fast recipe on 36 training utterances (all steps run, fewer iterations)."""
    cfg = {
        "corpus": {"root": "demo", "test_glob": ["vtl014?"], "max_utterances": 36},
        "features": {"cache": str(tmp / "cache")},
        "training": {"init_iterations": 1, "embedded_iterations": 2, "tied_iterations": 1, "mixup_iterations": 1},
        "model": {"max_skip": 0, "mixtures": {"speech": 2, "lf0": 1, "lips": 1},
                  "recognition_mixtures": {"speech": 2, "lf0": 1}},
        "recognition": {"engine": "hmm"},
    }
    for sec, vals in over.items():
        cfg.setdefault(sec, {}).update(vals)
    return cfg


def write_toml(path: Path, cfg: dict) -> Path:
    def val(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines = []
    for sec, vals in cfg.items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {val(v)}" for k, v in vals.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("system")
    cfg = config_from_dict(tiny_config(tmp))
    out = Trainer(cfg, tmp / "model", progress=False, log=lambda m: None).run()
    return tmp, out


def _reference(model_dir: Path, ids):
    meta = json.loads((model_dir / "model.json").read_text())
    from torchlip.corpus import FeatureConfig

    cache = FeatureCache(meta["config"]["features"]["cache"], FeatureConfig.from_dict(meta["features"]))
    corpus = open_demo_corpus()
    return [(corpus[i], cache.get(corpus[i])) for i in ids]


def test_training_log_likelihood_increases(trained):
    _, model = trained
    hist = json.loads((model / "model.json").read_text())["training"]["history"]
    for prefix in ("embedded:", "init:"):
        ll = [h["log_likelihood"] for h in hist if h["step"].startswith(prefix)]
        assert len(ll) >= 2 and all(b > a for a, b in zip(ll, ll[1:])), (prefix, ll)
    first, last = hist[0]["log_likelihood"], hist[-1]["log_likelihood"]
    assert last > first + 10  # per frame: the system learned something
    assert all(set(h["streams"]) == {"speech", "lf0", "dlf0", "ddlf0", "lips"} for h in hist)


def test_recognition_beats_chance_and_opening_correlates(trained):
    _, model = trained
    synth = LipSynthesizer.load(model)
    meta = json.loads((model / "model.json").read_text())
    test_ids = meta["corpus"]["test_ids"]
    assert len(test_ids) == 10 and all(i.startswith("vtl014") for i in test_ids)
    total = metrics.RecognitionScore(0, 0, 0, 0)
    refs, syns, corr = [], [], []
    chance = []
    g = torch.Generator().manual_seed(0)
    for utt, feats in _reference(model, test_ids):
        audio = utt.load_audio()
        out = synth.synth(audio.waveform, audio.sample_rate)
        assert out.trajectory.shape == (feats.n_frames, 2)
        assert torch.isfinite(out.trajectory).all()
        ref_units = [s.label for s in phone_units(feats.labels, "eVis", "sampa-de", "sil")]
        hyp = [s.label for s in out.units]
        r = metrics.recognition_accuracy(ref_units, hyp)
        total = total + r
        # chance: the same number of units drawn uniformly from the inventory
        rnd = [synth.system.units[int(k)] for k in torch.randint(len(synth.system.units), (len(hyp),), generator=g)]
        chance.append(metrics.recognition_accuracy(ref_units, rnd))
        refs.append(feats.lips[:, 0])
        syns.append(out.trajectory[:, 0])
        # unit times are consecutive and cover the utterance
        assert out.units[0].start == 0 and abs(out.units[-1].end - feats.n_frames / 100) < 1e-6
        assert all(abs(a.end - b.start) < 1e-9 for a, b in zip(out.units, out.units[1:]))
    ch = metrics.RecognitionScore(0, 0, 0, 0)
    for c in chance:
        ch = ch + c
    assert total.correct > 2 * ch.correct and total.correct > 40, (total.correct, ch.correct)
    r = float(metrics.correlation(torch.cat(refs), torch.cat(syns)))
    assert r > 0.6, r


def test_save_load_gives_identical_output(trained, tmp_path):
    _, model = trained
    utt = open_demo_corpus()["vtl0145"]
    audio = utt.load_audio()
    a = LipSynthesizer.load(model).synth(audio.waveform, audio.sample_rate)
    HMMSystem.load(model).save(tmp_path / "copy")
    b = LipSynthesizer.load(tmp_path / "copy").synth(audio.waveform, audio.sample_rate)
    assert torch.equal(a.trajectory, b.trajectory)
    assert [tuple(s) for s in a.units] == [tuple(s) for s in b.units]
    assert torch.equal(a.states, b.states)
    # batched = one by one
    utt2 = open_demo_corpus()["vtl0146"]
    audio2 = utt2.load_audio()
    both = LipSynthesizer.load(model).synth([audio.waveform, audio2.waveform[0]], 16000)
    assert torch.equal(both[0].trajectory, a.trajectory)
    assert both[1].n_frames != both[0].n_frames


def test_model_directory_is_tensors_and_json_and_foreign_files_are_refused(trained, tmp_path):
    _, model = trained
    names = sorted(p.name for p in model.iterdir())
    assert names == ["model.json", "recognizer.safetensors", "tied.safetensors", "units.arpa"]
    meta = json.loads((model / "model.json").read_text())
    assert meta["format"] == "torchlip.model" and meta["kind"] == "hmm" and meta["units"][-1] == "sil"
    bad = tmp_path / "bad"
    shutil.copytree(model, bad)
    (bad / "model.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ModelFormatError, match="not a torchlip model"):
        LipSynthesizer.load(bad)
    shutil.copytree(model, tmp_path / "bad2")
    torch.save({"x": torch.zeros(1)}, tmp_path / "bad2" / "recognizer.safetensors")  # a pickle, not safetensors
    with pytest.raises(ModelFormatError, match="recognizer.safetensors"):
        LipSynthesizer.load(tmp_path / "bad2")


def test_trees_answer_unseen_contexts(trained):
    _, model = trained
    system = HMMSystem.load(model)
    # consecutive identical units are merged, so (u, u, u) never occurs in training
    unseen = [(u, u, u) for u in system.units[:4]] + [("sil", "C_labiodental", "sil")]
    cd = system.cd_model(unseen)
    for s, pool in system.pools.items():
        ids = cd.state_to_pool(s)
        assert ids.shape == (len(unseen) * system.num_states,)
        assert int(ids.min()) >= 0 and int(ids.max()) < pool.num_states
    # the leaves of an unseen context are those its questions lead to: same answers → same leaves
    a = system.tree_leaves([("C_bilabial", "V_open", "C_bilabial")])["lips"]
    b = system.tree_leaves([("C_bilabial", "V_open", "C_bilabial")])["lips"]
    assert torch.equal(a, b)


def test_long_input_is_chunked_at_pauses(trained):
    _, model = trained
    synth = LipSynthesizer.load(model)
    corpus = open_demo_corpus()
    waves = [corpus[f"vtl014{i}"].load_audio().waveform[0] for i in range(6)]
    w = torch.cat(waves)
    whole = synth.synth(w, 16000)
    calls = []
    own = synth.own_recognizer
    chunks = own.chunks
    own.chunks = lambda streams: calls.append(chunks(streams)) or calls[-1]
    own.max_chunk_seconds = 3.0
    chunked = synth.synth(w, 16000)
    assert calls and len(calls[-1]) >= w.shape[0] / 16000 / 3.0 - 1  # it did cut the input into chunks
    assert chunked.n_frames == whole.n_frames
    r = float(metrics.correlation(whole.trajectory[:, 0], chunked.trajectory[:, 0]))
    assert r > 0.8, r  # recognition differs a little near the cuts; the trajectories agree
    assert all(b.start >= a.start for a, b in zip(chunked.units, chunked.units[1:]))
    # chunk cutting
    e = torch.ones(1000)
    e[290] = -5.0
    assert chunk_bounds(e, 300, search=50) == [(0, 290), (290, 580), (580, 880), (880, 1000)] or \
        chunk_bounds(e, 300, search=50)[0] == (0, 290)
    b = chunk_bounds(torch.randn(5000), 700)
    assert b[0][0] == 0 and b[-1][1] == 5000 and all(y - x <= 700 for x, y in b)
    assert all(p[1] == q[0] for p, q in zip(b, b[1:]))


# -- command line: resume after kill -9, bad input, two processes -----------------------------------------------


def _run(args, **kw):
    return subprocess.run([sys.executable, str(TRAIN_PY), *args], capture_output=True, text=True, cwd=kw.pop("cwd", None),
                          timeout=kw.pop("timeout", 900), **kw)


def _tensors(model_dir: Path) -> dict:
    from safetensors.torch import load_file

    out = {}
    for f in ("recognizer.safetensors", "tied.safetensors"):
        out.update({f"{f}:{k}": v for k, v in load_file(str(model_dir / f)).items()})
    return out


def test_resume_after_kill_gives_the_same_model(tmp_path):
    cfg = tiny_config(tmp_path, corpus={"max_utterances": 14})
    toml = write_toml(tmp_path / "tiny.toml", cfg)
    ref = _run(["--config", str(toml), "--out", str(tmp_path / "ref"), "--quiet", "--no-eval"])
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "killed"
    ck = checkpoint_dir(out)
    proc = subprocess.Popen([sys.executable, str(TRAIN_PY), "--config", str(toml), "--out", str(out), "--quiet",
                             "--no-eval"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 600
    while time.time() < deadline:
        p = ck / "progress.json"
        if p.exists():
            try:
                if len(json.loads(p.read_text())["done"]) >= 6:  # well inside the recipe
                    break
            except (ValueError, OSError):
                pass
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "training finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists()  # nothing half-written where the model goes
    res = _run(["--config", str(toml), "--out", str(out), "--quiet", "--no-eval", "--resume"])
    assert res.returncode == 0, res.stderr
    assert "resuming from" in res.stdout
    a, b = _tensors(tmp_path / "ref"), _tensors(out)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=1e-6, atol=1e-6), k
    ma = json.loads((tmp_path / "ref" / "model.json").read_text())
    mb = json.loads((out / "model.json").read_text())
    assert ma["trees"] == mb["trees"]
    assert not ck.exists()


def test_two_processes_give_the_same_model(tmp_path):
    pytest.importorskip("torch.distributed")
    cfg = tiny_config(tmp_path, corpus={"max_utterances": 14})
    toml = write_toml(tmp_path / "tiny.toml", cfg)
    # the same thread count in both runs, so every batch's float32 E-step is computed identically
    env = dict(os.environ, OMP_NUM_THREADS="1")
    one = _run(["--config", str(toml), "--out", str(tmp_path / "one"), "--quiet", "--no-eval"], env=env)
    assert one.returncode == 0, one.stderr
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          str(TRAIN_PY), "--config", str(toml), "--out", str(tmp_path / "two"), "--quiet", "--no-eval"],
                         capture_output=True, text=True, env=env, timeout=900)
    assert two.returncode == 0, two.stderr[-3000:]
    meta = json.loads((tmp_path / "two" / "model.json").read_text())
    assert meta["training"]["processes"] == 2
    a, b = _tensors(tmp_path / "one"), _tensors(tmp_path / "two")
    assert a.keys() == b.keys()
    worst = max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
    print(f"largest difference between the 1- and 2-process models: {worst:.3g}")
    assert worst <= 1e-6, worst


def _mini_corpus(tmp: Path, ids=("vtl0000", "vtl0001", "vtl0002", "vtl0003")) -> Path:
    root = tmp / "corpus"
    for sub in ("audio", "motion", "labels"):
        (root / sub).mkdir(parents=True)
    for i in ids:
        shutil.copy(DEMO_CORPUS / "audio" / f"{i}.wav", root / "audio")
        shutil.copy(DEMO_CORPUS / "motion" / f"{i}.npy", root / "motion")
        shutil.copy(DEMO_CORPUS / "labels" / f"{i}.lab", root / "labels")
    shutil.copy(DEMO_CORPUS / "corpus.json", root)
    return root


def _bad_run(tmp: Path, data: Path, strict: bool = False, **over):
    cfg = tiny_config(tmp, corpus={"test_glob": [], "max_utterances": 0, "on_error": "fail" if strict else "exclude"},
                      **over)
    toml = write_toml(tmp / "bad.toml", cfg)
    out = tmp / "out"
    res = _run(["--config", str(toml), "--data", str(data), "--out", str(out), "--quiet"])
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert not out.exists()
    assert "Traceback" not in res.stderr
    return res.stderr


def test_corpus_without_usable_utterances(tmp_path):
    root = _mini_corpus(tmp_path)
    shutil.rmtree(root / "motion")
    err = _bad_run(tmp_path, root)
    assert "only 0 of 4 train utterances are usable" in err
    assert all(f"  vtl000{k}: no lip motion" in err for k in range(4))


def _prepared(tmp: Path, data: Path) -> Trainer:
    """The trainer after its data preparation (the screening), without training."""
    cfg = config_from_dict(tiny_config(tmp, corpus={"root": str(data), "test_glob": [], "max_utterances": 0}))
    t = Trainer(cfg, tmp / "never", progress=False, log=lambda m: None)
    t.prepare()
    return t


def test_labels_with_unknown_phones(tmp_path):
    root = _mini_corpus(tmp_path)
    lab = root / "labels" / "vtl0002.lab"
    lines = lab.read_text().splitlines()
    a, b, _ = lines[1].split()
    lines[1] = f"{a} {b} QQ"
    lab.write_text("\n".join(lines) + "\n")
    t = _prepared(tmp_path, root)  # left out, the rest trains
    assert [it.id for it in t.items] == ["vtl0000", "vtl0001", "vtl0003"]
    (f,) = t.screening.findings
    assert f.id == "vtl0002" and f.action == "exclude" and "'QQ'" in f.reason
    err = _bad_run(tmp_path, root, strict=True)
    assert "vtl0002: excluded:" in err and "'QQ'" in err


def test_audio_too_short_and_silent(tmp_path):
    import soundfile

    root = _mini_corpus(tmp_path)
    soundfile.write(root / "audio" / "vtl0001.wav", torch.zeros(16000).numpy(), 16000)
    err = _bad_run(tmp_path, root, strict=True)
    assert "vtl0001: excluded:" in err and "silent" in err.lower()
    soundfile.write(root / "audio" / "vtl0002.wav", (0.1 * torch.randn(20)).numpy(), 16000)
    t = _prepared(tmp_path, root)
    assert [it.id for it in t.items] == ["vtl0000", "vtl0003"]
    why = {i: " | ".join(f.reason for f in t.screening.findings if f.id == i) for i in t.screening.excluded}
    assert "silent" in why["vtl0001"] and "shorter than min_duration" in why["vtl0002"]


def test_unknown_config_key_is_named(tmp_path):
    toml = tmp_path / "c.toml"
    toml.write_text("[model]\nstates = 3\nmixturez = 2\n")
    res = _run(["--config", str(toml), "--out", str(tmp_path / "out")])
    assert res.returncode == 2 and "mixturez" in res.stderr and "[model]" in res.stderr
    assert not (tmp_path / "out").exists()
    with pytest.raises(ConfigError, match="nosuch"):
        config_from_dict({"nosuch": {}})


@pytest.mark.parametrize("method", ["mge", "trajectory"])
def test_refinement_through_mlpg_lowers_its_objective(tmp_path, method):
    cfg = config_from_dict(tiny_config(tmp_path, corpus={"max_utterances": 12, "test_glob": ["vtl014[0-3]"]},
                                       refine={"method": method, "iterations": 12, "learning_rate": 0.05}))
    out = Trainer(cfg, tmp_path / "m", progress=False, log=lambda m: None).run()
    meta = json.loads((out / "model.json").read_text())
    obj = [h["objective"] for h in meta["training"]["history"] if h["step"].startswith("refine:")]
    assert len(obj) == 12
    assert obj[-1] < obj[0] - 1e-3 * abs(obj[0]), obj
    # the refined model still synthesises, and its generation error on the training data went down with MGE
    synth = LipSynthesizer.load(out)
    a = open_demo_corpus()["vtl0000"].load_audio()
    res = synth.synth(a.waveform, a.sample_rate)
    assert torch.isfinite(res.trajectory).all()


def test_motion_stream_comes_from_the_config(tmp_path):
    """The generated stream is whatever [features] motion names: here opening plus raw marker coordinates."""
    cfg = config_from_dict(tiny_config(tmp_path, corpus={"max_utterances": 10, "test_glob": ["vtl014[0-3]"]},
                                       features={"markers": ["UL", "LL"], "motion": ["opening", "UL_y", "LL_x"]}))
    out = Trainer(cfg, tmp_path / "m", progress=False, log=lambda m: None).run()
    synth = LipSynthesizer.load(out)
    assert synth.lip_names == ("opening", "UL_y", "LL_x")
    a = open_demo_corpus()["vtl0141"].load_audio()
    res = synth.synth(a.waveform, a.sample_rate)
    assert res.trajectory.shape[1] == 3 and torch.isfinite(res.trajectory).all()
    # upper lip y (half the opening, positive) and the opening move together
    assert float(metrics.correlation(res.trajectory[:, 0], res.trajectory[:, 1])) > 0.8


def test_animate_command_runs_the_trained_model(trained, tmp_path):
    """`torchlip animate --model DIR --audio WAV` synthesises and writes a skinned glTF."""
    _, model = trained
    from torchlip.cli import main

    wav = DEMO_CORPUS / "audio" / "vtl0142.wav"
    assert main(["animate", "--model", str(model), "--audio", str(wav), "--out", str(tmp_path / "talk.glb")]) == 0
    import pygltflib

    g = pygltflib.GLTF2().load(str(tmp_path / "talk.glb"))
    assert g.skins and g.animations
    assert main(["animate", "--model", str(model), "--audio", str(tmp_path / "nope.wav"),
                 "--out", str(tmp_path / "x.glb")]) == 2
