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


def test_marker_coordinates_as_motion_features(tmp_path):
    """[features] markers: every coordinate of the named markers joins the motion stream, deltas included."""
    from torchlip.corpus import FeatureConfig, extract_features, open_demo_corpus

    utt = open_demo_corpus()["vtl0003"]
    plain = extract_features(utt)
    both = extract_features(utt, FeatureConfig(markers=("UL", "LL")))
    D0 = len(plain.lip_names) // 3
    names = both.lip_names
    assert names[:D0] == plain.lip_names[:D0]
    assert names[D0:D0 + 4] == ("UL_x", "UL_y", "LL_x", "LL_y")
    assert names[len(names) // 3 + D0] == "d_UL_x"
    D = len(names) // 3
    # statics of the original features are unchanged; the opening equals |UL_y - LL_y| for this corpus
    assert torch.allclose(both.lips[:, :D0], plain.lips[:, :D0])
    opening = (both.lips[:, names.index("UL_y")] - both.lips[:, names.index("LL_y")]).abs()
    assert torch.allclose(opening, plain.lips[:, 0], atol=1e-3)
    # deltas of the marker columns follow the windows
    x = both.lips[:, names.index("UL_x")].double()
    d = both.lips[:, D + names.index("UL_x")].double()
    assert torch.allclose(d[1:-1], 0.5 * (x[2:] - x[:-2]), atol=1e-5)
    assert FeatureConfig().to_json() == FeatureConfig(markers=()).to_json()  # old cache keys kept
    assert FeatureConfig.from_dict(__import__("json").loads(FeatureConfig(markers=("UL",)).to_json())) == \
        FeatureConfig(markers=("UL",))
    with pytest.raises(ValueError, match="no marker"):
        extract_features(utt, FeatureConfig(markers=("NOSE",)))
