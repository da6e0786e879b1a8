"""The chained renderer: reference colours, finite-difference gradients, layers, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from neuralpuppet.errors import InputError
from neuralpuppet.render import PuppetRenderer, composite, rasterize, render
from neuralpuppet.data.cartoon import _single_thread, FRAMES, make_cartoon_puppet, pose_vertices, tiny_scene
from neuralpuppet.render.reference import antialias_reference, shade_reference

# one thread: the machine is shared, and a 2-thread region waits for a descheduled thread
single_thread = pytest.fixture(autouse=True, scope="module")(_single_thread)


@pytest.fixture(scope="module")
def puppet():
    return make_cartoon_puppet(cell=8.0)


def _render_tiny(v, s, size=(10, 12), **kw):
    return render(v, s["faces"], s["uvs"], s["face_layer"], s["atlas"], size, **kw)


# ---- smoke --------------------------------------------------------------------------------
def test_smoke_puppet_renderer(puppet):
    r = PuppetRenderer(puppet)
    v = torch.tensor(puppet.normalized_vertices()[None], dtype=torch.float32)
    out = r(v, 64)
    assert out.rgba.shape == (1, 4, 64, 64) and out.mask.shape == (1, 1, 64, 64)
    assert out.rgba.dtype == torch.float32
    assert 0.0 <= float(out.rgba.min()) and float(out.rgba.max()) <= 1.0 + 1e-6
    assert 0.0 <= float(out.mask.min()) and float(out.mask.max()) <= 1.0 + 1e-6
    assert out.rgb.shape == (1, 3, 64, 64) and out.alpha.shape == (1, 1, 64, 64)
    # white background outside the character, full coverage in the middle of the body
    assert torch.allclose(out.rgb[0, :, 1, 1], torch.ones(3))
    assert out.mask[0, 0, 32, 32] == 1.0
    rect = r(v, (48, 80))
    assert rect.rgba.shape == (1, 4, 48, 80)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_crumpled_fit_renders_within_unit_range(backend):
    # A real poor fit (20 training steps of the deformation network on the procedural character
    # of seed 0 at 64 px; vertices saved exactly, rounding them to 0.01 px hides the case): a
    # sliver pixel beside several edges is blended once per edge pair, and unclamped those blends
    # reached 1.116 and -0.132. The image, alpha and coverage must stay in [0, 1].
    from pathlib import Path

    from neuralpuppet.data.synth import SynthConfig, parse_effects, synthesize
    from neuralpuppet.puppet.build import BuildSettings

    char = synthesize(SynthConfig(frames=2, size=64, seed=0, effects=parse_effects("all")))
    puppet = char.build_puppet(BuildSettings(target_edge_px=8.0))
    v = np.load(Path(__file__).parent / "fixtures" / "crumpled_fit_synth0_64.npy")
    assert v.shape == (puppet.num_vertices, 2)
    out = PuppetRenderer(puppet)(torch.from_numpy(v)[None], 64, backend=backend)
    assert float(out.rgba.min()) >= 0.0 and float(out.rgba.max()) <= 1.0
    assert float(out.mask.min()) >= 0.0 and float(out.mask.max()) <= 1.0
    assert float(out.alpha.max()) > 0.5  # the character was rendered


# ---- reference ----------------------------------------------------------------------------
@pytest.mark.parametrize("background", [(1.0, 1.0, 1.0), (0.2, 0.5, 0.9), None])
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_forward_matches_reference(puppet, background, backend):
    # float32 throughout on the numba path (its kernels compute in float64 internally); the
    # torch path's grid_sample computes texel coordinates in the input dtype, which on a
    # 250-texel-wide atlas costs ~2e-5 in float32, so it is held to 1e-5 in float64
    dt = torch.float32 if backend == "numba" else torch.float64
    r = PuppetRenderer(puppet, dtype=dt)
    v = torch.tensor(pose_vertices(puppet, *FRAMES["arm_l_up_100"])[None] / 128, dtype=dt)
    out = r(v, (30, 28), background=background, antialias=False, backend=backend)
    rgba, mask, fid = shade_reference(v.double().numpy(), puppet.faces, r.uvs.double().numpy(), puppet.face_part,
                                      r.atlas.double().numpy(), 30, 28, background)
    np.testing.assert_array_equal(out.fragments.face_id.numpy(), fid)
    np.testing.assert_allclose(out.rgba.numpy(), rgba, atol=1e-5)
    np.testing.assert_allclose(out.mask.numpy(), mask, atol=0)
    aa = r(v, (30, 28), background=background, backend=backend)
    want = antialias_reference(np.concatenate([rgba, mask], 1), fid, v.double().numpy(), puppet.faces,
                               puppet.face_part)
    np.testing.assert_allclose(torch.cat([aa.rgba, aa.mask], 1).numpy(), want, atol=1e-5)


def test_transparent_background_is_premultiplied(puppet):
    r = PuppetRenderer(puppet, dtype=torch.float64)
    v = torch.tensor(puppet.normalized_vertices()[None])
    clear = r(v, 40, background=None)
    white = r(v, 40, background=(1.0, 1.0, 1.0))
    # over white = premultiplied + (1 - a) * white, everywhere, antialiased edges included
    assert torch.allclose(white.rgb, clear.rgb + (1 - clear.alpha))
    assert (clear.rgb <= clear.alpha + 1e-12).all()


# ---- features -----------------------------------------------------------------------------
def test_layers_front_part_shows(puppet):
    r = PuppetRenderer(puppet)
    # swing the right arm across the body: the arm (in front of the body) shows over it
    v = torch.tensor(pose_vertices(puppet, {"arm_r": 60.0})[None] / 128, dtype=torch.float32)
    fr = r(v, 128).fragments
    part = torch.as_tensor(puppet.face_part)[(fr.face_id[0] - 1).clamp(min=0)]
    arm, body = puppet.part_names.index("arm_r"), puppet.part_names.index("body")
    body_alone = rasterize(v, r.faces[r.face_layer == body], r.face_layer[r.face_layer == body], 128, 128).mask[0]
    overlap = body_alone & (part == arm) & fr.mask[0]
    assert overlap.sum() > 20


@pytest.mark.parametrize("B", [1, 3])
def test_batch_matches_single(puppet, B):
    r = PuppetRenderer(puppet)
    names = list(FRAMES)[:B]
    v = torch.tensor(np.stack([pose_vertices(puppet, *FRAMES[n]) for n in names]) / 128, dtype=torch.float32)
    batch = r(v, 32)
    for b in range(B):
        one = r(v[b:b + 1], 32)
        assert torch.allclose(batch.rgba[b], one.rgba[0], atol=1e-6)
        assert torch.allclose(batch.mask[b], one.mask[0], atol=1e-6)


# ---- gradients ----------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_gradcheck_full_render(backend):
    """Every vertex of the tiny scene: interior ones through barycentrics and texture, and
    silhouette / layer-edge ones through antialiasing; central differences in float64."""
    s = tiny_scene()
    v = s["vertices"].clone().requires_grad_()

    def f(x):
        out = _render_tiny(x, s, background=(0.3, 0.6, 0.9), backend=backend)
        return out.rgba, out.mask

    assert torch.autograd.gradcheck(f, (v,), eps=1e-7, atol=1e-5)


def test_silhouette_gradient_exists_and_matches_finite_differences(puppet):
    r = PuppetRenderer(puppet, dtype=torch.float64)
    v0 = torch.tensor(pose_vertices(puppet, *FRAMES["wave_and_kick"])[None] / 128)
    # 47 px: no vertex lands exactly on a pixel boundary (there the derivative is one-sided)
    w = torch.rand(1, 4, 47, 47, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def loss(x):
        out = r(x, 47)
        return (out.rgba * w).sum() + 3.0 * out.mask.sum()

    v = v0.clone().requires_grad_()
    loss(v).backward()
    g = v.grad[0]
    # silhouette vertices: on the boundary of the arm; interior: well inside the body
    adj = r.face_adjacency
    boundary = torch.unique(torch.cat([r.faces[:, [0, 1]][adj[:, 0] < 0], r.faces[:, [1, 2]][adj[:, 1] < 0],
                                       r.faces[:, [2, 0]][adj[:, 2] < 0]]).reshape(-1))
    on_boundary = set(boundary.tolist())
    arm = np.flatnonzero(puppet.vertex_part == puppet.part_names.index("arm_r")).tolist()
    sil = [i for i in arm if i in on_boundary][:4]
    body = np.flatnonzero(puppet.vertex_part == puppet.part_names.index("body")).tolist()
    inner = [i for i in body if i not in on_boundary][:4]
    assert len(sil) == 4 and len(inner) == 4
    eps = 1e-7
    for i in sil + inner:
        for k in range(2):
            d = torch.zeros_like(v0)
            d[0, i, k] = eps
            fd = (loss(v0 + d) - loss(v0 - d)).item() / (2 * eps)
            assert g[i, k].item() == pytest.approx(fd, rel=1e-4, abs=1e-4), (i, k)
    assert any(abs(g[i, k].item()) > 1e-2 for i in sil for k in range(2))  # silhouettes do get gradients


def test_edge_on_pixel_midpoint_still_has_gradient():
    # a square whose left edge lies exactly halfway between two pixel centres (x = 3.0 px)
    S = 8
    v = torch.tensor([[[3.0, 2.3], [6.6, 2.3], [6.6, 6.4], [3.0, 6.4]]], dtype=torch.float64) / S
    v.requires_grad_()
    s = tiny_scene()
    out = render(v, torch.tensor([[0, 1, 2], [0, 2, 3]]), s["uvs"][:4], torch.zeros(2, dtype=torch.int64),
                 torch.ones(4, 2, 2, dtype=torch.float64), S, background=None)
    out.mask.sum().backward()
    assert (v.grad[0, 0, 0] + v.grad[0, 3, 0]).item() / S == pytest.approx(-4.0, abs=1e-9)  # 4 rows


def test_mask_gradient_pulls_limb_back(puppet):
    """A limb displaced by a pixel: descending the mask loss moves it back towards the target."""
    r = PuppetRenderer(puppet, dtype=torch.float64)
    target_v = torch.tensor(puppet.normalized_vertices()[None])
    target = r(target_v, 64).mask.detach()
    arm = torch.as_tensor(puppet.vertex_part) == puppet.part_names.index("arm_l")
    shift = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    v = target_v + arm.view(1, -1, 1) * (shift + torch.tensor([1.0 / 64, 0.0], dtype=torch.float64))
    ((r(v, 64).mask - target) ** 2).sum().backward()
    assert shift.grad[0] > 0  # moved right by a pixel: d loss / d x > 0, descent moves left


# ---- bad input ----------------------------------------------------------------------------
def test_bad_input(puppet):
    r = PuppetRenderer(puppet)
    V = puppet.num_vertices
    good = torch.rand(1, V, 2)
    with pytest.raises(InputError, match=f"vertices must have shape \\(B, {V}, 2\\)"):
        r(torch.rand(1, V - 1, 2), 32)
    bad = good.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(InputError, match="vertices holds NaN or inf"):
        r(bad, 32)
    with pytest.raises(InputError, match="vertices must be float32 or float64"):
        r(good.to(torch.int32), 32)
    with pytest.raises(InputError, match="height must lie in"):
        r(good, 0)
    with pytest.raises(InputError, match="size must be an int or"):
        r(good, (32, 32, 3))
    with pytest.raises(InputError, match="background must be"):
        r(good, 32, background=(1.0, 1.0))
    with pytest.raises(InputError, match="vertices has batch size 0"):
        r(torch.rand(0, V, 2), 32)
    s = tiny_scene()
    with pytest.raises(InputError, match="uvs must be a float tensor"):
        render(s["vertices"], s["faces"], s["uvs"][:5], s["face_layer"], s["atlas"], 8)
    with pytest.raises(InputError, match="faces holds vertex indices"):
        render(s["vertices"], s["faces"] + 5, s["uvs"], s["face_layer"], s["atlas"], 8)
    with pytest.raises(InputError, match="atlas must be a"):
        render(s["vertices"], s["faces"], s["uvs"], s["face_layer"], s["atlas"][:3], 8)
    with pytest.raises(InputError, match="tex must be a float tensor"):
        composite(torch.zeros(1, 3, 4, 4), rasterize(s["vertices"], s["faces"], s["face_layer"], 4, 4))


# ---- inverse rendering (small) ------------------------------------------------------------
def test_inverse_rendering_recovers_small_pose():
    from neuralpuppet.apps.inverse import fit_vertices

    p = make_cartoon_puppet(cell=8.0)
    gt = pose_vertices(p, {"arm_r": -25.0, "leg_l": 12.0}, (1.0, 0.0))
    res = fit_vertices(p, gt, size=64, steps=100)
    assert res.mean_error_px < 1.0, res


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(puppet):
    v = torch.tensor(pose_vertices(puppet, *FRAMES["wave_and_kick"])[None] / 128, dtype=torch.float32)
    cpu = PuppetRenderer(puppet)
    gpu = PuppetRenderer(puppet, device="cuda")
    vc = v.clone().requires_grad_()
    vg = v.cuda().requires_grad_()
    a, b = cpu(vc, 64), gpu(vg, 64)
    assert torch.allclose(a.rgba, b.rgba.cpu(), atol=1e-5)
    (a.rgba.sum() + a.mask.sum()).backward()
    (b.rgba.sum() + b.mask.sum()).backward()
    assert torch.allclose(vc.grad, vg.grad.cpu(), atol=1e-3)
