"""Flow and deforming-autoencoder baselines, and the Table 1/2 metrics."""

import cv2
import numpy as np
import pytest
import torch

from neuralpuppet.data.synth import SynthConfig, synthesize
from neuralpuppet.errors import InputError
from neuralpuppet.eval import tables as T
from neuralpuppet.eval.baselines import dae as D
from neuralpuppet.eval.baselines import flow as F


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def cartoon():
    return synthesize(SynthConfig(frames=2, size=64, seed=1, global_motion=False)).frames[0]


# ---- Table 1 metrics --------------------------------------------------------------------------
def test_l2_mse_psnr_by_hand():
    truth = np.zeros((2, 2, 2, 3), np.uint8)
    pred = truth.copy()
    pred[0, 0, 0, 0] = 3
    pred[0, 1, 1, 2] = 4  # image 0: sum of squares 25 over 12 values
    m = T.l2_metrics(pred, truth)
    np.testing.assert_allclose(m["l2"], [5.0, 0.0])
    np.testing.assert_allclose(m["mse"], [25 / 12, 0.0])
    assert m["psnr"][0] == pytest.approx(10 * np.log10(255 ** 2 / (25 / 12)))
    assert m["psnr"][1] == T.PSNR_CAP  # identical images
    np.testing.assert_allclose(m["sse"], [25 / 255 ** 2, 0.0])  # the same sum in 0..1 units
    s = T.summarize_l2(m, reference={"l2": 10.0, "sse": 1e-3})
    assert s["l2"] == pytest.approx(2.5) and s["l2_ratio"] == pytest.approx(0.25)
    # a ratio of mean squares is not a ratio of mean norms
    assert s["sse"] == pytest.approx(12.5 / 255 ** 2) and s["sse_ratio"] == pytest.approx(12.5 / 255 ** 2 / 1e-3)


def test_l2_metrics_bad_input():
    a = np.zeros((1, 4, 4, 3), np.uint8)
    with pytest.raises(InputError):
        T.l2_metrics(a, np.zeros((1, 4, 5, 3), np.uint8))
    with pytest.raises(InputError):
        T.l2_metrics(a.astype(np.float32), a)


# ---- flow ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["dis", "tvl1"])
def test_flow_recovers_translation(cartoon, method):
    dx, dy = 3.0, -2.0
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    moved = cv2.warpAffine(cartoon, M, (64, 64), borderMode=cv2.BORDER_CONSTANT, borderValue=(255, 255, 255))
    flow = F.dense_flow(cartoon, moved, method)  # cartoon[p] ~ moved[p + (dx, dy)]
    assert flow.shape == (64, 64, 2) and flow.dtype == np.float32
    # where there is texture (the character), away from the border
    grey = cv2.cvtColor(cartoon, cv2.COLOR_RGB2GRAY).astype(float)
    textured = (np.hypot(cv2.Sobel(grey, cv2.CV_64F, 1, 0), cv2.Sobel(grey, cv2.CV_64F, 0, 1)) > 40)
    textured[:8], textured[-8:], textured[:, :8], textured[:, -8:] = False, False, False, False
    med = np.median(flow[textured], axis=0)
    assert abs(med[0] - dx) < 0.5 and abs(med[1] - dy) < 0.5, med
    # backward warp with the flow of moved -> cartoon rebuilds the moved image
    back = F.warp_to(cartoon, F.dense_flow(moved, cartoon, method))
    err = np.abs(back.astype(float) - moved.astype(float))[8:-8, 8:-8].mean()
    assert err < 0.25 * np.abs(cartoon.astype(float) - moved.astype(float))[8:-8, 8:-8].mean()


def test_warp_and_correspond_with_a_known_flow():
    img = np.random.default_rng(0).integers(0, 255, (16, 16, 3), dtype=np.uint8)
    flow = np.zeros((16, 16, 2), np.float32)
    flow[..., 0] = 2.0  # sample two pixels to the right
    out = F.warp_to(img, flow)
    np.testing.assert_array_equal(out[:, :14], img[:, 2:])
    assert (out[:, 14:] == 255).all()  # outside: the background
    pts = np.array([[4.5, 4.5], [10.0, 3.25]])
    np.testing.assert_allclose(F.correspond_flow(None, None, pts, flow=flow), pts + [2.0, 0.0])


def test_flow_bad_input():
    a = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(InputError):
        F.dense_flow(a, np.zeros((8, 9, 3), np.uint8))
    with pytest.raises(InputError):
        F.dense_flow(a, a, "pwc")
    with pytest.raises(InputError):
        F.dense_flow(a[..., 0], a)


# ---- DAE ----------------------------------------------------------------------------------------
def test_dae_grid_is_monotonic_for_random_latents():
    torch.manual_seed(0)
    cfg = D.DAEConfig(size=16, app_dim=4, warp_dim=4, channels=4)
    model = D.DAE(cfg).eval()
    for p in model.warp_decoder.parameters():  # far from the identity initialisation
        torch.nn.init.normal_(p, std=2.0)
    with torch.no_grad():
        out = model.decode(torch.randn(5, 4), torch.randn(5, 4) * 5)
    assert out.image.shape == (5, 3, 16, 16) and out.texture.shape == (5, 3, 16, 16)
    assert out.grid.shape == (5, 16, 16, 2) and out.diff.shape == (5, 2, 16, 16)
    g = out.grid
    assert (g[..., 1:, 0] > g[..., :-1, 0]).all()  # x increases along each row
    assert (g[:, 1:, :, 1] > g[:, :-1, :, 1]).all()  # y increases down each column
    assert (out.diff > 0).all()


def test_dae_starts_as_identity_warp():
    model = D.DAE(D.DAEConfig(size=16, channels=4)).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 16, 16))
    torch.testing.assert_close(out.grid, D.identity_grid(16).expand(2, -1, -1, -1), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.image, out.texture, atol=1e-5, rtol=0)


def test_integrate_warp_gradcheck():
    raw = torch.randn(1, 2, 4, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda r: D.integrate_warp(r)[0], (raw,))


def test_tiny_dae_training_lowers_l1():
    frames = synthesize(SynthConfig(frames=6, size=16, seed=2)).frames
    model = D.train_dae(frames, steps=60, seed=0, config=D.DAEConfig(size=16, channels=8, batch_size=6, lr=3e-3))
    h = model.history
    assert len(h) == 60 and h[-1]["rec_l1"] < 0.6 * h[0]["rec_l1"], (h[0], h[-1])
    rec = D.reconstruct(model, frames)
    assert rec.shape == frames.shape and rec.dtype == np.uint8
    grids = D.warp_grids(model, frames)
    assert grids.shape == (6, 16, 16, 2)
    # a frame corresponds to itself through its own grid (to the pixel)
    pts = np.array([[4.5, 4.5], [8.5, 10.5]])
    np.testing.assert_allclose(D.correspond_dae(grids[0], grids[0], pts), pts, atol=1.0)


def test_dae_bad_input():
    with pytest.raises(InputError):
        D.DAEConfig(size=24)
    with pytest.raises(InputError):
        D.train_dae(np.zeros((2, 16, 16, 3), np.float32), steps=1)
    with pytest.raises(InputError):
        D.train_dae(np.zeros((2, 16, 16, 3), np.uint8), steps=0)
