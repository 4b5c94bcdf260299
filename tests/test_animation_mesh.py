"""Mesh I/O keeps vertex order; a user's mesh + rig JSON behaves like the built-in face."""

import numpy as np
import pytest
import torch

from torchlip.animation import LipRig, Mesh, default_face, load_face, load_mesh, save_mesh


def scrambled_mesh():
    """A mesh trimesh would change if allowed: duplicate vertices, an unreferenced one, shuffled order."""
    rng = np.random.default_rng(0)
    v = rng.normal(size=(12, 3))
    v[5] = v[2]  # duplicate position (trimesh's merge_vertices would weld it)
    f = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7], [7, 8, 9], [9, 10, 0], [1, 3, 5]])  # vertex 11 unreferenced
    colors = rng.integers(0, 256, size=(12, 4), dtype=np.uint8)
    colors[:, 3] = 255
    return Mesh(v, f, colors)


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_round_trip_keeps_vertex_order(tmp_path, suffix):
    m = scrambled_mesh()
    p = tmp_path / f"m{suffix}"
    save_mesh(m, p)
    back = load_mesh(p)
    np.testing.assert_allclose(back.vertices, m.vertices, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(back.faces, m.faces)
    if suffix != ".obj":
        np.testing.assert_array_equal(back.colors, m.colors)
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_bad_mesh_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        load_mesh(tmp_path / "nope.obj")
    with pytest.raises(ValueError, match="unsupported"):
        load_mesh(tmp_path / "x.stl")
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="empty.obj"):
        load_mesh(empty)
    with pytest.raises(ValueError, match="vertex that does not exist"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]))


def test_default_face_is_a_valid_mesh():
    mesh, spec = default_face()
    assert mesh.colors is not None and mesh.faces.max() < len(mesh.vertices)
    tm = mesh.to_trimesh()
    assert len(tm.vertices) == len(mesh.vertices)  # process=False: nothing merged
    # Faces look towards the viewer (+Z) on the face patch (cavity excluded).
    n = tm.face_normals
    lips_and_skin = mesh.vertices[mesh.faces].mean(1)[:, 2] > -0.012
    assert (n[lips_and_skin, 2] > 0).mean() > 0.95
    # The lips are separate along the slit: both source vertices exist, 2 mm apart.
    up, lo = spec.source_vertices[:2]
    assert up != lo
    assert (mesh.vertices[up, 1] - mesh.vertices[lo, 1]) == pytest.approx(0.002)


def test_user_mesh_and_rig_json_drive_the_same_animation(tmp_path):
    mesh, spec = default_face(columns=41, rows=12)
    save_mesh(mesh, tmp_path / "face.ply")
    spec.save(tmp_path / "rig.json")
    mesh2, spec2 = load_face(tmp_path / "face.ply", tmp_path / "rig.json")
    traj = torch.tensor([[2.0, 50.0], [12.0, 46.0]])
    a = LipRig(mesh.vertices, mesh.faces, spec)(traj)
    b = LipRig(mesh2.vertices, mesh2.faces, spec2)(traj)
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    spec.source_vertices = [0, 1, 2, 10**7]
    spec.save(tmp_path / "bad_rig.json")
    with pytest.raises(ValueError, match="bad_rig.json"):
        load_face(tmp_path / "face.ply", tmp_path / "bad_rig.json")
