"""utils/images: the one home of pixel conversions, checked against loops and known transforms."""

import cv2
import numpy as np
import torch

from neuralpuppet.data.canvas import CanvasTransform
from neuralpuppet.utils.images import cv2_affine, premultiply, to_uint8, unpremultiply


def test_premultiply_then_unpremultiply_round_trips_every_visible_pixel():
    rng = np.random.default_rng(0)
    rgba = rng.integers(0, 256, (40, 50, 4), dtype=np.uint8)
    rgba[..., 3] = np.maximum(rgba[..., 3], 40)  # enough alpha that 8 bits of colour survive
    back = unpremultiply(premultiply(rgba))
    assert back.dtype == np.uint8 and back.shape == rgba.shape
    assert np.array_equal(back[..., 3], rgba[..., 3])
    assert np.abs(back[..., :3].astype(int) - rgba[..., :3]).max() <= 1


def test_unpremultiply_matches_a_per_pixel_loop_and_clears_transparent_colour():
    rng = np.random.default_rng(1)
    premult = rng.random((9, 7, 4)).astype(np.float32)
    premult[..., :3] *= premult[..., 3:4]
    premult[0, 0] = (0.3, 0.2, 0.1, 0.0)  # stray colour under zero alpha
    out = unpremultiply(premult)
    for r in range(9):
        for c in range(7):
            a = float(premult[r, c, 3])
            rgb = [float(v) / a if a > 1e-6 else 0.0 for v in premult[r, c, :3]]
            want = [min(255, max(0, round(v * 255))) for v in rgb + [a]]
            assert np.abs(out[r, c].astype(int) - want).max() <= 1 and (out[r, c, 3] == want[3])
    assert out[0, 0].tolist() == [0, 0, 0, 0]


def test_cv2_affine_moves_a_pixel_centre_where_the_continuous_map_says():
    # one lit pixel at (col 5, row 3): its centre is (5.5, 3.5) in continuous coordinates
    img = np.zeros((20, 20), np.float32)
    img[3, 5] = 1.0
    A = np.array([[2.0, 0.0, 1.0], [0.0, 2.0, -2.0]])  # p' = 2 p + (1, -2)
    out = cv2.warpAffine(img, cv2_affine(A), (30, 30), flags=cv2.INTER_LINEAR)
    r, c = np.unravel_index(np.argmax(out), out.shape)
    cx, cy = 2 * 5.5 + 1.0, 2 * 3.5 - 2.0  # (12, 5): a pixel corner between columns 11, 12
    assert abs((c + 0.5) - cx) <= 0.5 and abs((r + 0.5) - cy) <= 0.5
    # the centre of mass of the warped spot is the mapped centre
    ys, xs = np.mgrid[0:30, 0:30]
    w = out / out.sum()
    assert abs(float((w * (xs + 0.5)).sum()) - cx) < 1e-6 and abs(float((w * (ys + 0.5)).sum()) - cy) < 1e-6


def test_canvas_transform_inverse_matrix_undoes_the_forward_one():
    t = CanvasTransform(scale=0.37, offset=(12.5, -3.25), canvas_size=64)
    p = np.array([[0.0, 0.0], [10.5, 33.0], [-4.0, 7.25]])
    A, B = t.matrix(), t.inverse_matrix()
    fwd = p @ A[:, :2].T + A[:, 2]
    assert np.allclose(fwd, t.to_canvas(p))
    assert np.allclose(fwd @ B[:, :2].T + B[:, 2], p)
    assert np.allclose(cv2_affine(B), cv2.invertAffineTransform(cv2_affine(A)))


def test_to_uint8_rounds_half_up_and_clamps():
    x = torch.tensor([[[[-0.1, 0.0, 0.5 / 255, 1.5 / 255, 1.0, 1.2]]]])
    assert to_uint8(x)[0, 0, :, 0].tolist() == [0, 0, 1, 2, 255, 255]
