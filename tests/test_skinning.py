"""Linear blend skinning (eq. 12) and distance weights, against per-vertex loops and gradcheck."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchlip.animation import Skinning
from torchlip.functional import control_point_weights, falloff, skin, skin_loop, top_k_weights, translations_to_transforms


def per_vertex_oracle(vertices, weights, transforms):
    """v'_v = Σ_i w_vi M_i [v; 1], one vertex and one bone at a time (plain Python loops)."""
    lead = transforms.shape[:-3]
    M = transforms.reshape(-1, *transforms.shape[-3:])
    out = torch.zeros(M.shape[0], vertices.shape[0], 3, dtype=M.dtype)
    for f in range(M.shape[0]):
        for v in range(vertices.shape[0]):
            vh = torch.cat([vertices[v], torch.ones(1, dtype=vertices.dtype)]).to(M.dtype)
            acc = torch.zeros(3, dtype=M.dtype)
            for i in range(weights.shape[1]):
                acc += weights[v, i] * (M[f, i, :3, :] @ vh)
            out[f, v] = acc
    return out.reshape(*lead, vertices.shape[0], 3)


def random_rig(V=7, n=3, lead=(2, 5), rows=4, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    vertices = torch.randn(V, 3, generator=g, dtype=dtype)
    weights = torch.rand(V, n, generator=g, dtype=dtype)
    weights /= weights.sum(1, keepdim=True)
    transforms = torch.randn(*lead, n, rows, 4, generator=g, dtype=dtype)
    if rows == 4:
        transforms[..., 3, :] = torch.tensor([0, 0, 0, 1], dtype=dtype)
    return vertices, weights, transforms


@pytest.mark.parametrize("rows", [4, 3])
@pytest.mark.parametrize("lead", [(5,), (2, 5), ()])
def test_skin_matches_per_vertex_loop(rows, lead):
    v, w, M = random_rig(lead=lead, rows=rows)
    expected = per_vertex_oracle(v, w, M)
    torch.testing.assert_close(skin(v, w, M), expected)
    torch.testing.assert_close(skin_loop(v, w, M), expected)


@pytest.mark.parametrize("chunk", [1, 3, 4, 100, None])
def test_chunking_does_not_change_the_result(chunk):
    v, w, M = random_rig(V=11, n=4, lead=(9,))
    ref = per_vertex_oracle(v, w, M)
    torch.testing.assert_close(skin(v, w, M, chunk=chunk), ref)
    Mg = M.clone().requires_grad_()
    out = skin(v, w, Mg, chunk=chunk)
    torch.testing.assert_close(out, ref)
    out.square().sum().backward()
    Mg2 = M.clone().requires_grad_()
    skin(v, w, Mg2, chunk=None).square().sum().backward()
    torch.testing.assert_close(Mg.grad, Mg2.grad)


def test_float32_matches_float64():
    v, w, M = random_rig(V=50, n=5, lead=(20,))
    torch.testing.assert_close(skin(v.float(), w.float(), M.float()), skin(v, w, M).float(), atol=1e-4, rtol=1e-4)


def test_gradcheck_transforms_weights_vertices():
    v, w, M = random_rig(V=5, n=3, lead=(4,))
    for chunk in (None, 2):
        assert torch.autograd.gradcheck(
            lambda v_, w_, M_: skin(v_, w_, M_, chunk=chunk),
            (v.requires_grad_(), w.requires_grad_(), M.requires_grad_()),
        )


def test_identity_and_common_translation():
    v, w, _ = random_rig(V=9, n=4, lead=())
    eye = torch.eye(4, dtype=v.dtype).expand(3, 4, 4, 4)
    torch.testing.assert_close(skin(v, w, eye), v.expand(3, 9, 3))
    t = torch.tensor([0.5, -2.0, 3.0], dtype=v.dtype)
    M = translations_to_transforms(t.expand(4, 3))
    torch.testing.assert_close(skin(v, w, M), v + t)  # weights sum to 1: a shared translation moves all


def test_translations_to_transforms():
    t = torch.randn(2, 3, 3)
    M = translations_to_transforms(t)
    assert M.shape == (2, 3, 4, 4)
    torch.testing.assert_close(M[..., :3, :3], torch.eye(3).expand(2, 3, 3, 3))
    torch.testing.assert_close(M[..., :3, 3], t)
    torch.testing.assert_close(M[..., 3, :], torch.tensor([0.0, 0, 0, 1]).expand(2, 3, 4))


@pytest.mark.parametrize(
    "args, match",
    [
        ((torch.zeros(5, 2), torch.zeros(5, 3), torch.zeros(3, 4, 4)), "vertices"),
        ((torch.zeros(5, 3), torch.zeros(4, 3), torch.zeros(3, 4, 4)), "weights"),
        ((torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(2, 4, 4)), "transforms"),
        ((torch.zeros(5, 3), torch.zeros(5, 3), torch.zeros(3, 2, 4)), "transforms"),
    ],
)
def test_bad_shapes_raise(args, match):
    with pytest.raises(ValueError, match=match):
        skin(*args)


def test_skinning_module_matches_functional_and_moves_with_dtype():
    v, w, M = random_rig(V=6, n=3, lead=(4,), dtype=torch.float32)
    m = Skinning(v, w)
    torch.testing.assert_close(m(M), skin(v, w, M))
    m64 = m.to(torch.float64)
    assert m64.vertices.dtype == torch.float64 and m64.num_bones == 3
    assert {n for n, _ in m.named_buffers()} == {"vertices", "weights"}


# ---- weights ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["gaussian", "inverse"])
def test_falloff_endpoints_monotone_continuous(kind):
    r = 2.0
    d = torch.linspace(0, 3, 3001, dtype=torch.float64)
    s = falloff(d, r, kind)
    assert s[0] == pytest.approx(1.0)
    assert (s[d >= r] == 0).all()
    assert (s.diff() <= 1e-12).all()
    assert s.diff().abs().max() < 5e-3  # no jump anywhere, including at the radius
    if kind == "inverse":
        assert float(falloff(torch.tensor([1.0], dtype=torch.float64), r, kind)) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="kind"):
        falloff(d, r, "cubic")
    with pytest.raises(ValueError, match="radius"):
        falloff(d, 0.0, kind)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 30), st.sampled_from(["gaussian", "inverse"]), st.sampled_from([None, 1, 2, 4]))
def test_weights_are_a_partition_of_unity(n, V, kind, k):
    g = torch.Generator().manual_seed(n * 100 + V)
    d = torch.rand(V, n, generator=g, dtype=torch.float64) * 3
    w = control_point_weights(d, 1.5, kind, top_k=k)
    assert w.shape == (V, n + 1)
    assert (w >= 0).all()
    torch.testing.assert_close(w.sum(1), torch.ones(V, dtype=torch.float64))
    if k is not None:
        assert ((w > 0).sum(1) <= k).all()


def test_weights_head_and_control_point_rules():
    r = torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64)
    d = torch.tensor(
        [
            [5.0, 5.0, 5.0],  # outside every radius: all on the head
            [0.0, 3.0, 3.0],  # at point 0, out of reach of the others: all on point 0
            [0.5, 3.0, 3.0],  # inside point 0's radius only: shared with the head
        ],
        dtype=torch.float64,
    )
    w = control_point_weights(d, r, "gaussian", top_k=None)
    torch.testing.assert_close(w[0], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(w[1], torch.tensor([1.0, 0, 0, 0], dtype=torch.float64))
    s = float(falloff(torch.tensor(0.5, dtype=torch.float64), 1.0))
    torch.testing.assert_close(w[2], torch.tensor([s, 0, 0, 1 - s], dtype=torch.float64))


def test_top_k_keeps_largest_and_renormalises():
    w = torch.tensor([[0.1, 0.4, 0.2, 0.05, 0.25]], dtype=torch.float64)
    k2 = top_k_weights(w, 2)
    torch.testing.assert_close(k2, torch.tensor([[0, 0.4 / 0.65, 0, 0, 0.25 / 0.65]], dtype=torch.float64))
    assert top_k_weights(w, 5) is w
    with pytest.raises(ValueError):
        top_k_weights(w, 0)


def test_gradients_flow_through_weights_to_distances():
    d = (torch.rand(6, 3, dtype=torch.float64) * 1.2).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: control_point_weights(x, 1.5, "gaussian", top_k=None), (d,))


def test_out_buffer_is_filled_in_place():
    v, w, M = random_rig(V=8, n=3, lead=(2, 5))
    buf = torch.empty(2, 5, 8, 3, dtype=v.dtype)
    res = skin(v, w, M, chunk=3, out=buf)
    assert res is buf
    torch.testing.assert_close(buf, per_vertex_oracle(v, w, M))
    with pytest.raises(ValueError, match="out must be"):
        skin(v, w, M, out=torch.empty(2, 5, 8, 3, dtype=torch.float32))
    with pytest.raises(ValueError, match="gradients"):
        skin(v, w, M.clone().requires_grad_(), out=buf)
