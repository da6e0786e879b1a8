"""geometry: mesh measures, polygons from masks, quality triangulation (incl. property tests)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from neuralpuppet.errors import PuppetError
from neuralpuppet.geometry.mesh import (
    circumcircles,
    connected_components,
    mask_quality,
    midpoint_subdivide,
    min_angle_deg,
    orient_ccw,
    rasterize_count,
    signed_areas,
    triangle_angles,
)
from neuralpuppet.geometry.polygon import (
    bridge_diagonals,
    chop_sharp_corners,
    mask_pieces,
    mask_to_polygon,
    pixel_region,
    remove_specks,
)
from neuralpuppet.geometry.triangulate import triangle_available, triangulate_polygon

SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])


def check_part_mesh(vertices, faces, mask, min_angle=20.0):
    """The properties every part mesh must have."""
    q = mask_quality(vertices, faces, mask)
    assert q["min_angle_deg"] >= min_angle
    assert q["coverage"] >= 0.98
    assert q["outside_max_px"] <= 1.0
    assert q["overlap"] < 1e-9
    assert (signed_areas(vertices, faces) > 0).all()
    n, _ = connected_components(len(vertices), faces)
    assert n == 1
    return q


# ---- mesh -----------------------------------------------------------------------------------


def test_signed_area_and_orientation():
    a = signed_areas(SQUARE, SQUARE_F)
    assert np.allclose(a, [2.0, 2.0])  # (x right, y down): this winding is CCW on screen
    flipped = SQUARE_F[:, [0, 2, 1]]
    assert (signed_areas(SQUARE, flipped) < 0).all()
    assert np.array_equal(orient_ccw(SQUARE, flipped), np.array([[0, 1, 2], [0, 2, 3]]))


def test_angles_and_circumcircles():
    v = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, np.sqrt(3) / 2]])
    ang = triangle_angles(v, np.array([[0, 1, 2]]))
    assert np.allclose(ang, 60.0)
    assert np.allclose(triangle_angles(SQUARE, SQUARE_F).sum(1), 180.0)
    c, r = circumcircles(v[None])
    assert np.allclose(c, [[0.5, np.sqrt(3) / 6]]) and np.allclose(r, [1 / np.sqrt(3)])
    c, r = circumcircles(np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]]))
    assert np.isinf(r[0])


def test_midpoint_subdivision_preserves_angles_and_area():
    v2, f2, parents = midpoint_subdivide(SQUARE, SQUARE_F)
    assert len(f2) == 4 * len(SQUARE_F) and len(v2) == 4 + 5  # 5 unique edges
    assert np.isclose(signed_areas(v2, f2).sum(), 4.0) and (signed_areas(v2, f2) > 0).all()
    assert np.isclose(min_angle_deg(v2, f2), min_angle_deg(SQUARE, SQUARE_F))
    assert np.allclose(v2, 0.5 * (v2[parents[:, 0]] + v2[parents[:, 1]]))
    assert np.array_equal(v2[:4], SQUARE)


def test_connected_components():
    v = np.concatenate([SQUARE, SQUARE + 5])
    f = np.concatenate([SQUARE_F, SQUARE_F + 4])
    n, lab = connected_components(len(v), f)
    assert n == 2 and len(set(lab[:4])) == 1 and lab[0] != lab[4]


def test_rasterize_count_matches_naive_reference():
    rng = np.random.default_rng(1)
    v = rng.uniform(0, 12, size=(6, 2))
    f = orient_ccw(v, np.array([[0, 1, 2], [3, 4, 5]]))
    got = rasterize_count(v, f, (12, 12))
    ref = np.zeros((12, 12), np.int32)
    for r in range(12):
        for c in range(12):
            p = shapely.Point(c + 0.5, r + 0.5)
            ref[r, c] = sum(shapely.Polygon(v[t]).buffer(1e-7).contains(p) for t in f)
    assert np.array_equal(got, ref)


# ---- polygons -------------------------------------------------------------------------------


def test_bridge_diagonals_and_pieces():
    m = np.zeros((5, 5), bool)
    m[1, 1] = m[2, 2] = m[3, 1] = True
    assert len(mask_pieces(m)[1]) == 1  # 8-connected
    b = bridge_diagonals(m)
    assert b[m].all() and b.sum() > m.sum()
    region = pixel_region(b)
    assert region.geom_type == "Polygon" and np.isclose(region.area, b.sum())


def test_remove_specks_drops_pieces_and_fills_holes():
    m = np.zeros((20, 20), bool)
    m[2:12, 2:12] = True
    m[6, 6] = False  # a 1-pixel hole
    m[16, 16] = True  # a speck
    out, n_specks, n_holes = remove_specks(m, 4)
    assert (n_specks, n_holes) == (1, 1)
    assert not out[16, 16] and out[6, 6] and out.sum() == 100


def test_mask_to_polygon_keeps_holes_and_fits():
    m = np.zeros((40, 40), np.uint8)
    cv2.circle(m, (20, 20), 15, 1, -1)
    cv2.circle(m, (20, 20), 5, 0, -1)
    m = m.astype(bool)
    poly = mask_to_polygon(m)
    assert poly.is_valid and len(poly.interiors) == 1
    region = pixel_region(m)
    assert poly.difference(region.buffer(0.75)).area < 1e-9  # never far outside the pixels
    assert region.buffer(-1.0).difference(poly).area < 1e-9  # and never far inside
    assert abs(poly.area - m.sum()) / m.sum() < 0.03


def test_chop_sharp_corners():
    sliver = shapely.Polygon([(0, 0), (30, 0), (0, 5)])  # ~9.5 degree corner at (30, 0)
    cut = chop_sharp_corners(sliver, 60.0, 1.0)
    ext = np.asarray(cut.exterior.coords)[:-1]
    n = len(ext)
    for i in range(n):
        a, b, c = ext[i - 1], ext[i], ext[(i + 1) % n]
        u, w = a - b, c - b
        ang = np.degrees(np.arccos(u @ w / np.linalg.norm(u) / np.linalg.norm(w)))
        assert ang >= 60 - 1e-6
    assert sliver.area - cut.area < 2.0


# ---- triangulation --------------------------------------------------------------------------


def _ring_mask():
    m = np.zeros((64, 64), np.uint8)
    cv2.circle(m, (32, 32), 26, 1, -1)
    cv2.circle(m, (28, 36), 8, 0, -1)
    return m.astype(bool)


@pytest.mark.parametrize("backend", ["delaunay", pytest.param("triangle", marks=pytest.mark.skipif(not triangle_available(), reason="triangle not installed"))])
def test_triangulate_ring_with_joint(backend):
    m = _ring_mask()
    poly = mask_to_polygon(m)
    joint = np.array([[45.3, 20.7]])
    tm = triangulate_polygon(poly, 6.0, 25.0, steiner=joint, backend=backend)
    check_part_mesh(tm.vertices, tm.faces, m, min_angle=25.0 - 1e-6)
    assert np.allclose(tm.vertices[tm.steiner[0]], joint[0])
    assert tm.steiner[0] in tm.faces


def test_triangle_size_follows_target_edge():
    m = np.zeros((80, 80), bool)
    m[5:75, 5:75] = True
    poly = mask_to_polygon(m)
    coarse = triangulate_polygon(poly, 12.0)
    fine = triangulate_polygon(poly, 4.0)
    assert len(fine.vertices) > 5 * len(coarse.vertices)
    edges = fine.vertices[fine.faces[:, [1, 2, 0]]] - fine.vertices[fine.faces]
    assert np.hypot(edges[..., 0], edges[..., 1]).max() <= 4.0 * 1.2


def test_triangulate_bad_arguments():
    poly = shapely.box(0, 0, 10, 10)
    with pytest.raises(PuppetError, match="unknown triangulator"):
        triangulate_polygon(poly, 3.0, backend="gmsh")
    with pytest.raises(PuppetError, match="outside"):
        triangulate_polygon(poly, 3.0, steiner=np.array([[20.0, 5.0]]))
    with pytest.raises(PuppetError, match="edge length"):
        triangulate_polygon(poly, 0.0)


# ---- property-based: random simple polygons with holes -----------------------------------------


@st.composite
def polygon_masks(draw):
    """A star-shaped simple polygon with up to two star-shaped holes, rasterised."""
    size = 72
    n = draw(st.integers(5, 12))
    radii = draw(st.lists(st.floats(12, 32), min_size=n, max_size=n))
    jitter = draw(st.lists(st.floats(-0.4, 0.4), min_size=n, max_size=n))
    ang = (np.arange(n) + np.asarray(jitter)) * 2 * np.pi / n
    c = size / 2
    outer = np.stack([c + np.asarray(radii) * np.cos(ang), c + np.asarray(radii) * np.sin(ang)], 1)
    m = np.zeros((size, size), np.uint8)
    cv2.fillPoly(m, [np.round(outer).astype(np.int32)], 1)
    n_holes = draw(st.integers(0, 2))
    for h in range(n_holes):
        hr = draw(st.floats(2.5, 5.0))
        hx = draw(st.floats(-6, 6)) + (h * 2 - 1) * 5
        hy = draw(st.floats(-6, 6))
        k = draw(st.integers(3, 7))
        a = np.arange(k) * 2 * np.pi / k
        hole = np.stack([c + hx + hr * np.cos(a), c + hy + hr * np.sin(a)], 1)
        cv2.fillPoly(m, [np.round(hole).astype(np.int32)], 0)
    m = m.astype(bool)
    m, _, _ = remove_specks(m, 4)
    labels, sizes = mask_pieces(m)
    m = labels == (np.argmax(sizes) + 1)
    h = draw(st.floats(3.0, 10.0))
    return m, h


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(polygon_masks())
def test_property_random_polygons_with_holes(case):
    m, h = case
    poly = mask_to_polygon(m)
    tm = triangulate_polygon(poly, h, 25.0)
    assert tm.complete
    q = check_part_mesh(tm.vertices, tm.faces, m, min_angle=20.0)
    assert q["min_angle_deg"] >= 25.0 - 1e-6
    assert q["outside"] <= 0.1
