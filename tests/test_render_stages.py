"""Interpolate, texture and antialias stages: references, gradchecks, edge-gradient size."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from neuralpuppet.errors import InputError
from neuralpuppet.render import antialias, interpolate, rasterize, texture
from neuralpuppet.data.cartoon import _single_thread, tiny_scene
from neuralpuppet.render.reference import _bilinear, antialias_reference

BACKENDS = ["numba", "torch"]

# one thread: the machine is shared, and a 2-thread region waits for a descheduled thread
single_thread = pytest.fixture(autouse=True, scope="module")(_single_thread)


def _frags(s, H=10, W=12, backend="auto"):
    return rasterize(s["vertices"], s["faces"], s["face_layer"], H, W, backend=backend)


# ---- interpolate --------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_interpolate_matches_loop(backend):
    s = tiny_scene()
    fr = _frags(s)
    out = interpolate(s["uvs"], fr, s["faces"], backend=backend)
    assert out.shape == (1, 10, 12, 2)
    f = fr.face_id[0] - 1
    for r in range(10):
        for c in range(12):
            want = fr.bary[0, r, c] @ s["uvs"][s["faces"][f[r, c]]] if f[r, c] >= 0 else torch.zeros(2, dtype=torch.float64)
            assert torch.allclose(out[0, r, c], want)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("batched_attr", [False, True])
def test_gradcheck_interpolate(backend, batched_attr):
    s = tiny_scene()
    fr = _frags(s)
    attr = torch.rand(2 if batched_attr else 1, 8, 3, dtype=torch.float64)
    if not batched_attr:
        attr = attr[0]
    bary = fr.bary.detach().repeat(2 if batched_attr else 1, 1, 1, 1).requires_grad_()
    fid = fr.face_id.repeat(bary.shape[0], 1, 1)
    attr.requires_grad_()

    def f(a, w):
        from neuralpuppet.render.rasterize import Fragments

        return interpolate(a, Fragments(face_id=fid, bary=w), s["faces"], backend=backend)

    assert torch.autograd.gradcheck(f, (attr, bary))


def test_interpolate_bad_input():
    s = tiny_scene()
    fr = _frags(s)
    with pytest.raises(InputError, match="attr must be a float tensor"):
        interpolate(torch.zeros(8, 2, dtype=torch.int64), fr, s["faces"])
    with pytest.raises(InputError, match="attr has batch 3"):
        interpolate(torch.zeros(3, 8, 2), fr, s["faces"])
    with pytest.raises(InputError, match="faces holds vertex indices"):
        interpolate(torch.zeros(5, 2), fr, s["faces"])


# ---- texture ------------------------------------------------------------------------------
def test_texture_matches_bilinear_reference():
    g = torch.Generator().manual_seed(1)
    atlas = torch.rand(4, 5, 7, generator=g, dtype=torch.float64)
    uv = torch.rand(2, 3, 4, 2, generator=g, dtype=torch.float64) * 1.2 - 0.1
    out = texture(atlas, uv)
    assert out.shape == (2, 4, 3, 4)
    for b in range(2):
        for r in range(3):
            for c in range(4):
                want = _bilinear(atlas.numpy(), float(uv[b, r, c, 0]), float(uv[b, r, c, 1]))
                np.testing.assert_allclose(out[b, :, r, c].numpy(), want, atol=1e-12)
    # texel centres come back exactly
    centre = torch.tensor([[[[(3 + 0.5) / 7, (2 + 0.5) / 5]]]], dtype=torch.float64)
    assert torch.allclose(texture(atlas, centre)[0, :, 0, 0], atlas[:, 2, 3])
    # batched atlas gives the same as a shared one
    assert torch.allclose(texture(atlas.expand(2, -1, -1, -1), uv), out)


def test_gradcheck_texture():
    g = torch.Generator().manual_seed(2)
    atlas = torch.rand(3, 5, 6, generator=g, dtype=torch.float64, requires_grad=True)
    uv = (torch.rand(1, 3, 3, 2, generator=g, dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(texture, (atlas, uv))


def test_texture_bad_input():
    with pytest.raises(InputError, match="atlas must be a float tensor"):
        texture(torch.zeros(5, 5), torch.zeros(1, 2, 2, 2))
    with pytest.raises(InputError, match="uv must be a float tensor"):
        texture(torch.zeros(3, 5, 5), torch.zeros(1, 2, 2, 3))
    with pytest.raises(InputError, match="atlas has batch 2"):
        texture(torch.zeros(2, 3, 5, 5), torch.zeros(3, 2, 2, 2))


# ---- antialias ----------------------------------------------------------------------------
def _square(x0, x1, y0, y1, dtype=torch.float64):
    v = torch.tensor([[[x0, y0], [x1, y0], [x1, y1], [x0, y1]]], dtype=dtype)
    return v, torch.tensor([[0, 1, 2], [0, 2, 3]]), torch.zeros(2, dtype=torch.int64)


@pytest.mark.parametrize("backend", BACKENDS)
def test_antialias_matches_loop_reference(backend):
    s = tiny_scene()
    fr = _frags(s)
    img = torch.rand(1, 3, 10, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    out = antialias(img, fr, s["vertices"], s["faces"], s["face_layer"], backend=backend)
    ref = antialias_reference(img.numpy(), fr.face_id.numpy(), s["vertices"].numpy(), s["faces"].numpy(),
                              s["face_layer"].numpy())
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-12)
    assert not np.allclose(ref, img.numpy())


def test_antialias_axis_aligned_edge_is_exact_coverage():
    # square [3.3, 9.6] x [2.2, 8.7] px in a 12 x 12 image, white on black
    S = 12
    v, f, layer = _square(3.3 / S, 9.6 / S, 2.2 / S, 8.7 / S)
    fr = rasterize(v, f, layer, S, S)
    img = fr.mask.unsqueeze(1).double()
    out = antialias(img, fr, v, f, layer)[0, 0]
    # interior rows: horizontal coverage 0.7 at column 3 (pixel [3, 4]), 0.6 at column 9
    assert out[5, 3].item() == pytest.approx(0.7)
    assert out[5, 9].item() == pytest.approx(0.6)
    assert out[2, 6].item() == pytest.approx(0.8)
    assert out[8, 6].item() == pytest.approx(0.7)


def test_antialias_gradient_sign_and_size():
    S = 12
    v, f, layer = _square(3.3 / S, 9.6 / S, 2.2 / S, 8.7 / S)
    v = v.requires_grad_()
    fr = rasterize(v, f, layer, S, S)
    out = antialias(fr.mask.unsqueeze(1).double(), fr, v, f, layer)
    out.sum().backward()
    g = v.grad[0] / S  # d(mask area in px^2) / d(vertex position in px)
    height, width = 8.7 - 2.2, 9.6 - 3.3
    # moving the right edge right grows the area by about its height, the left edge shrinks it
    assert (g[1, 0] + g[2, 0]).item() == pytest.approx(height, abs=1.0)
    assert (g[0, 0] + g[3, 0]).item() == pytest.approx(-height, abs=1.0)
    assert (g[2, 1] + g[3, 1]).item() == pytest.approx(width, abs=1.0)
    assert g[:, 0].sum().item() == pytest.approx(0.0, abs=1e-9)  # translation keeps the area


def test_antialias_gradient_pulls_toward_target():
    S = 16
    v, f, layer = _square(4.2 / S, 10.3 / S, 3.1 / S, 11.4 / S)
    target_v = v + torch.tensor([0.4 / S, -0.3 / S], dtype=torch.float64)
    tgt = rasterize(target_v, f, layer, S, S)
    target = antialias(tgt.mask.unsqueeze(1).double(), tgt, target_v, f, layer)
    shift = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    vv = v + shift
    fr = rasterize(vv, f, layer, S, S)
    out = antialias(fr.mask.unsqueeze(1).double(), fr, vv, f, layer)
    ((out - target) ** 2).sum().backward()
    assert shift.grad[0] < 0 and shift.grad[1] > 0  # descent moves right and up, as the target


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_antialias(backend):
    s = tiny_scene()
    fr = _frags(s)
    img = torch.rand(1, 2, 10, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(0)).requires_grad_()
    v = s["vertices"].clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda c, x: antialias(c, fr, x, s["faces"], s["face_layer"], backend=backend), (img, v))


def test_antialias_bad_input():
    s = tiny_scene()
    fr = _frags(s)
    with pytest.raises(InputError, match="color must be a float tensor"):
        antialias(torch.zeros(10, 12), fr, s["vertices"], s["faces"], s["face_layer"])
    with pytest.raises(InputError, match="fragments are"):
        antialias(torch.zeros(1, 3, 9, 12), fr, s["vertices"], s["faces"], s["face_layer"])
    with pytest.raises(InputError, match="NaN or inf"):
        antialias(torch.zeros(1, 3, 10, 12), fr, s["vertices"] * float("nan"), s["faces"], s["face_layer"])
    with pytest.raises(InputError, match="face_group must have shape"):
        antialias(torch.zeros(1, 3, 10, 12), fr, s["vertices"], s["faces"], s["face_layer"], torch.zeros(3))
