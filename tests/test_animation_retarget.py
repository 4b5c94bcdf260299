"""Retargeting onto an avatar: the bounded smooth least-squares solve against SciPy's BVLS, its implicit
gradients against finite differences, closures and openings on the three procedural heads (and on an arbitrary
target set: the geometry decides), and the written glTF: every original byte kept, the validator's verdict,
the animation channels as glTF defines them."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from torchlip.animation.avatar import decode_accessor, encode_glb, load_avatar, read_gltf_raw
from torchlip.animation.procedural_avatars import procedural_avatar, write_procedural_avatar
from torchlip.animation.retargeting import measure, retarget, write_retargeted
from torchlip.functional.retarget import box_qp, dct_basis, laplacian_apply, lsq_terms, qp_objective, retarget_weights

REPO = Path(__file__).resolve().parents[1]
FPS = 30.0


# --- the solve -----------------------------------------------------------------------------------------------


def dense_oracle(A, r, s, ridge, lam, lo=0.0, hi=1.0):
    """The same programme stacked as one dense bounded least-squares problem, solved by scipy's BVLS."""
    from scipy.optimize import lsq_linear

    T, K = r.shape[0], A.shape[1]
    eye = np.eye(T * K)
    rows, rhs = [], []
    for t in range(T):
        blk = eye[t * K : (t + 1) * K]
        rows += [(s[:, None] * A) @ blk, np.sqrt(ridge)[:, None] * blk]
        rhs += [s * r[t], np.zeros(K)]
    for t in range(1, T):
        rows.append(np.sqrt(lam) * (eye[t * K : (t + 1) * K] - eye[(t - 1) * K : t * K]))
        rhs.append(np.zeros(K))
    res = lsq_linear(np.vstack(rows), np.concatenate(rhs), bounds=(lo, hi), method="bvls", tol=1e-14)
    return res.x.reshape(T, K)


@pytest.mark.parametrize("seed, T, K, lam, bounds", [(0, 30, 8, 0.3, (0, 1)), (1, 17, 5, 0.0, (0, 1)),
                                                     (2, 25, 12, 4.0, (0, 1)), (3, 12, 4, 0.5, (-0.5, 2.0))])
def test_box_qp_matches_scipy_bvls(seed, T, K, lam, bounds):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(3, K, generator=g, dtype=torch.float64)
    r = 3 * torch.randn(T, 3, generator=g, dtype=torch.float64)
    s = torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64)
    ridge = 0.01 + 0.05 * torch.rand(K, generator=g, dtype=torch.float64)
    M, B = lsq_terms(A, r, s, ridge)
    W = box_qp(M, B, lam, *bounds)
    oracle = dense_oracle(A.numpy(), r.numpy(), s.numpy(), ridge.numpy(), lam, *bounds)
    np.testing.assert_allclose(W.numpy(), oracle, atol=1e-8)
    assert ((W > bounds[0]) & (W < bounds[1])).any() and ((W == bounds[0]) | (W == bounds[1])).any()  # both kinds
    assert qp_objective(W, M, B, lam) <= qp_objective(torch.as_tensor(oracle), M, B, lam) + 1e-9


def test_leading_dimensions_are_independent_problems():
    g = torch.Generator().manual_seed(4)
    A = torch.randn(3, 6, generator=g, dtype=torch.float64)
    r = 2 * torch.randn(3, 20, 3, generator=g, dtype=torch.float64)
    s, ridge = torch.ones(3, dtype=torch.float64), torch.full((6,), 0.02, dtype=torch.float64)
    batched = retarget_weights(A, r, s, ridge, 0.7)
    for i in range(3):
        torch.testing.assert_close(batched[i], retarget_weights(A, r[i], s, ridge, 0.7), atol=1e-9, rtol=0)


def test_the_dct_diagonalises_the_smoothness():
    T = 9
    P, sigma = dct_basis(T)
    D = torch.diff(torch.eye(T, dtype=torch.float64), dim=0)  # (T-1, T)
    torch.testing.assert_close(P @ torch.diag(sigma) @ P.T, D.T @ D, atol=1e-12, rtol=0)
    torch.testing.assert_close(P.T @ P, torch.eye(T, dtype=torch.float64), atol=1e-12, rtol=0)
    W = torch.randn(T, 4, dtype=torch.float64)
    torch.testing.assert_close(laplacian_apply(W), D.T @ D @ W, atol=1e-12, rtol=0)


@pytest.mark.parametrize("T", [1, 2, 7, 64])
def test_the_fft_transforms_are_the_dense_basis(T):
    from torchlip.functional.retarget import dct_fft, idct_fft

    P, _ = dct_basis(T)
    x = torch.randn(2, T, 3, dtype=torch.float64)
    torch.testing.assert_close(dct_fft(x), P.T @ x, atol=1e-12, rtol=0)
    torch.testing.assert_close(idct_fft(x), P @ x, atol=1e-12, rtol=0)


def test_long_trajectories_solve_with_ffts(monkeypatch):
    import torchlip.functional.retarget as R

    g = torch.Generator().manual_seed(5)
    A = torch.randn(3, 6, generator=g, dtype=torch.float64)
    r = 2 * torch.randn(40, 3, generator=g, dtype=torch.float64)
    s, ridge = torch.ones(3, dtype=torch.float64), torch.full((6,), 0.03, dtype=torch.float64)
    dense = retarget_weights(A, r, s, ridge, 0.4)
    monkeypatch.setattr(R, "DENSE_DCT_MAX", 8)
    torch.testing.assert_close(retarget_weights(A, r, s, ridge, 0.4), dense, atol=1e-9, rtol=0)


def test_implicit_gradients_match_finite_differences():
    g = torch.Generator().manual_seed(1)
    A = torch.randn(3, 5, generator=g, dtype=torch.float64).requires_grad_()
    r = (2 * torch.randn(12, 3, generator=g, dtype=torch.float64)).requires_grad_()
    s = torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64, requires_grad=True)
    ridge = torch.full((5,), 0.05, dtype=torch.float64, requires_grad=True)
    lam = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    W = retarget_weights(A, r, s, ridge, lam)
    assert ((W > 0) & (W < 1)).sum() >= 5 and (W == 0).any() and (W == 1).any()
    assert torch.autograd.gradcheck(retarget_weights, (A, r, s, ridge, lam), eps=1e-6, atol=1e-5)


def test_bad_solver_input():
    A, s, ridge = torch.randn(3, 4, dtype=torch.float64), torch.ones(3, dtype=torch.float64), 0.1
    r = torch.zeros(5, 3, dtype=torch.float64)
    r[2, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        retarget_weights(A, r, s, ridge)
    with pytest.raises(ValueError, match=r"\(F, K\)"):
        retarget_weights(A, torch.zeros(5, 2, dtype=torch.float64), s, ridge)
    M, B = lsq_terms(A, torch.zeros(5, 3, dtype=torch.float64), s, ridge)
    with pytest.raises(ValueError, match="smooth"):
        box_qp(M, B, -1.0)
    with pytest.raises(ValueError, match="no frames"):
        box_qp(M, B[:0])


# --- onto avatars ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def heads(tmp_path_factory):
    d = tmp_path_factory.mktemp("heads")
    return {k: write_procedural_avatar(d / f"{k}.glb", k) for k in ("arkit", "rpm", "vrm")}


CAL = {"opening": {"closed": 0.5, "rest": 5.0, "open": 12.0}, "width": {"closed": 46.0, "rest": 50.0, "open": 54.0}}
CLOSED = slice(40, 46)


def speech(T=96):
    """Opening and width (mm, a speaker of CAL): syllables, a held closure at frames 40-45, a wide open vowel."""
    t = torch.arange(T, dtype=torch.float64) / FPS
    op = 6 + 5 * torch.sin(2 * np.pi * 1.7 * t)
    op[CLOSED] = 0.3
    op[70:76] = 13.0
    wd = 50 + 3 * torch.sin(2 * np.pi * 0.6 * t)
    return torch.stack([op, wd], 1)


def gap(avatar, W):
    L = avatar.landmark_positions(np.asarray(W))
    return L[:, 0, 1] - L[:, 1, 1]


@pytest.mark.parametrize("kind", ["arkit", "rpm", "vrm"])
def test_closures_close_and_openings_open(heads, kind):
    a = load_avatar(heads[kind])
    traj = speech()
    W = retarget(a, traj, ("opening", "width"), FPS, CAL)
    assert W.shape == (len(traj), len(a.target_names)) and W.dtype == torch.float64
    assert (W >= 0).all() and (W <= 1).all()
    g = gap(a, W)
    geo = measure(a)
    assert g[CLOSED].max() <= 0.05 * g.max(), (g[CLOSED], g.max())
    assert g.max() >= 0.9 * (geo.open - geo.closed)  # the widest vowel opens as far as one target can
    # the opening follows the speaker's, mapped from their range onto the avatar's
    want = geo.closed + (traj[:, 0].numpy() - 0.5) / 11.5 * (geo.open - geo.closed)
    assert np.corrcoef(g, want)[0, 1] > 0.97
    # targets outside the mouth stay still
    for name in ("browInnerUp", "cheekPuff", "blink"):
        if name in a.target_names:
            assert W[:, a.target_names.index(name)].abs().max() < 1e-6


def test_width_follows_where_the_avatar_can_widen(heads):
    a = load_avatar(heads["arkit"])
    traj = speech()
    traj[:, 0] = 6.0  # hold the opening: only the width moves
    W = retarget(a, traj, ("opening", "width"), FPS, CAL)
    L = a.landmark_positions(W.numpy())
    width = L[:, 2, 0] - L[:, 3, 0]
    assert np.corrcoef(width, traj[:, 1].numpy())[0, 1] > 0.95
    assert np.ptp(width) > 3.0  # mm: the speaker's ±3 mm scaled by the mouth sizes (46.3 / 50)


def test_an_arbitrary_target_set_the_geometry_decides(heads, tmp_path):
    """The ARKit head with its targets renamed and shuffled: the same weights, permuted."""
    gltf, blob = procedural_avatar("arkit")
    names = gltf["meshes"][0]["extras"]["targetNames"]
    perm = np.random.default_rng(3).permutation(len(names))
    prim = gltf["meshes"][0]["primitives"][0]
    prim["targets"] = [prim["targets"][k] for k in perm]
    gltf["meshes"][0]["extras"]["targetNames"] = [f"Key {i:02d}" for i in range(len(names))]
    (tmp_path / "shuffled.glb").write_bytes(encode_glb(gltf, blob))
    named = retarget(heads["arkit"], speech(), ("opening", "width"), FPS, CAL)
    arbitrary = retarget(tmp_path / "shuffled.glb", speech(), ("opening", "width"), FPS, CAL)
    torch.testing.assert_close(arbitrary, named[:, perm], atol=1e-7, rtol=0)


def test_a_synthesis_result_and_its_calibration(heads):
    from torchlip.synthesis import Synthesis

    import torchlip.animation

    traj = speech().float()
    out = Synthesis(traj, ("opening", "width"), FPS, lip_calibration=CAL)
    assert torchlip.animation.retarget is retarget
    W = torchlip.animation.retarget(heads["rpm"], out)
    assert W.dtype == torch.float32
    torch.testing.assert_close(W, retarget(heads["rpm"], traj.double(), ("opening", "width"), FPS, CAL).float())
    # without a calibration the trajectory's own percentiles are the speaker's range
    own = retarget(heads["rpm"], traj.double(), ("opening", "width"), FPS)
    g = gap(load_avatar(heads["rpm"]), own)
    assert g[CLOSED].max() <= 0.05 * g.max()


def test_a_partial_calibration_is_completed_from_the_trajectory(heads):
    from torchlip.features.lips import lip_calibration

    traj = speech()
    own = lip_calibration([traj], ["opening", "width"])
    partial = retarget(heads["arkit"], traj, ("opening", "width"), FPS, {"opening": CAL["opening"]})
    full = retarget(heads["arkit"], traj, ("opening", "width"), FPS, {"opening": CAL["opening"], "width": own["width"]})
    torch.testing.assert_close(partial, full, atol=0, rtol=0)
    assert not torch.allclose(partial, retarget(heads["arkit"], traj, ("opening", "width"), FPS, CAL), atol=1e-4)


def test_gradient_flows_to_the_trajectory(heads):
    a = load_avatar(heads["vrm"])
    traj = speech(24).requires_grad_()
    W = retarget(a, traj, ("opening", "width"), FPS, CAL)
    jaw = a.target_names.index("aa")
    W[:, jaw].sum().backward()
    assert torch.isfinite(traj.grad).all() and traj.grad[:, 0].abs().sum() > 0
    # finite difference on one open frame
    eps = 1e-4
    t2 = speech(24)
    t2[5, 0] += eps
    fd = (retarget(a, t2, ("opening", "width"), FPS, CAL)[:, jaw].sum() - W[:, jaw].sum().detach()) / eps
    assert float(traj.grad[5, 0]) == pytest.approx(float(fd), rel=1e-3, abs=1e-6)


def test_landmarks_no_target_opens(heads):
    from torchlip.animation.avatar import AvatarError

    with pytest.raises(AvatarError, match=r"rpm\.glb: no usable mouth targets.*\[0, 1, 2, 3\].*viseme_sil, viseme_PP"):
        retarget(heads["rpm"], speech(), ("opening", "width"), FPS, CAL, landmarks=[0, 1, 2, 3])


def test_bad_trajectories(heads):
    with pytest.raises(ValueError, match="opening"):
        retarget(heads["rpm"], torch.zeros(5, 1), ("width",), FPS)
    bad = speech()
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        retarget(heads["rpm"], bad, ("opening", "width"), FPS, CAL)
    with pytest.raises(ValueError, match="frame_rate"):
        retarget(heads["rpm"], speech(), ("opening", "width"), 0.0, CAL)


# --- the written file ----------------------------------------------------------------------------------------


def written(heads, tmp_path, kind, suffix=".glb"):
    a = load_avatar(heads[kind])
    W = retarget(a, speech(), ("opening", "width"), FPS, CAL)
    out = write_retargeted(a, W, FPS, tmp_path / f"talk{suffix}")
    return a, W, out


def decode_json_glb(path):
    """An independent reading: pygltflib's own GLB parser, and its accessors read with plain NumPy."""
    import pygltflib

    doc = pygltflib.GLTF2().load(str(path))
    return doc, doc.binary_blob()


@pytest.mark.parametrize("kind", ["arkit", "rpm", "vrm"])
def test_every_original_byte_and_entry_is_kept(heads, tmp_path, kind):
    a, W, out = written(heads, tmp_path, kind)
    before, bufs0, bin0 = read_gltf_raw(heads[kind])
    after, bufs1, bin1 = read_gltf_raw(out)
    assert bin1[: len(bin0)] == bin0  # the BIN chunk grew at its end only
    for key in before:
        if key in ("buffers", "accessors", "bufferViews", "animations"):
            continue
        assert after[key] == before[key], key  # meshes, nodes, materials, scenes, extensions, asset: as they were
    n_acc, n_view = len(before["accessors"]), len(before["bufferViews"])
    assert after["accessors"][:n_acc] == before["accessors"] and after["bufferViews"][:n_view] == before["bufferViews"]
    for i in range(n_acc):
        np.testing.assert_array_equal(decode_accessor(after, bufs1, i), decode_accessor(before, bufs0, i))
    assert after["buffers"][0]["byteLength"] > before["buffers"][0]["byteLength"]
    assert [an["name"] for an in after["animations"]] == ["torchlip"]


def test_the_animation_is_glTF_morph_weights_on_the_avatars_nodes(heads, tmp_path):
    a, W, out = written(heads, tmp_path, "rpm")
    doc, blob = decode_json_glb(out)
    anim = doc.animations[-1]
    by_node = {}
    for ch in anim.channels:
        assert ch.target.path == "weights"
        s = anim.samplers[ch.sampler]
        assert s.interpolation == "LINEAR"
        times_acc, out_acc = doc.accessors[s.input], doc.accessors[s.output]

        def read(acc):
            bv = doc.bufferViews[acc.bufferView]
            return np.frombuffer(blob, dtype=np.float32, count=acc.count, offset=(bv.byteOffset or 0) + (acc.byteOffset or 0))

        times = read(times_acc)
        np.testing.assert_allclose(times, np.arange(len(W)) / FPS, atol=1e-6)
        K = len(doc.meshes[doc.nodes[ch.target.node].mesh].primitives[0].targets)
        assert out_acc.count == len(W) * K  # glTF: one weight per target per key
        by_node[doc.nodes[ch.target.node].name] = read(out_acc).reshape(len(W), K)
    assert sorted(by_node) == ["Wolf3D_Head", "Wolf3D_Teeth"]  # the skull has no targets: no channel
    np.testing.assert_allclose(by_node["Wolf3D_Head"], W.numpy(), atol=1e-6)
    np.testing.assert_allclose(by_node["Wolf3D_Teeth"], W.numpy(), atol=1e-6)  # same names, same weights


def test_gltf_output_and_a_buffer_file_elsewhere(heads, tmp_path):
    """.glb → .gltf (the BIN chunk becomes a data URI), and a .gltf whose buffer is a file beside it, written to
    another folder (the URI is made to point back at the file)."""
    a, W, out = written(heads, tmp_path, "vrm", ".gltf")
    before, bufs0, _ = read_gltf_raw(heads["vrm"])
    after, bufs1, bin1 = read_gltf_raw(out)
    assert bin1 is None and bufs1[0][: len(bufs0[0])] == bufs0[0][: before["buffers"][0]["byteLength"]]
    assert len(after["buffers"]) == 2 and after["buffers"][1]["uri"].startswith("data:")
    again = load_avatar(out)
    np.testing.assert_array_equal(again.mouth_mesh.deltas, a.mouth_mesh.deltas)

    src = tmp_path / "src"
    src.mkdir()
    gltf = json.loads(json.dumps(before))
    (src / "head.bin").write_bytes(bufs0[0])
    gltf["buffers"] = [{"byteLength": before["buffers"][0]["byteLength"], "uri": "head.bin"}]
    (src / "head.gltf").write_text(json.dumps(gltf))
    user = load_avatar(src / "head.gltf")
    W2 = retarget(user, speech(), ("opening", "width"), FPS, CAL)
    torch.testing.assert_close(W2, W)
    dst = tmp_path / "dst" / "deep"
    out2 = write_retargeted(user, W2, FPS, dst / "talk.gltf")
    assert json.loads(out2.read_text())["buffers"][0]["uri"] == "../../src/head.bin"
    np.testing.assert_array_equal(load_avatar(out2).mouth_mesh.positions, user.mouth_mesh.positions)
    out3 = write_retargeted(user, W2, FPS, dst / "talk.glb")  # a GLB needs its BIN chunk as buffer 0
    g3, b3, bin3 = read_gltf_raw(out3)
    assert g3["buffers"][1]["uri"] == "../../src/head.bin" and all(v["buffer"] == 1 for v in g3["bufferViews"][: len(before["bufferViews"])])
    np.testing.assert_array_equal(load_avatar(out3).mouth_mesh.deltas, user.mouth_mesh.deltas)


def test_bad_writes_leave_nothing(heads, tmp_path):
    a = load_avatar(heads["rpm"])
    W = torch.zeros(5, len(a.target_names))
    with pytest.raises(ValueError, match=r"\.glb or \.gltf"):
        write_retargeted(a, W, FPS, tmp_path / "talk.fbx")
    with pytest.raises(ValueError, match="weights must be"):
        write_retargeted(a, W[:, :3], FPS, tmp_path / "talk.glb")
    with pytest.raises(ValueError, match="fps"):
        write_retargeted(a, W, 0.0, tmp_path / "talk.glb")
    assert not list(tmp_path.iterdir())


def _validator():
    node = shutil.which("node")
    if node is None:
        return None
    r = subprocess.run([node, "-e", "console.log(require.resolve('gltf-validator'))"], capture_output=True, text=True, cwd=REPO)
    return node if r.returncode == 0 else None


def validate(paths):
    """The Khronos validator's issues for each file (one node process for all)."""
    script = ("const v=require('gltf-validator');const fs=require('fs');"
              "Promise.all(process.argv.slice(1).map(f=>v.validateBytes(new Uint8Array(fs.readFileSync(f)))))"
              ".then(rs=>console.log(JSON.stringify(rs.map(r=>r.issues)))).catch(e=>{console.error(e);process.exit(1)})")
    r = subprocess.run([_validator(), "-e", script, *map(str, paths)], capture_output=True, text=True, timeout=120,
                       cwd=REPO, env={**os.environ})
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.skipif(_validator() is None, reason="Khronos gltf-validator (npm) not installed; npm install gltf-validator")
def test_khronos_validator_passes_the_avatars_and_their_animations(heads, tmp_path):
    kinds = ["arkit", "rpm", "vrm"]
    outs = [written(heads, tmp_path / k, k)[2] for k in kinds]
    as_gltf = written(heads, tmp_path / "json", "vrm", ".gltf")[2]  # the .gltf (JSON, data URIs) too
    issues = validate([heads[k] for k in kinds] + outs + [as_gltf])
    for kind, src, res in zip(kinds + ["vrm"], issues[:3] + issues[2:3], issues[3:]):
        assert src["numErrors"] == 0 and src["numWarnings"] == 0, (kind, src["messages"])
        assert res["numErrors"] == 0 and res["numWarnings"] == 0, (kind, res["messages"])
        assert [m["code"] for m in res["messages"]] == [m["code"] for m in src["messages"]], kind  # nothing new
    assert [m["code"] for m in issues[2]["messages"]] == ["UNSUPPORTED_EXTENSION"]  # VRMC_vrm: kept, not validated


# --- the command line --------------------------------------------------------------------------------------------


def test_animate_an_avatar_from_a_trajectory_file(heads, tmp_path, capsys):
    from torchlip.animation.export import write_trajectory
    from torchlip.cli import main

    traj = speech()
    write_trajectory(tmp_path / "t.csv", traj.numpy(), ("opening", "width"), FPS)
    out = tmp_path / "talking.glb"
    assert main(["animate", "--trajectory", str(tmp_path / "t.csv"), "--avatar", str(heads["arkit"]),
                 "--out", str(out), "--fps", "30"]) == 0
    import re

    T = int(re.search(r"morph-target animation of mesh 'Head': (\d+) frames at 30 fps", capsys.readouterr().out)[1])
    assert T in (95, 96)  # the file's times, printed to the microsecond, give its frame rate
    a = load_avatar(heads["arkit"])
    gltf, bufs, _ = read_gltf_raw(out)
    (ch,) = gltf["animations"][0]["channels"]
    W = decode_accessor(gltf, bufs, gltf["animations"][0]["samplers"][0]["output"]).reshape(T, -1)
    g = gap(a, W)
    # no calibration in a file: the trajectory's own range; the held closure closes
    assert g[CLOSED].max() <= 0.05 * g.max() and ch["target"] == {"node": 1, "path": "weights"}
    # --landmarks: the same lips given by hand give the same file
    ids = ",".join(map(str, a.landmarks))
    assert main(["animate", "--trajectory", str(tmp_path / "t.csv"), "--avatar", str(heads["arkit"]),
                 "--landmarks", ids, "--out", str(tmp_path / "same.glb")]) == 0
    assert (tmp_path / "same.glb").read_bytes() == out.read_bytes()


def test_animate_avatar_errors_are_one_line(heads, tmp_path, capsys):
    from torchlip.animation.export import write_trajectory
    from torchlip.cli import main

    write_trajectory(tmp_path / "t.csv", speech().numpy(), ("opening", "width"), FPS)
    (tmp_path / "face.glb").write_text("not a model")
    base = ["animate", "--trajectory", str(tmp_path / "t.csv")]
    cases = [
        (["--avatar", str(tmp_path / "face.glb"), "--out", str(tmp_path / "o.glb")], r"face\.glb: not a glTF file"),
        (["--avatar", str(heads["rpm"]), "--out", str(tmp_path / "o.json"), "--format", "arkit-json"], "--out must be .glb or .gltf"),
        (["--landmarks", "1,2,3,4", "--out", str(tmp_path / "o.glb")], "--landmarks goes with --avatar"),
        (["--avatar", str(heads["rpm"]), "--landmarks", "1,2,3,99999", "--out", str(tmp_path / "o.glb")],
         r"rpm\.glb: landmark vertex id\(s\) \[99999\] out of range"),
        (["--avatar", str(tmp_path / "nope.glb"), "--out", str(tmp_path / "o.glb")], r"nope\.glb: avatar file not found"),
    ]
    import re

    for extra, pattern in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("torchlip: ") and re.search(pattern, err[0]), (extra, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["face.glb", "t.csv"]


HASKINS = REPO.parent / "shared" / "data" / "haskins-ieee"


@pytest.mark.skipif(not HASKINS.is_dir(), reason="../shared/data/haskins-ieee not present")
@pytest.mark.slow
def test_every_closure_of_the_trajectory_is_a_closure_on_every_avatar_haskins(hmm_model, heads, tmp_path):
    """On the Haskins sentences (never heard by the model), at each labelled bilabial (B, M, P; ±20 ms) the avatar's
    lip gap, measured on the deformed mesh of the written file's weights, relative to its gap at the most open
    frame, is at most the trajectory's own relative opening there + 3 %, and ≤ 15 % wherever the trajectory
    closes (its opening within 15 % of its range of the speaker's closed value). How often the trajectory closes
    is the model's business (docs/avatars.md: the default model closes all 6)."""
    pytest.importorskip("pocketsphinx")
    import soundfile as sf

    from torchlip import LipSynthesizer
    from torchlip.animation.rig import resample
    from torchlip.cli import main
    from torchlip.corpus import open_corpus

    synth = LipSynthesizer.load(hmm_model, recognizer="pocketsphinx")
    closures = 0
    for utt in open_corpus(HASKINS):
        a = utt.load_audio()
        bil = [s for s in utt.load_labels() if s.label.rstrip("012").upper() in ("B", "M", "P")]
        assert len(bil) == 3
        out = synth.synth(a.waveform, a.sample_rate, text=utt.load_text())
        cal = out.lip_calibration["opening"]
        op = resample(out.trajectory[:, :1].double(), out.frame_rate, FPS)[:, 0].numpy()
        rel = (op - cal["closed"]) / (op.max() - cal["closed"])
        spans = [slice(max(int((s.start - 0.02) * FPS), 0), int(np.ceil((s.end + 0.02) * FPS)) + 1) for s in bil]
        closures += sum(rel[sp].min() <= 0.15 for sp in spans)
        wav = tmp_path / f"{utt.id}.wav"
        sf.write(wav, a.waveform[0].numpy(), a.sample_rate)
        (tmp_path / f"{utt.id}.txt").write_text(utt.load_text() + "\n")
        for kind, head in heads.items():
            path = tmp_path / f"{utt.id}-{kind}.glb"
            assert main(["animate", "--model", str(hmm_model), "--audio", str(wav), "--text", str(tmp_path / f"{utt.id}.txt"),
                         "--recognizer", "pocketsphinx", "--avatar", str(head), "--out", str(path)]) == 0
            av = load_avatar(head)
            gltf, bufs, _ = read_gltf_raw(path)
            W = decode_accessor(gltf, bufs, gltf["animations"][0]["samplers"][0]["output"]).reshape(-1, len(av.target_names))
            deformed = av.mouth_mesh.deform(W)  # glTF's morphing of the file's weights
            g = deformed[:, av.landmarks[0], 1] - deformed[:, av.landmarks[1], 1]
            assert len(g) == len(op)
            for s, sp in zip(bil, spans):
                ratio, want = g[sp].min() / g.max(), rel[sp].min()
                assert ratio <= max(want, 0.0) + 0.03, (utt.id, kind, s, ratio, want)
                if want <= 0.15:
                    assert ratio <= 0.15, (utt.id, kind, s, ratio)
    assert closures >= 3  # the test has closures to check
