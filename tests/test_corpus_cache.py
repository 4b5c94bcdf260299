import json

import numpy as np
import pytest
import soundfile as sf
import torch

from torchlip.corpus import FeatureCache, FeatureConfig, extract_features, open_corpus


def _corpus(tmp_path):
    root = tmp_path / "c"
    (root / "audio").mkdir(parents=True)
    (root / "motion").mkdir()
    t = np.arange(8000) / 16000
    x = 0.3 * np.sin(2 * np.pi * 180 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 3 * t))
    sf.write(root / "audio" / "a.wav", x.astype(np.float32), 16000)
    n = 50
    o = np.linspace(5, 20, n)
    z = np.zeros(n)
    np.save(root / "motion" / "a.npy", np.stack([np.stack([z, o / 2], 1), np.stack([z, -o / 2], 1)], 1))
    (root / "corpus.json").write_text(json.dumps({"motion_rate": 100, "markers": ["UL", "LL"]}))
    return root


def test_cache_hit_equals_fresh_and_stores_plain_tensors(tmp_path):
    root = _corpus(tmp_path)
    cache = FeatureCache(tmp_path / "cache")
    u = open_corpus(root)[0]
    f1 = cache.get(u)
    f2 = cache.get(u)
    assert (cache.misses, cache.hits) == (1, 1)
    fresh = extract_features(u)
    for k, v in fresh.tensors().items():
        assert torch.equal(f2.tensors()[k], v.to(f2.tensors()[k].dtype)), k
    assert f2.lip_names == fresh.lip_names
    files = list((tmp_path / "cache").iterdir())
    assert len(files) == 1 and files[0].suffix == ".safetensors"
    from safetensors.torch import load_file

    assert set(load_file(str(files[0]))) == {"speech", "lf0", "lf0_voiced", "lips", "lips_valid"}


def test_cache_never_serves_stale_features(tmp_path):
    root = _corpus(tmp_path)
    cache = FeatureCache(tmp_path / "cache")
    u = open_corpus(root)[0]
    k1 = cache.key(u)
    f1 = cache.get(u)
    # change the motion file's content (same size, same name)
    a = np.load(root / "motion" / "a.npy")
    a[:, 0, 1] += 1.0
    np.save(root / "motion" / "a.npy", a)
    u = open_corpus(root)[0]
    assert cache.key(u) != k1
    f2 = cache.get(u)
    assert cache.misses == 2
    assert torch.allclose(f2.lips[:, 0], f1.lips[:, 0] + 1.0, atol=1e-4)
    # a different configuration is a different entry
    other = FeatureCache(tmp_path / "cache", FeatureConfig(frame_shift=0.005))
    assert other.key(u) != cache.key(u)
    assert other.get(u).n_frames == 2 * f2.n_frames - 1


def test_damaged_entry_is_recomputed(tmp_path):
    root = _corpus(tmp_path)
    cache = FeatureCache(tmp_path / "cache")
    u = open_corpus(root)[0]
    cache.get(u)
    cache.path(u).write_bytes(b"garbage")
    f = cache.get(u)
    assert cache.misses == 2 and torch.isfinite(f.speech).all()
