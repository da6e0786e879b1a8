"""Rasterisation stage: reference comparison, draw order, fold-overs, bad input, backends."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from neuralpuppet.errors import InputError
from neuralpuppet.render import rasterize
from neuralpuppet.data.cartoon import _single_thread, FRAMES, make_cartoon_puppet, pose_vertices, tiny_scene
from neuralpuppet.render.rasterize import barycentrics
from neuralpuppet.render.reference import rasterize_reference

BACKENDS = ["numba", "torch"]

# one thread: the machine is shared, and a 2-thread region waits for a descheduled thread
single_thread = pytest.fixture(autouse=True, scope="module")(_single_thread)


def _soup(seed=0, n=25):
    """Random triangles of both orientations in random layers, plus a grid whose vertices sit
    exactly on pixel centres (edge ties everywhere)."""
    g = np.random.default_rng(seed)
    v = g.uniform(-0.2, 1.2, size=(n * 3, 2))
    faces = np.arange(n * 3).reshape(n, 3)
    layer = g.integers(0, 3, size=n)
    # 4 x 4 grid on pixel centres of a 20 x 24 image (W = 24, H = 20)
    gx, gy = np.meshgrid((np.arange(4) * 5 + 2.5) / 24, (np.arange(4) * 4 + 1.5) / 20)
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    gf = []
    for i in range(3):
        for j in range(3):
            a = i * 4 + j
            gf += [(a, a + 1, a + 5), (a, a + 5, a + 4)]
    v = np.concatenate([v, grid])
    faces = np.concatenate([faces, np.asarray(gf) + n * 3])
    layer = np.concatenate([layer, np.full(len(gf), 1)])
    return torch.tensor(v[None]), torch.tensor(faces), torch.tensor(layer)


# ---- smoke -------------------------------------------------------------------------------
def test_smoke_shapes_and_dtypes():
    s = tiny_scene(torch.float32)
    fr = rasterize(s["vertices"], s["faces"], s["face_layer"], 10, 12)
    assert fr.face_id.shape == (1, 10, 12) and fr.face_id.dtype == torch.int64
    assert fr.bary.shape == (1, 10, 12, 3) and fr.bary.dtype == torch.float32
    assert fr.mask.any()


# ---- reference ----------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_reference_on_soup_with_ties(backend):
    v, f, layer = _soup()
    fr = rasterize(v, f, layer, 20, 24, backend=backend)
    fid, bary = rasterize_reference(v.numpy(), f.numpy(), layer.numpy(), 20, 24)
    np.testing.assert_array_equal(fr.face_id.numpy(), fid)
    np.testing.assert_allclose(fr.bary.numpy(), bary, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_reference_on_posed_puppet(backend):
    p = make_cartoon_puppet(cell=8.0)
    v = torch.tensor(pose_vertices(p, *FRAMES["wave_and_kick"])[None] / 128)
    faces, layer = torch.tensor(p.faces), torch.tensor(p.face_part)
    fr = rasterize(v, faces, layer, 30, 34, backend=backend)
    fid, bary = rasterize_reference(v.numpy(), faces.numpy(), layer.numpy(), 30, 34)
    np.testing.assert_array_equal(fr.face_id.numpy(), fid)
    np.testing.assert_allclose(fr.bary.numpy(), bary, atol=1e-12)


def test_float32_vertices_same_ids_as_float64():
    v, f, layer = _soup(seed=3)
    a = rasterize(v.float(), f, layer, 20, 24).face_id
    fid, _ = rasterize_reference(v.float().double().numpy(), f.numpy(), layer.numpy(), 20, 24)
    np.testing.assert_array_equal(a.numpy(), fid)


# ---- features -----------------------------------------------------------------------------
def test_layer_order_front_part_shows():
    s = tiny_scene()
    fr = rasterize(s["vertices"], s["faces"], s["face_layer"], 10, 12)
    assert fr.face_id[0, 5, 5] in (3, 4)  # overlap: quad B (layer 1) in front
    swapped = rasterize(s["vertices"], s["faces"], 1 - s["face_layer"], 10, 12)
    assert swapped.face_id[0, 5, 5] in (1, 2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_fold_over_is_deterministic(backend):
    # one part, two faces sharing an edge; the second is folded over the first (negative area)
    v = torch.tensor([[[0.1, 0.1], [0.9, 0.2], [0.2, 0.9], [0.7, 0.7]]], dtype=torch.float64)
    v[0, 3] = torch.tensor([0.05, 0.3])  # fold: vertex 3 crosses edge (1, 2)
    f = torch.tensor([[0, 1, 2], [1, 3, 2]])
    layer = torch.zeros(2, dtype=torch.int64)
    runs = [rasterize(v, f, layer, 16, 16, backend=backend).face_id for _ in range(3)]
    assert all(torch.equal(runs[0], r) for r in runs)
    fid, _ = rasterize_reference(v.numpy(), f.numpy(), layer.numpy(), 16, 16)
    np.testing.assert_array_equal(runs[0].numpy(), fid)
    both = rasterize(v[:, [0, 1, 2]], f[:1], layer[:1], 16, 16).mask & rasterize(v, f[1:], layer[1:], 16, 16).mask
    assert both.any() and (runs[0][both] == 2).all()  # higher face index wins inside a layer


def test_degenerate_and_offscreen_faces():
    v = torch.tensor([[[0.2, 0.2], [0.5, 0.5], [0.8, 0.8], [-5.0, -5.0], [-4.0, -5.0], [-5.0, -4.0]]])
    f = torch.tensor([[0, 1, 2], [3, 4, 5]])
    fr = rasterize(v, f, torch.zeros(2, dtype=torch.int64), 8, 8)
    assert not fr.mask.any()


@pytest.mark.parametrize("size", [(1, 1), (32, 32), (33, 70), (2048, 16)])
def test_sizes(size):
    s = tiny_scene(torch.float32)
    fr = rasterize(s["vertices"], s["faces"], s["face_layer"], *size)
    assert fr.face_id.shape == (1, *size)


# ---- batch sizes --------------------------------------------------------------------------
@pytest.mark.parametrize("B", [1, 2, 5])
def test_batch_matches_single(B):
    s = tiny_scene()
    v = s["vertices"] + 0.03 * torch.randn(B, 8, 2, generator=torch.Generator().manual_seed(B), dtype=torch.float64)
    batch = rasterize(v, s["faces"], s["face_layer"], 11, 13)
    for b in range(B):
        one = rasterize(v[b:b + 1], s["faces"], s["face_layer"], 11, 13)
        assert torch.equal(batch.face_id[b], one.face_id[0])
        assert torch.allclose(batch.bary[b], one.bary[0])


# ---- gradcheck ----------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck_barycentrics(backend):
    s = tiny_scene()
    fid = rasterize(s["vertices"], s["faces"], s["face_layer"], 10, 12).face_id
    vpx = (s["vertices"] * torch.tensor([12.0, 10.0], dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: barycentrics(x, s["faces"], fid, backend), (vpx,))


# ---- bad input ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"vertices": torch.tensor([[[float("nan"), 0.0]] * 3])}, "NaN or inf"),
        ({"vertices": torch.tensor([[[float("inf"), 0.0]] * 3])}, "NaN or inf"),
        ({"vertices": torch.zeros(1, 3, 3)}, r"vertices must have shape \(B, V, 2\)"),
        ({"vertices": torch.zeros(3, 2)}, r"vertices must have shape \(B, V, 2\)"),
        ({"vertices": torch.zeros(1, 3, 2, dtype=torch.int64)}, "vertices must be float32 or float64"),
        ({"vertices": np.zeros((1, 3, 2))}, "vertices must be a torch.Tensor"),
        ({"faces": torch.tensor([[0, 1, 3]])}, r"faces holds vertex indices in \[0, 3\], outside \[0, 3\)"),
        ({"faces": torch.tensor([[0, 1, -1]])}, "faces holds vertex indices"),
        ({"faces": torch.tensor([[0.0, 1.0, 2.0]])}, "faces must be int64"),
        ({"faces": torch.tensor([0, 1, 2])}, r"faces must have shape \(F, 3\)"),
        ({"face_layer": torch.tensor([0, 1])}, r"face_layer must have shape \(1,\)"),
        ({"face_layer": torch.tensor([0.5])}, "face_layer must be an integer tensor"),
        ({"height": 0}, "height must lie in"),
        ({"width": -3}, "width must lie in"),
        ({"width": 2.5}, "width must be an int"),
        ({"backend": "cuda"}, "backend must be"),
    ],
)
def test_bad_input(kwargs, match):
    args = {"vertices": torch.rand(1, 3, 2), "faces": torch.tensor([[0, 1, 2]]), "face_layer": torch.tensor([0]),
            "height": 8, "width": 8}
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        rasterize(**args)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    v, f, layer = _soup()
    cpu = rasterize(v, f, layer, 20, 24)
    gpu = rasterize(v.cuda(), f.cuda(), layer.cuda(), 20, 24)
    assert torch.equal(gpu.face_id.cpu(), cpu.face_id)
    assert torch.allclose(gpu.bary.cpu(), cpu.bary)
