"""glTF export round trips: read back with pygltflib and trimesh, skinned with glTF's own rules."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("pygltflib")

from torchlip.animation import LipRig, default_face
from torchlip.animation.gltf import read_gltf, write_gltf


@pytest.fixture(scope="module")
def face():
    mesh, spec = default_face(columns=41, rows=14)
    return mesh, spec, LipRig(mesh.vertices, mesh.faces, spec)


def trajectory(T=12):
    t = torch.arange(T, dtype=torch.float32)
    return torch.stack([2 + 8 * (1 - torch.cos(t / 2)), 50 - 3 * torch.sin(t / 3)], dim=1)


def write(tmp_path, face, suffix=".glb", fps=25.0):
    mesh, spec, rig = face
    feats = trajectory()
    tracks = rig.control_point_tracks(feats).double().numpy()
    path = tmp_path / f"a{suffix}"
    write_gltf(path, mesh, rig.weights.double().numpy(), spec.control_points, tracks, fps, extras={"torchlip": {"fps": fps}})
    return path, feats


def gltf_skin(d, frame):
    """glTF 2.0 skinning rules from the decoded file: joint = global(node) · inverseBind; v' = Σ w_k joint_k v."""
    nodes = d["nodes"]
    parent = {c: i for i, n in enumerate(nodes) for c in (n.children or [])}

    def local(i):
        t = d["translations"].get(i)
        M = np.eye(4)
        M[:3, 3] = t[frame] if t is not None else (nodes[i].translation or [0, 0, 0])
        assert nodes[i].rotation in (None, [0, 0, 0, 1]) and nodes[i].scale in (None, [1, 1, 1])
        return M

    def world(i):
        return (world(parent[i]) if i in parent else np.eye(4)) @ local(i)

    J = np.stack([world(j) @ ibm for j, ibm in zip(d["skin_joints"], d["inverse_bind"])])  # (J, 4, 4)
    vh = np.concatenate([d["positions"], np.ones((len(d["positions"]), 1))], 1)
    out = np.zeros((len(vh), 3))
    for k in range(4):
        out += d["weights"][:, k, None] * np.einsum("vij,vj->vi", J[d["joints"][:, k]], vh)[:, :3]
    return out


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_round_trip_skin_and_animation(tmp_path, face, suffix):
    mesh, spec, rig = face
    path, feats = write(tmp_path, face, suffix)
    d = read_gltf(path)
    np.testing.assert_allclose(d["positions"], mesh.vertices, atol=1e-7)
    np.testing.assert_array_equal(d["faces"], mesh.faces)
    np.testing.assert_array_equal(d["colors"], mesh.colors)
    assert [d["nodes"][j].name for j in d["skin_joints"]] == ["upper_lip", "lower_lip", "left_corner", "right_corner", "head"]
    # ≤ 4 influences, unit sums, same weights as the rig
    np.testing.assert_allclose(d["weights"].sum(1), 1.0, atol=1e-6)
    dense = np.zeros((len(mesh.vertices), 5))
    np.add.at(dense, (np.arange(len(dense))[:, None].repeat(4, 1), d["joints"]), d["weights"])
    np.testing.assert_allclose(dense, rig.weights.double().numpy(), atol=1e-6)
    np.testing.assert_allclose(d["times"], np.arange(len(feats)) / 25.0, atol=1e-6)
    expected = rig(feats).double().numpy()
    for frame in (0, 5, len(feats) - 1):
        np.testing.assert_allclose(gltf_skin(d, frame), expected[frame], atol=2e-6)
    assert json.loads(json.dumps(d["doc"].asset.extras))["torchlip"]["fps"] == 25.0


def test_mesh_without_colours(tmp_path, face):
    from torchlip.animation import Mesh

    mesh, spec, rig = face
    plain = Mesh(mesh.vertices, mesh.faces)
    tracks = rig.control_point_tracks(trajectory(3)).double().numpy()
    write_gltf(tmp_path / "p.glb", plain, rig.weights.double().numpy(), spec.control_points, tracks, 30.0)
    d = read_gltf(tmp_path / "p.glb")
    assert d["colors"] is None and len(d["times"]) == 3
    np.testing.assert_allclose(gltf_skin(d, 2), rig(trajectory(3)).double().numpy()[2], atol=2e-6)


def test_trimesh_reads_the_same_geometry_in_order(tmp_path, face):
    import trimesh

    mesh, _, _ = face
    path, _ = write(tmp_path, face)
    scene = trimesh.load(str(path), process=False)
    (geom,) = scene.geometry.values()
    np.testing.assert_allclose(geom.vertices, mesh.vertices, atol=1e-7)
    np.testing.assert_array_equal(geom.faces, mesh.faces)


def test_bad_arguments(tmp_path, face):
    mesh, spec, rig = face
    w = rig.weights.double().numpy()
    tracks = np.zeros((3, 4, 3))
    with pytest.raises(ValueError, match=r"\.glb or \.gltf"):
        write_gltf(tmp_path / "a.fbx", mesh, w, spec.control_points, tracks, 30)
    with pytest.raises(ValueError, match="weights"):
        write_gltf(tmp_path / "a.glb", mesh, w[:, :4], spec.control_points, tracks, 30)
    with pytest.raises(ValueError, match="tracks"):
        write_gltf(tmp_path / "a.glb", mesh, w, spec.control_points, tracks[:, :3], 30)
    assert not list(tmp_path.iterdir())
    (tmp_path / "junk.glb").write_bytes(b"not a gltf")
    with pytest.raises(ValueError, match="junk.glb"):
        read_gltf(tmp_path / "junk.glb")


def _validator():
    node = shutil.which("node")
    if node is None:
        return None
    r = subprocess.run([node, "-e", "console.log(require.resolve('gltf-validator'))"], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1])
    return node if r.returncode == 0 else None


@pytest.mark.skipif(_validator() is None, reason="Khronos gltf-validator (npm) not installed; npm install gltf-validator")
def test_khronos_validator_reports_no_issues(tmp_path, face):
    path, _ = write(tmp_path, face)
    script = (
        "const v=require('gltf-validator');const fs=require('fs');"
        "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])))"
        ".then(r=>console.log(JSON.stringify(r.issues))).catch(e=>{console.error(e);process.exit(1)})"
    )
    r = subprocess.run([_validator(), "-e", script, str(path)], capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[1], env={**os.environ})
    assert r.returncode == 0, r.stderr
    issues = json.loads(r.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
