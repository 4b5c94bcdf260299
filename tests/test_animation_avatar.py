"""Reading a user's avatar: morph targets and their names (extras, VRM 1.0 and 0.x tables), world frames, sparse
targets, lip landmarks found from the geometry alone, and the errors for files torchlip cannot drive."""

import json

import numpy as np
import pytest

from torchlip.animation.avatar import AvatarError, decode_accessor, detect_landmarks, encode_glb, load_avatar, read_gltf_raw
from torchlip.animation.procedural_avatars import ARKIT_TARGETS, RPM_TARGETS, VRM_EXPRESSIONS, procedural_avatar, write_procedural_avatar


@pytest.fixture(scope="module")
def heads(tmp_path_factory):
    d = tmp_path_factory.mktemp("heads")
    return {k: write_procedural_avatar(d / f"{k}.glb", k) for k in ("arkit", "rpm", "vrm")}


def test_names_come_from_extras_or_the_vrm_table(heads):
    a = load_avatar(heads["arkit"])
    assert a.target_names == list(ARKIT_TARGETS) and a.mouth_mesh.name == "Head" and a.vrm is None
    r = load_avatar(heads["rpm"])
    assert r.target_names == list(RPM_TARGETS) and r.mouth_mesh.name == "Wolf3D_Head"  # the head, not the teeth
    assert [m.name for m in r.meshes] == ["Wolf3D_Head", "Wolf3D_Teeth"]  # the skull has no targets
    v = load_avatar(heads["vrm"])
    gltf, _, _ = read_gltf_raw(heads["vrm"])
    assert "extras" not in gltf["meshes"][0]  # no names in the mesh: the expression table names them
    assert v.vrm == "1.0" and v.target_names == list(VRM_EXPRESSIONS)
    assert v.expressions["aa"] == [(0, 0, 1.0)]


def test_world_frame_and_units(heads):
    """The RPM head is stored in centimetres under a node scaled 0.01, the others in metres: all read the same mm."""
    a, r = load_avatar(heads["arkit"]), load_avatar(heads["rpm"])
    np.testing.assert_allclose(r.mouth_mesh.positions, a.mouth_mesh.positions, atol=1e-3)
    assert a.mouth_mesh.positions[:, 1].mean() > 1500  # the Avatar node lifts the head to 1.6 m
    jaw = r.target_names.index("viseme_aa")
    assert r.mouth_mesh.deltas[jaw, :, 1].min() == pytest.approx(-16.0, abs=0.05)  # the jaw lowers by 16 mm


def test_a_skinned_head_is_read_at_its_skeletons_rest_pose(heads, tmp_path):
    """The ARKit head skinned to one joint under the Avatar node (the mesh node itself at the origin, as glTF
    ignores a skinned mesh node's transform): the same positions and displacements as the plain head."""
    gltf, blob = procedural_avatar("arkit")
    blob = bytearray(blob)
    from torchlip.animation.avatar import append_accessor

    prim = gltf["meshes"][0]["primitives"][0]
    V = gltf["accessors"][prim["attributes"]["POSITION"]]["count"]
    prim["attributes"]["JOINTS_0"] = append_accessor(gltf, blob, np.zeros((V, 4), np.uint8), 5121, "VEC4", target=34962)
    w = np.zeros((V, 4), np.float32)
    w[:, 0] = 1
    prim["attributes"]["WEIGHTS_0"] = append_accessor(gltf, blob, w, 5126, "VEC4", target=34962)
    # joint "jaw" at 0.1 m above the Avatar node; its inverse bind undoes that, so the bind pose is the plain head's
    ibm = np.eye(4)
    ibm[1, 3] = -0.1
    ibm_acc = append_accessor(gltf, blob, ibm.T.reshape(1, 16), 5126, "MAT4")
    gltf["buffers"][0]["byteLength"] = len(blob)
    gltf["nodes"].append({"name": "jaw", "translation": [0.0, 0.1, 0.0]})
    gltf["nodes"][0]["children"] = [2, 3]  # the skull and the joint; the skinned mesh node at the scene's root
    gltf["scenes"][0]["nodes"] = [0, 1]
    gltf["nodes"][1]["skin"] = 0
    gltf["nodes"][1]["translation"] = [5.0, 5.0, 5.0]  # ignored: a skinned mesh node's transform
    gltf["skins"] = [{"joints": [3], "inverseBindMatrices": ibm_acc, "skeleton": 3}]
    (tmp_path / "skinned.glb").write_bytes(encode_glb(gltf, bytes(blob)))
    s, a = load_avatar(tmp_path / "skinned.glb"), load_avatar(heads["arkit"])
    np.testing.assert_allclose(s.mouth_mesh.positions, a.mouth_mesh.positions, atol=1e-4)
    np.testing.assert_allclose(s.mouth_mesh.deltas, a.mouth_mesh.deltas, atol=1e-5)
    assert s.landmarks == a.landmarks


def test_primitives_are_counted_in_order(heads, tmp_path):
    """A mesh of two primitives (the face twice, the second 0.1 m behind): vertices and targets concatenate
    in primitive order, and the landmarks are ids into that concatenation."""
    gltf, blob = procedural_avatar("vrm")
    blob = bytearray(blob)
    from torchlip.animation.avatar import append_accessor

    prim = gltf["meshes"][0]["primitives"][0]
    pos = decode_accessor(gltf, [bytes(blob)], prim["attributes"]["POSITION"]) + [0.0, 0.0, -0.1]
    second = dict(prim, attributes=dict(prim["attributes"], POSITION=append_accessor(gltf, blob, pos, 5126, "VEC3",
                                                                                      target=34962, minmax=True)))
    gltf["meshes"][0]["primitives"].append(second)
    gltf["buffers"][0]["byteLength"] = len(blob)
    (tmp_path / "two.glb").write_bytes(encode_glb(gltf, bytes(blob)))
    two, one = load_avatar(tmp_path / "two.glb"), load_avatar(heads["vrm"])
    V = len(one.mouth_mesh.positions)
    np.testing.assert_allclose(two.mouth_mesh.positions[:V], one.mouth_mesh.positions)
    np.testing.assert_allclose(two.mouth_mesh.positions[V:], one.mouth_mesh.positions + [0.0, 0.0, -100.0], atol=1e-4)
    np.testing.assert_allclose(two.mouth_mesh.deltas, np.concatenate([one.mouth_mesh.deltas] * 2, axis=1))
    assert len(two.mouth_mesh.faces) == 2 * len(one.mouth_mesh.faces) and two.mouth_mesh.faces.max() == 2 * V - 1
    assert {i % V for i in two.landmarks[:2]} == set(one.landmarks[:2])  # the midpoints: one of the two mouths


def test_sparse_targets_decode_like_dense_ones(heads):
    """The ARKit head stores sparse targets: decoded, they equal the same fields written densely."""
    gltf, buffers, _ = read_gltf_raw(heads["arkit"])
    prim = gltf["meshes"][0]["primitives"][0]
    acc = gltf["accessors"][prim["targets"][0]["POSITION"]]
    assert "sparse" in acc and "bufferView" not in acc and acc["sparse"]["count"] < acc["count"]
    from torchlip.animation.procedural_avatars import _head

    _, _, _, fields = _head()
    for k, name in enumerate(ARKIT_TARGETS):
        dense = fields.field(**ARKIT_TARGETS[name]) * 0.001
        np.testing.assert_allclose(decode_accessor(gltf, buffers, prim["targets"][k]["POSITION"]), dense, atol=1e-7)


def test_landmarks_from_the_geometry(heads):
    for kind, path in heads.items():
        a = load_avatar(path)
        p = a.landmark_positions() - np.array([0.0, 1600.0, 0.0])  # mm, about the mouth centre
        up, low, left, right = p
        assert abs(up[0]) < 1.5 and abs(low[0]) < 1.5, kind  # midpoints on the midline
        assert 0 <= up[1] - low[1] < 1.0, kind  # lips together at rest, upper above lower
        assert 18 < left[0] < 26 and -26 < right[0] < -18, kind  # corners, +X the avatar's left
        assert abs(left[1]) < 2 and abs(right[1]) < 2, kind


def test_detection_does_not_depend_on_names_or_order():
    gltf, blob = procedural_avatar("arkit")
    a = load_avatar_from(gltf, blob)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(ARKIT_TARGETS))
    m = a.mouth_mesh
    assert detect_landmarks(m.positions, m.deltas[perm]) == a.landmarks


def load_avatar_from(gltf, blob, tmp=None):
    import tempfile
    from pathlib import Path

    d = Path(tempfile.mkdtemp(prefix="torchlip-avatar-"))
    (d / "a.glb").write_bytes(encode_glb(gltf, blob))
    return load_avatar(d / "a.glb")


def test_vrm_0x_faces_minus_z_and_names_from_its_groups(heads, tmp_path):
    """VRM 0.x avatars look along -Z and bind meshes (weights 0-100): turned round, they read like the 1.0 one."""
    gltf, blob = procedural_avatar("vrm")
    ext = gltf["extensions"].pop("VRMC_vrm")
    gltf["extensionsUsed"] = ["VRM"]
    gltf["extensions"]["VRM"] = {"blendShapeMaster": {"blendShapeGroups": [
        {"name": n.upper(), "presetName": {"aa": "a", "ih": "i", "ou": "u", "ee": "e", "oh": "o"}.get(n, n),
         "binds": [{"mesh": 0, "index": b["morphTargetBinds"][0]["index"], "weight": 100}]}
        for n, b in ext["expressions"]["preset"].items()]}}
    gltf["nodes"][0]["rotation"] = [0.0, 1.0, 0.0, 0.0]  # 180 degrees about +Y: the face looks along -Z
    (tmp_path / "v0.glb").write_bytes(encode_glb(gltf, blob))
    v0, v1 = load_avatar(tmp_path / "v0.glb"), load_avatar(heads["vrm"])
    assert v0.vrm == "0.x" and v0.target_names == ["a", "i", "u", "e", "o", "blink", "happy"]
    np.testing.assert_allclose(v0.mouth_mesh.positions, v1.mouth_mesh.positions, atol=1e-6)
    assert v0.landmarks == v1.landmarks


def test_landmarks_override_and_range(heads):
    a = load_avatar(heads["rpm"], landmarks=[10, 11, 12, 13])
    assert a.landmarks == (10, 11, 12, 13)
    V = len(a.mouth_mesh.positions)
    with pytest.raises(AvatarError, match=rf"rpm\.glb.*\[{V}\] out of range.*{V} vertices"):
        load_avatar(heads["rpm"], landmarks=[1, 2, 3, V])
    with pytest.raises(AvatarError, match="4 vertex ids"):
        load_avatar(heads["rpm"], landmarks=[1, 2, 3])


def test_files_that_cannot_be_driven(tmp_path):
    (tmp_path / "notes.glb").write_text("hello")
    with pytest.raises(AvatarError, match=r"notes\.glb: not a glTF file"):
        load_avatar(tmp_path / "notes.glb")
    (tmp_path / "other.gltf").write_text(json.dumps({"scenes": []}))
    with pytest.raises(AvatarError, match=r"other\.gltf: not a glTF 2\.0 file"):
        load_avatar(tmp_path / "other.gltf")
    with pytest.raises(FileNotFoundError, match="missing.glb"):
        load_avatar(tmp_path / "missing.glb")
    gltf, blob = procedural_avatar("arkit")
    empty = {"asset": gltf["asset"], "scenes": [{"nodes": []}], "scene": 0}
    (tmp_path / "empty.gltf").write_text(json.dumps(empty))
    with pytest.raises(AvatarError, match=r"empty\.gltf: the glTF has no meshes"):
        load_avatar(tmp_path / "empty.gltf")
    still = json.loads(json.dumps(gltf))
    for m in still["meshes"]:
        for p in m["primitives"]:
            p.pop("targets", None)
        m.pop("weights", None)
        m.pop("extras", None)
    (tmp_path / "still.glb").write_bytes(encode_glb(still, blob))
    with pytest.raises(AvatarError, match=r"still\.glb: the glTF has no morph targets"):
        load_avatar(tmp_path / "still.glb")
    # targets that move the face but never part the lips: the error lists what it found
    brows = json.loads(json.dumps(gltf))
    keep = [list(ARKIT_TARGETS).index(n) for n in ("browInnerUp", "cheekPuff", "mouthLeft")]
    brows["meshes"][0]["primitives"][0]["targets"] = [brows["meshes"][0]["primitives"][0]["targets"][k] for k in keep]
    brows["meshes"][0]["weights"] = [0.0] * 3
    brows["meshes"][0]["extras"] = {"targetNames": ["browInnerUp", "cheekPuff", "mouthLeft"]}
    (tmp_path / "brows.glb").write_bytes(encode_glb(brows, blob))
    with pytest.raises(AvatarError, match=r"brows\.glb: no morph target opens the lips.*browInnerUp, cheekPuff, mouthLeft"):
        load_avatar(tmp_path / "brows.glb")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["brows.glb", "empty.gltf", "notes.glb", "other.gltf", "still.glb"]


def test_malformed_files_name_themselves(tmp_path):
    gltf, blob = procedural_avatar("vrm")
    (tmp_path / "short.glb").write_bytes(encode_glb(gltf, blob[: len(blob) // 3]))  # the BIN chunk cut short
    with pytest.raises(AvatarError, match=r"short\.glb: malformed glTF"):
        load_avatar(tmp_path / "short.glb")
    loop = json.loads(json.dumps(gltf))
    loop["nodes"][1]["children"] = [0]  # Avatar -> Head -> Avatar
    (tmp_path / "loop.glb").write_bytes(encode_glb(loop, blob))
    with pytest.raises(AvatarError, match=r"loop\.glb: node hierarchy has a cycle"):
        load_avatar(tmp_path / "loop.glb")
    odd = json.loads(json.dumps(gltf))
    odd["meshes"][0]["primitives"][0]["targets"][0] = {"POSITION": 9999}
    (tmp_path / "odd.glb").write_bytes(encode_glb(odd, blob))
    with pytest.raises(AvatarError, match=r"odd\.glb: malformed glTF \(IndexError"):
        load_avatar(tmp_path / "odd.glb")
