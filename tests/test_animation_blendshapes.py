"""ARKit blendshapes from a lip trajectory (torchlip.animation.blendshapes): the names against the documented
list, the mapping at closures, openings, rounding and spreading, the zero shapes, frame locality, gradients."""

import pytest
import torch

from torchlip.animation.blendshapes import ARKIT_NAMES, DEFAULT_CALIBRATION, arkit_weights, lip_fractions

# The documented order: Azure's "facial positions" table of its blend shapes (how-to-speech-synthesis-viseme,
# entries 1-52; 53-55 are headRoll, leftEyeRoll, rightEyeRoll), which lists Apple's ARFaceAnchor.BlendShapeLocation
# names in Apple's order (left eye, right eye, mouth and jaw, brows, cheeks, nose, tongue).
AZURE_TABLE = """
eyeBlinkLeft eyeLookDownLeft eyeLookInLeft eyeLookOutLeft eyeLookUpLeft eyeSquintLeft eyeWideLeft eyeBlinkRight
eyeLookDownRight eyeLookInRight eyeLookOutRight eyeLookUpRight eyeSquintRight eyeWideRight jawForward jawLeft
jawRight jawOpen mouthClose mouthFunnel mouthPucker mouthLeft mouthRight mouthSmileLeft mouthSmileRight
mouthFrownLeft mouthFrownRight mouthDimpleLeft mouthDimpleRight mouthStretchLeft mouthStretchRight mouthRollLower
mouthRollUpper mouthShrugLower mouthShrugUpper mouthPressLeft mouthPressRight mouthLowerDownLeft
mouthLowerDownRight mouthUpperUpLeft mouthUpperUpRight browDownLeft browDownRight browInnerUp browOuterUpLeft
browOuterUpRight cheekPuff cheekSquintLeft cheekSquintRight noseSneerLeft noseSneerRight tongueOut
""".split()

CAL = {"opening": {"closed": 0.4, "rest": 7.0, "open": 9.9}, "protrusion": {"closed": -0.8, "rest": 0.9, "open": 8.1}}
MAPPED = {"jawOpen", "mouthClose", "mouthPressLeft", "mouthPressRight", "mouthPucker", "mouthFunnel",
          "mouthStretchLeft", "mouthStretchRight"}


def col(w, name):
    return w[..., ARKIT_NAMES.index(name)]


def test_names_are_apples_52_in_the_documented_order():
    assert len(AZURE_TABLE) == 52 and ARKIT_NAMES == tuple(AZURE_TABLE)


def test_a_closure_seals_and_presses_the_lips():
    traj = torch.tensor([[0.4, 0.9], [1.2, 0.9], [2.0, 0.9], [9.9, 0.9]], dtype=torch.float64)
    w = arkit_weights(traj, ("opening", "protrusion"), CAL)
    # at the speaker's closed opening: mouthClose equals jawOpen (lips sealed over the jaw), the lips press
    assert col(w, "mouthClose")[0] > 0 and torch.isclose(col(w, "mouthClose")[0], col(w, "jawOpen")[0])
    assert col(w, "mouthPressLeft")[0] > 0.3 and torch.equal(col(w, "mouthPressLeft"), col(w, "mouthPressRight"))
    # o = (1.2 - 0.4) / 9.5 < 0.15: still half closed; o = 0.17 above the closing threshold: less than half
    c = lip_fractions(traj, ("opening", "protrusion"), CAL)["closure"]
    assert c[0] == 1 and c[1] > 0.5 > c[2] and c[3] == 0
    assert col(w, "mouthClose")[3] == 0 and col(w, "mouthPressLeft")[3] == 0


def test_jaw_opens_with_the_opening():
    op = torch.linspace(0.0, 15.0, 200, dtype=torch.float64)
    w = arkit_weights(torch.stack([op, torch.full_like(op, 50.0)], 1), ("opening", "width"))
    jaw = col(w, "jawOpen")
    assert bool((jaw.diff() >= 0).all()) and jaw[-1] == pytest.approx(0.6) and jaw[0] == pytest.approx(0.08)


def test_rounding_puckers_closed_lips_and_funnels_open_ones():
    names = ("opening", "protrusion")
    pr = torch.tensor([[1.0, 8.1], [9.9, 8.1], [9.9, 0.9]], dtype=torch.float64)
    w = arkit_weights(pr, names, CAL)
    assert col(w, "mouthPucker")[0] > 0.9 and col(w, "mouthFunnel")[0] < 0.1  # protruded, nearly closed
    assert col(w, "mouthFunnel")[1] == pytest.approx(1.0) and col(w, "mouthPucker")[1] == 0  # protruded, open
    assert col(w, "mouthPucker")[2] == 0 and col(w, "mouthFunnel")[2] == 0  # at rest
    # a narrowed width rounds the lips as protrusion does; a widened one stretches them
    wd = torch.tensor([[3.0, 44.0], [3.0, 50.0], [3.0, 56.0]], dtype=torch.float64)
    w = arkit_weights(wd, ("opening", "width"))
    assert col(w, "mouthPucker")[0] > 0.7 and col(w, "mouthStretchLeft")[0] == 0
    assert col(w, "mouthPucker")[1] == 0 and col(w, "mouthStretchLeft")[1] == 0
    assert col(w, "mouthStretchLeft")[2] == pytest.approx(0.5) and col(w, "mouthStretchRight")[2] == pytest.approx(0.5)
    assert col(w, "mouthPucker")[2] == 0


def test_weights_in_range_other_shapes_zero_batched():
    g = torch.Generator().manual_seed(0)
    traj = torch.stack([torch.rand(3, 50, generator=g) * 20 - 2, torch.rand(3, 50, generator=g) * 20 + 40,
                        torch.rand(3, 50, generator=g) * 10 - 3], -1)
    names = ("opening", "width", "protrusion")
    w = arkit_weights(traj, names)
    assert w.shape == (3, 50, 52) and w.dtype == traj.dtype
    assert bool(((w >= 0) & (w <= 1)).all())
    others = [i for i, n in enumerate(ARKIT_NAMES) if n not in MAPPED]
    assert len(others) == 44 and bool((w[..., others] == 0).all())
    assert torch.equal(w[1], arkit_weights(traj[1], names))  # batch rows are independent


def test_frame_local_and_differentiable():
    names = ("opening", "protrusion")
    traj = torch.tensor([[0.8, 1.0], [3.0, 4.0], [6.0, 6.5], [8.0, 2.0]], dtype=torch.float64)
    w = arkit_weights(traj, names, CAL)
    other = traj.clone()
    other[[0, 2, 3]] = torch.tensor([[9.0, 0.0], [0.5, 7.0], [2.0, 3.0]], dtype=torch.float64)
    assert torch.equal(arkit_weights(other, names, CAL)[1], w[1])  # frame 1 sees frame 1 only
    x = traj.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: arkit_weights(t, names, CAL), (x,))
    arkit_weights(x, names, CAL)[:, ARKIT_NAMES.index("jawOpen")].sum().backward()
    assert bool((x.grad[:, 0] > 0).all())


def test_defaults_and_bad_input():
    assert set(DEFAULT_CALIBRATION) == {"opening", "width", "protrusion"}
    with pytest.raises(ValueError, match="opening"):
        arkit_weights(torch.zeros(3, 1), ("width",))
    with pytest.raises(ValueError, match="NaN"):
        arkit_weights(torch.tensor([[float("nan"), 1.0]]), ("opening", "width"))
    with pytest.raises(ValueError, match="closed < open"):
        arkit_weights(torch.zeros(2, 1), ("opening",), {"opening": {"closed": 3.0, "rest": 3.0, "open": 3.0}})
    with pytest.raises(ValueError, match="shape"):
        arkit_weights(torch.zeros(4), ("opening",))
