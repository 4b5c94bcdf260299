"""Model directories for the evaluation and A/B-kit tests: a model kind that replays the recorded motion
(exact scores known), the configs of a tiny HMM system and a tiny joint model (the trained fixtures are in
``conftest.py``), and :func:`train_py`, which runs ``train.py`` in a subprocess."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from torchlip.corpus import FeatureCache, FeatureConfig, open_corpus
from torchlip.corpus.labels import Segment
from torchlip.evaluation import UtterancePair
from torchlip.kinds import ModelKind, register_kind
from torchlip.synthesis import LipSynthesizer, Synthesis

REPO = Path(__file__).resolve().parents[1]
TEST_IDS = ["vtl0130", "vtl0131", "vtl0140"]


# --- a model that replays the recorded motion ----------------------------------------------------------------


class ReplaySynthesizer(LipSynthesizer):
    """Returns the reference lip features of the utterance whose audio it is given, delayed by
    ``model.json``'s ``shift`` frames (edge-padded), with the reference units as its recognised units."""

    kind = "test-replay"

    @classmethod
    def _load(cls, model_dir, meta, **kwargs):
        self = cls()
        self.shift = int(meta.get("shift", 0))
        fc = FeatureConfig.from_dict(meta["features"])
        cache = FeatureCache(meta["config"]["features"]["cache"], fc)
        corpus = open_corpus(meta["corpus"]["root"])
        self.by_audio = {}
        for utt in corpus.select(meta["corpus"]["test_ids"] + meta.get("extra_ids", [])):
            f = cache.get(utt)
            D = len(f.lip_names) // 3
            self.by_audio[utt.load_audio().waveform.shape[-1]] = (f.lips[:, :D].clone(), f.lip_names[:D], f.labels)
        self.frame_rate = 1.0 / fc.frame_shift
        return self

    def _synth_batch(self, waveforms, sample_rate):
        out = []
        for w in waveforms:
            traj, names, labels = self.by_audio[w.shape[-1]]
            if self.shift:
                traj = torch.cat([traj[:1].expand(self.shift, -1), traj[: -self.shift]])
            units = [Segment(s.start, s.end, "sil" if s.label == "_" else "open") for s in labels or []]
            out.append(Synthesis(traj, tuple(names), self.frame_rate, units))
        return out


register_kind(ModelKind("test-replay", train=None, synthesizer="fixture_models:ReplaySynthesizer"), replace=True)


def make_model(path: Path, cache: Path, shift: int = 0, test_ids=TEST_IDS, inventory="2vis"):
    fc = FeatureConfig()
    features = dataclasses.asdict(fc)
    features["windows"] = [[l, r, list(c)] for l, r, c in fc.windows]
    path.mkdir(parents=True, exist_ok=True)
    meta = {"format": "torchlip.model", "version": 1, "kind": "test-replay", "shift": shift,
            "corpus": {"root": "demo", "layout": "", "test_glob": [], "test_ids": list(test_ids), "train_ids": []},
            "features": features, "lip_names": ["opening", "protrusion"],
            "config": {"units": {"inventory": inventory, "phone_set": "", "silence": "sil"},
                       "features": {"cache": str(cache)}}}
    (path / "model.json").write_text(json.dumps(meta))
    return path


TINY_HMM = """
[corpus]
root = "demo"
test_glob = ["vtl014[01]"]
max_utterances = 8
[features]
cache = "{cache}"
[training]
init_iterations = 1
embedded_iterations = 1
tied_iterations = 1
mixup_iterations = 1
[model]
max_skip = 0
mixtures = {{ speech = 1, lf0 = 1, lips = 1 }}
recognition_mixtures = {{ speech = 1, lf0 = 1 }}
[recognition]
engine = "hmm"
"""


TINY_JOINT = """
[model]
kind = "joint"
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
iterations = 25
transitions = "{transitions}"
hmm_iterations = 2
"""


def train_py(args, cwd, timeout=600):
    """``python train.py *args`` in ``cwd`` (one OpenMP thread), its output captured as text."""
    return subprocess.run([sys.executable, str(REPO / "train.py"), *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout, env=dict(os.environ, OMP_NUM_THREADS="1"))


# --- hand-made utterance pairs with known closings -------------------------------------------------------------


def square(closures, T=100, closed=5.0, open_=15.0, width=6):
    x = torch.full((T,), open_, dtype=torch.float64)
    for c in closures:
        x[c : c + width] = closed
    return x


def pair(uid, ref_closures, syn_closures, T=100, seed=0, **kw):
    g = torch.Generator().manual_seed(seed)
    ref = torch.stack([square(ref_closures, T), 10 + torch.randn(T, generator=g, dtype=torch.float64)], 1)
    syn = torch.stack([square(syn_closures, T), 10 + torch.randn(T, generator=g, dtype=torch.float64)], 1)
    return UtterancePair(uid, ref, syn, ("opening", "protrusion"), 100.0, **kw)
