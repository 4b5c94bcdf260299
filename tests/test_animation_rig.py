"""The control rig: feature → control-point translations, calibration, the default face's behaviour."""

import json

import numpy as np
import pytest
import torch

from torchlip.animation import LipRig, RigSpec, default_face, feature_translations, load_rig, resample


@pytest.fixture(scope="module")
def face():
    mesh, spec = default_face()
    return mesh, spec, LipRig(mesh.vertices, mesh.faces, spec)


def test_feature_translations_follow_the_documented_mapping():
    neutral = torch.tensor([2.0, 50.0, 0.0])
    f = torch.tensor([[2.0, 50.0, 0.0], [12.0, 50.0, 0.0], [2.0, 46.0, 0.0], [2.0, 50.0, 3.0]])
    t = feature_translations(f, neutral, 0.001, ("opening", "width", "protrusion"))
    assert t.shape == (4, 4, 3)
    torch.testing.assert_close(t[0], torch.zeros(4, 3))
    # opening +10 mm: upper lip up 5 mm, lower lip down 5 mm (metres)
    torch.testing.assert_close(t[1], torch.tensor([[0, 0.005, 0], [0, -0.005, 0], [0, 0, 0], [0, 0, 0]]))
    # width -4 mm: corners move 2 mm each towards the midline (left corner is +X)
    torch.testing.assert_close(t[2], torch.tensor([[0, 0, 0], [0, 0, 0], [-0.002, 0, 0], [0.002, 0, 0]]))
    # protrusion +3 mm: both lips forward (+Z)
    torch.testing.assert_close(t[3], torch.tensor([[0, 0, 0.003], [0, 0, 0.003], [0, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="columns"):
        feature_translations(f, neutral, 1.0, ("opening", "width"))


def test_default_face_size_conventions_and_calibration(face):
    mesh, spec, rig = face
    assert 2000 <= len(mesh.vertices) <= 10000
    up, lo, left, right = spec.control_points
    assert up[1] > lo[1] and left[0] > 0 > right[0]  # +Y up, left corner at +X
    assert abs(up[0]) < 1e-9 and abs(lo[0]) < 1e-9
    np.testing.assert_allclose(mesh.vertices[spec.source_vertices], spec.control_points)
    neutral = spec.calibrated_neutral()
    assert neutral["opening"] == pytest.approx(2.0) and neutral["width"] == pytest.approx(50.0)
    torch.testing.assert_close(rig.neutral, torch.tensor([2.0, 50.0]))
    assert rig.weights.shape == (len(mesh.vertices), 5)
    assert ((rig.weights > 0).sum(1) <= 4).all()


def test_the_rendered_opening_equals_the_trajectory(face):
    mesh, spec, rig = face
    traj = torch.tensor([[0.0, 50.0], [2.0, 50.0], [9.5, 47.0], [20.0, 56.0]])
    v = rig(traj).double()
    up, lo, left, right = spec.source_vertices
    opening_mm = (v[:, up, 1] - v[:, lo, 1]) * 1000
    width_mm = (v[:, left, 0] - v[:, right, 0]) * 1000
    torch.testing.assert_close(opening_mm, traj[:, 0].double(), atol=1e-3, rtol=0)
    torch.testing.assert_close(width_mm, traj[:, 1].double(), atol=1e-3, rtol=0)
    torch.testing.assert_close(rig.control_point_tracks(traj)[:, :, :2].double(), v[:, spec.source_vertices, :2], atol=1e-6, rtol=0)


def test_far_vertices_stay_and_each_lip_follows_its_own_point(face):
    mesh, spec, rig = face
    head = rig.weights[:, 4] == 1
    assert head.float().mean() > 0.3  # the outer face is held by the head bone
    v = rig(torch.tensor([[25.0, 60.0]])).double()[0]
    rest = torch.as_tensor(mesh.vertices)
    assert torch.allclose(v[head], rest[head], atol=1e-7)
    # Lower-lip vertices near the midline have no weight on the upper-lip point (geodesic distance).
    V = torch.as_tensor(mesh.vertices)
    lower_mid = (V[:, 1] < 0) & (V[:, 1] > -0.012) & (V[:, 0].abs() < 0.01) & (V[:, 2] > -0.005)
    assert lower_mid.sum() > 10
    assert (rig.weights[lower_mid, 0] == 0).all()
    assert (v[lower_mid, 1] < rest[lower_mid, 1]).all()  # opening moves them down


def test_euclidean_rig_and_transform_shapes(face):
    mesh, spec, _ = face
    spec_e = RigSpec(**{**spec.__dict__, "distance": "euclidean", "falloff": "inverse"})
    rig = LipRig(mesh.vertices, mesh.faces, spec_e)
    f = torch.rand(3, 7, 2) * 10 + torch.tensor([0.0, 45.0])
    M = rig.transforms(f)
    assert M.shape == (3, 7, 5, 4, 4)
    torch.testing.assert_close(M[..., 4, :, :], torch.eye(4).expand(3, 7, 4, 4))
    assert rig(f).shape == (3, 7, len(mesh.vertices), 3)


def test_rig_json_round_trip_and_errors(tmp_path, face):
    _, spec, _ = face
    p = tmp_path / "rig.json"
    spec.save(p)
    back = load_rig(p)
    np.testing.assert_allclose(back.control_points, spec.control_points)
    np.testing.assert_allclose(back.radius, spec.radius)
    assert back.features == spec.features and back.source_vertices == spec.source_vertices
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        load_rig(bad)
    d = spec.to_json()
    del d["control_points"]["left_corner"]
    bad.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="bad.json.*control_points"):
        load_rig(bad)
    d = spec.to_json()
    d["features"] = ["opening", "smile"]
    bad.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="features"):
        load_rig(bad)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_rig(tmp_path / "missing.json")


def test_resample_linear_interpolation():
    x = torch.arange(11, dtype=torch.float64)[:, None] * torch.tensor([1.0, -2.0], dtype=torch.float64)  # 100 fps, 0.1 s
    y = resample(x, 100.0, 30.0)
    assert y.shape == (4, 2)  # frames at 0, 1/30, 2/30, 3/30 s
    torch.testing.assert_close(y[:, 0], torch.arange(4, dtype=torch.float64) * 100 / 30)
    torch.testing.assert_close(resample(x, 100.0, 100.0), x)


def test_protrusion_rig_moves_the_lips_forward(face):
    mesh, spec, _ = face
    spec_p = RigSpec(**{**spec.__dict__, "features": ("opening", "protrusion")})
    rig = LipRig(mesh.vertices, mesh.faces, spec_p)
    torch.testing.assert_close(rig.neutral, torch.tensor([2.0, 0.0]))
    v = rig(torch.tensor([[2.0, 0.0], [2.0, 4.0]])).double()
    up, lo, left, right = spec.source_vertices
    dz = (v[1] - v[0])[:, 2] * 1000
    torch.testing.assert_close(dz[[up, lo]], torch.tensor([4.0, 4.0], dtype=torch.float64), atol=1e-3, rtol=0)
    assert dz[[left, right]].abs().max() < 1e-6  # corners stay
    assert (v[1] - v[0])[:, :2].abs().max() < 1e-6  # nothing moves sideways or up
