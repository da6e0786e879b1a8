"""Triangle-mesh measures and operations.

Layouts: ``vertices`` (V, 2) float64 positions ``(x, y)`` in pixels, y down; ``faces``
(F, 3) int64 vertex indices, counter-clockwise in image coordinates, i.e. a positive
:func:`signed_areas` (see docs/CONVENTIONS.md).

The pixel measures sample pixel centres: pixel (row r, col c) has its centre at
``(c + 0.5, r + 0.5)``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import shapely
from scipy.sparse.csgraph import connected_components as _cc


def signed_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) signed area ``0.5 * ((x1-x0)*(y2-y0) - (x2-x0)*(y1-y0))``; positive = CCW (y down)."""
    p = vertices[faces]  # (F, 3, 2)
    d1 = p[:, 1] - p[:, 0]
    d2 = p[:, 2] - p[:, 0]
    return 0.5 * (d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1])


def orient_ccw(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces with the last two indices swapped wherever the signed area is negative."""
    faces = np.array(faces, dtype=np.int64, copy=True).reshape(-1, 3)
    neg = signed_areas(vertices, faces) < 0
    faces[neg] = faces[neg][:, [0, 2, 1]]
    return faces


def triangle_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) interior angles in degrees; column k is the angle at corner ``faces[:, k]``."""
    p = vertices[faces]  # (F, 3, 2)
    out = np.empty(faces.shape, dtype=np.float64)
    for k in range(3):
        a = p[:, (k + 1) % 3] - p[:, k]
        b = p[:, (k + 2) % 3] - p[:, k]
        cross = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
        dot = (a * b).sum(1)
        out[:, k] = np.degrees(np.arctan2(cross, dot))
    return out


def min_angle_deg(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Smallest interior angle of the mesh in degrees (180 for an empty mesh)."""
    if len(faces) == 0:
        return 180.0
    return float(triangle_angles(vertices, faces).min())


def circumcircles(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circumcentres (F, 2) and radii (F,) of triangles ``tri`` (F, 3, 2).

    Degenerate (collinear) triangles get an infinite radius and a centre at their centroid.
    """
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    bx, by = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    cx, cy = c[:, 0] - a[:, 0], c[:, 1] - a[:, 1]
    d = 2.0 * (bx * cy - by * cx)
    b2, c2 = bx * bx + by * by, cx * cx + cy * cy
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (cy * b2 - by * c2) / d
        uy = (bx * c2 - cx * b2) / d
    bad = ~np.isfinite(ux) | ~np.isfinite(uy) | (np.abs(d) < 1e-14 * np.maximum(b2 + c2, 1e-300))
    centre = np.stack([a[:, 0] + ux, a[:, 1] + uy], axis=1)
    radius = np.hypot(ux, uy)
    centre[bad] = tri[bad].mean(1)
    radius[bad] = np.inf
    return centre, radius


def connected_components(num_vertices: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Number of connected components and (V,) int64 label of each vertex (via shared edges).

    A vertex used by no face is a component of its own.
    """
    if len(faces) == 0:
        return num_vertices, np.arange(num_vertices, dtype=np.int64)
    i = faces[:, [0, 1, 2]].ravel()
    j = faces[:, [1, 2, 0]].ravel()
    g = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(num_vertices, num_vertices))
    n, labels = _cc(g, directed=False)
    return int(n), labels.astype(np.int64)


def edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) unique undirected edges, each sorted (low, high)."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0)


def midpoint_subdivide(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of midpoint subdivision: every triangle becomes four similar ones.

    Angles are preserved exactly and boundary midpoints stay on the boundary segments.

    Returns:
        vertices (V + E, 2): the old vertices first, then one midpoint per edge;
        faces (4F, 3), counter-clockwise if the input was;
        parents (V + E, 2) int64: the two vertices each new vertex is the midpoint of
        (``(i, i)`` for an old vertex), to carry per-vertex attributes along.
    """
    V = len(vertices)
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # (3F, 2)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.reshape(-1, 3) + V  # midpoint index of edges (01, 12, 20) of each face
    mids = 0.5 * (vertices[uniq[:, 0]] + vertices[uniq[:, 1]])
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    ab, bc, ca = inv[:, 0], inv[:, 1], inv[:, 2]
    new_faces = np.concatenate(
        [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
    )
    parents = np.concatenate([np.repeat(np.arange(V)[:, None], 2, axis=1), uniq]).astype(np.int64)
    return np.concatenate([vertices, mids]), new_faces.astype(np.int64), parents


def rasterize_count(vertices: np.ndarray, faces: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(H, W) int32: how many faces cover each pixel centre (edges count as inside).

    A plain per-triangle bounding-box loop with barycentric tests: slow but obviously
    correct, meant for measures and tests, not rendering.
    """
    W, H = image_size
    count = np.zeros((H, W), dtype=np.int32)
    p = vertices[faces]  # (F, 3, 2)
    lo = np.floor(p.min(1) - 0.5).astype(np.int64)
    hi = np.ceil(p.max(1) - 0.5).astype(np.int64)
    for f in range(len(faces)):
        x0, y0 = max(lo[f, 0], 0), max(lo[f, 1], 0)
        x1, y1 = min(hi[f, 0], W - 1), min(hi[f, 1], H - 1)
        if x1 < x0 or y1 < y0:
            continue
        xs = np.arange(x0, x1 + 1) + 0.5
        ys = np.arange(y0, y1 + 1) + 0.5
        X, Y = np.meshgrid(xs, ys)
        (ax, ay), (bx, by), (cx, cy) = p[f]
        d = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        if d == 0:
            continue
        w1 = ((X - ax) * (cy - ay) - (cx - ax) * (Y - ay)) / d
        w2 = ((bx - ax) * (Y - ay) - (X - ax) * (by - ay)) / d
        eps = 1e-9
        inside = (w1 >= -eps) & (w2 >= -eps) & (w1 + w2 <= 1 + eps)
        count[y0 : y1 + 1, x0 : x1 + 1] += inside
    return count


def faces_union(vertices: np.ndarray, faces: np.ndarray):
    """The area covered by the faces as one shapely geometry."""
    if len(faces) == 0:
        return shapely.Polygon()
    polys = shapely.polygons(vertices[faces])
    return shapely.union_all(polys, grid_size=None)


def mask_quality(vertices: np.ndarray, faces: np.ndarray, mask: np.ndarray, region=None) -> dict:
    """How well a part mesh fits its mask.

    Args:
        vertices: (V, 2) float64 in pixels. faces: (F, 3) int64 (one part only).
        mask: (H, W) bool part mask.
        region: the mask as a shapely polygon (union of its pixel squares); computed if None.

    Returns:
        dict with ``coverage`` (fraction of mask pixel centres covered by the mesh),
        ``outside`` (fraction of mesh area outside the mask's pixel squares),
        ``outside_max_px`` (how far the mesh reaches outside the mask, in pixels),
        ``overlap`` (fraction of mesh area covered twice: folds) and ``min_angle_deg``.
    """
    from neuralpuppet.geometry.polygon import pixel_region

    H, W = mask.shape
    count = rasterize_count(vertices, faces, (W, H))
    n_mask = int(mask.sum())
    coverage = float(((count > 0) & mask).sum() / n_mask) if n_mask else 0.0
    if region is None:
        region = pixel_region(mask)
    area = np.abs(signed_areas(vertices, faces)).sum() if len(faces) else 0.0
    union = faces_union(vertices, faces)
    outside_geom = shapely.difference(union, region)
    outside = float(outside_geom.area / union.area) if union.area > 0 else 0.0
    if outside_geom.is_empty or outside_geom.area < 1e-9:
        outside_max = 0.0
    else:
        pts = shapely.points(shapely.get_coordinates(shapely.segmentize(outside_geom, 0.25)))
        outside_max = float(shapely.distance(region, pts).max())
    overlap = float(max(area - union.area, 0.0) / area) if area > 0 else 0.0
    return {
        "coverage": coverage,
        "outside": outside,
        "outside_max_px": outside_max,
        "overlap": overlap,
        "min_angle_deg": min_angle_deg(vertices, faces),
    }
