"""ARAP (Eq. 2) and joints (Eq. 3): hand-computed weights, rigid invariance, gradcheck."""

import math

import numpy as np
import pytest
import torch

from neuralpuppet.deform.arap import ArapTerms, arap_energy, cotangent_weights, joints_energy, optimal_rotations
from neuralpuppet.errors import InputError


def two_part_mesh():
    """Two separate 2x2-quad grids (8 triangles each) side by side: parts 0 and 1."""
    verts, faces = [], []
    for part, x0 in enumerate((0.0, 3.0)):
        base = len(verts)
        for r in range(3):
            for c in range(3):
                verts.append((x0 + c, r + 0.3 * (c == 1 and r == 1)))
        for r in range(2):
            for c in range(2):
                a = base + r * 3 + c
                faces += [(a, a + 1, a + 4), (a, a + 4, a + 3)]
    return np.array(verts, float), np.array(faces, np.int64), np.repeat([0, 1], 9)


def rigid(v, theta, t, pivot):
    R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    return (v - pivot) @ R.T + pivot + t


def test_cotangent_weights_hand_computed_triangle():
    # right triangle (0,0), (2,0), (0,1): angles 90 deg at v0, atan(1/2) at v1, atan(2) at v2
    v = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    edges, w = cotangent_weights(v, np.array([[0, 1, 2]]), clamp_min=None)
    got = {tuple(e): x for e, x in zip(edges.tolist(), w)}
    # edge (1,2) is opposite v0 (90 deg): cot = 0; edge (0,2) opposite v1: cot(atan(1/2)) = 2;
    # edge (0,1) opposite v2: cot(atan 2) = 1/2. Boundary edges take half of one cotangent.
    assert got[(1, 2)] == pytest.approx(0.0, abs=1e-12)
    assert got[(0, 2)] == pytest.approx(1.0)
    assert got[(0, 1)] == pytest.approx(0.25)


def test_cotangent_weights_interior_edge_sums_both_triangles_and_clamps():
    # two triangles sharing edge (0, 1); the far vertex of the second makes an obtuse angle
    v = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 1.0], [0.5, -0.1]])
    f = np.array([[0, 1, 2], [1, 0, 3]])
    edges, raw = cotangent_weights(v, f, clamp_min=None)
    w01 = raw[[tuple(e) for e in edges.tolist()].index((0, 1))]
    # angle at (0.5, 1): e1 = (0.5, -1), e2 = (-0.5, -1); at (0.5, -0.1): e1 = (-0.5, 0.1), e2 = (0.5, 0.1)
    cot_a = ((0.5) * (-0.5) + (-1.0) * (-1.0)) / abs(0.5 * -1.0 - (-1.0) * (-0.5))
    cot_b = ((-0.5) * (0.5) + (0.1) * (0.1)) / abs(-0.5 * 0.1 - 0.1 * 0.5)
    assert w01 == pytest.approx(0.5 * (cot_a + cot_b))
    assert w01 < 0  # obtuse opposite angle
    _, clamped = cotangent_weights(v, f)
    assert clamped.min() >= 0


def test_arap_zero_for_rigid_motion_of_each_part():
    v, f, part = two_part_mesh()
    terms = ArapTerms.from_mesh(v, f, dtype=torch.float64)
    moved = v.copy()
    moved[part == 0] = rigid(v[part == 0], 0.7, np.array([1.0, -2.0]), v[part == 0].mean(0))
    moved[part == 1] = rigid(v[part == 1], -1.9, np.array([-0.5, 4.0]), np.array([3.0, 0.0]))
    e = arap_energy(terms, torch.as_tensor(moved[None]), reduction="sum")
    assert e.item() == pytest.approx(0.0, abs=1e-18)


def test_arap_positive_for_non_rigid_motion_and_rotations_recovered():
    v, f, part = two_part_mesh()
    terms = ArapTerms.from_mesh(v, f, dtype=torch.float64)
    stretched = v * np.array([1.3, 1.0])
    assert arap_energy(terms, torch.as_tensor(stretched[None])).item() > 1e-3
    theta = 0.4
    rot = optimal_rotations(terms, torch.as_tensor(rigid(v, theta, np.zeros(2), np.zeros(2))[None]))
    np.testing.assert_allclose(rot[0].numpy(), np.tile([math.cos(theta), math.sin(theta)], (len(v), 1)), atol=1e-12)


def test_arap_scale_and_reductions():
    v, f, _ = two_part_mesh()
    terms = ArapTerms.from_mesh(v, f, dtype=torch.float64)
    x = torch.as_tensor(v[None] * 1.1)
    s = arap_energy(terms, x, reduction="sum")
    assert arap_energy(terms, x).item() == pytest.approx(s.item() / len(v))
    assert arap_energy(terms, x, reduction="none").sum().item() == pytest.approx(s.item())
    with pytest.raises(InputError):
        arap_energy(terms, x[:, :5])


def test_arap_gradcheck_float64():
    v, f, _ = two_part_mesh()
    terms = ArapTerms.from_mesh(v, f, dtype=torch.float64)
    rng = np.random.default_rng(0)
    x = torch.tensor(v[None] + 0.2 * rng.standard_normal((2,) + v.shape), requires_grad=True)
    assert torch.autograd.gradcheck(lambda y: arap_energy(terms, y), (x,), eps=1e-6, atol=1e-6)


def test_joints_energy_and_gradcheck():
    x = torch.tensor([[[0.0, 0.0], [3.0, 4.0], [1.0, 1.0]]], dtype=torch.float64, requires_grad=True)
    j = torch.tensor([[0, 1], [2, 2]])
    assert joints_energy(x, j).item() == pytest.approx(25.0)
    assert torch.autograd.gradcheck(lambda y: joints_energy(y, j), (x,))
    assert joints_energy(x, torch.zeros(0, 2, dtype=torch.long)).item() == 0.0
