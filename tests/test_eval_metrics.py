"""Metrics and template correspondences against hand-made cases and a slow loop."""

import numpy as np
import pytest

from neuralpuppet.eval.metrics import mask_iou, pck, vertex_errors
from neuralpuppet.geometry.locate import correspond, locate_points


def square_two_layers():
    # two unit squares (2 triangles each) overlapping on x in [0.5, 1]; the second is in front
    v = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0], [1.5, 0], [1.5, 1], [0.5, 1]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return v, f, np.array([0, 0, 1, 1])


def slow_locate(v, f, layer, p):
    best, bary = -1, None
    for k, tri in enumerate(f):
        a, b, c = v[tri]
        m = np.array([[b[0] - a[0], c[0] - a[0]], [b[1] - a[1], c[1] - a[1]]])
        l1, l2 = np.linalg.solve(m, p - a)
        if min(1 - l1 - l2, l1, l2) >= -1e-9 and (best < 0 or (layer[k], k) > (layer[best], best)):
            best, bary = k, np.array([1 - l1 - l2, l1, l2])
    return best, bary


def test_locate_points_matches_slow_loop_and_layer_rule():
    v, f, layer = square_two_layers()
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.2, 1.7, (200, 2))
    face, bary = locate_points(v, f, layer, pts)
    for p, k, b in zip(pts, face, bary):
        sk, sb = slow_locate(v, f, layer, p)
        assert k == sk
        if k >= 0:
            np.testing.assert_allclose(b, sb, atol=1e-9)
            np.testing.assert_allclose((b[:, None] * v[f[k]]).sum(0), p, atol=1e-9)
    # the overlap belongs to the front square
    assert locate_points(v, f, layer, np.array([[0.75, 0.5]]))[0][0] in (2, 3)


def test_correspond_known_transform():
    v, f, layer = square_two_layers()
    A = np.array([[0.8, -0.3], [0.4, 1.1]])
    vb = v @ A.T + [3, -2]
    pts = np.array([[0.2, 0.3], [1.2, 0.9], [5.0, 5.0]])
    out = correspond(v, vb, f, layer, pts)
    np.testing.assert_allclose(out[:2], pts[:2] @ A.T + [3, -2], atol=1e-9)
    assert np.isnan(out[2]).all()


def test_pck_iou_errors():
    e = vertex_errors(np.array([[0, 0], [3, 4]]), np.zeros((2, 2)))
    np.testing.assert_allclose(e, [0, 5])
    assert pck(e, 100, 0.05) == 1.0 and pck(e, 100, 0.04) == 0.5
    assert pck(np.array([np.nan, 0.0]), 10, 0.1) == 0.5
    a = np.zeros((4, 4)); a[:2] = 1
    b = np.zeros((4, 4)); b[1:3] = 1
    assert mask_iou(a, b) == pytest.approx(4 / 12)
