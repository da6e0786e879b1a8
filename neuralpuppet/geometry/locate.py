"""Points on triangle meshes: which triangle holds a point, its barycentric coordinates, and
where it lands on another deformation of the same mesh.

Layouts as in :mod:`neuralpuppet.geometry.mesh`: ``vertices`` (V, 2), ``faces`` (F, 3) int,
``points`` (N, 2), all in the same units.
"""

from __future__ import annotations

import numpy as np


def barycentric(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of every point in every triangle.

    Returns:
        (N, F, 3) float64; NaN for degenerate (zero-area) triangles.
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    p = np.asarray(points, float).reshape(-1, 2)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]  # (F, 2)
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])  # (F,)
    det = np.where(np.abs(det) < 1e-15, np.nan, det)
    dx = p[:, None, 0] - a[None, :, 0]  # (N, F)
    dy = p[:, None, 1] - a[None, :, 1]
    l1 = (dx * (c[:, 1] - a[:, 1]) - dy * (c[:, 0] - a[:, 0])) / det
    l2 = ((b[:, 0] - a[:, 0]) * dy - (b[:, 1] - a[:, 1]) * dx) / det
    return np.stack([1 - l1 - l2, l1, l2], -1)


def locate_points(vertices: np.ndarray, faces: np.ndarray, face_layer: np.ndarray, points: np.ndarray,
                  eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Find, for each point, the top-most triangle of a layered mesh under it.

    The same rule as the renderer decides: highest layer first, then highest face index.

    Args:
        vertices: (V, 2) mesh vertices.
        faces: (F, 3) int.
        face_layer: (F,) int draw order (higher = in front).
        points: (N, 2) query points, same units as ``vertices``.

    Returns:
        face: (N,) int64 face index, -1 where no triangle covers the point.
        bary: (N, 3) barycentric coordinates in that face (zeros where face is -1).
    """
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    p = np.asarray(points, float).reshape(-1, 2)
    lam = barycentric(vertices, f, p)  # (N, F, 3)
    inside = (lam >= -eps).all(-1)  # NaN compares False
    key = np.asarray(face_layer, np.int64)[None, :] * (len(f) + 1) + np.arange(len(f))[None, :]
    key = np.where(inside, key, -1)
    best = key.argmax(1) if len(f) else np.zeros(len(p), np.int64)
    hit = key[np.arange(len(p)), best] >= 0 if len(f) else np.zeros(len(p), bool)
    face = np.where(hit, best, -1)
    bary = np.zeros((len(p), 3))
    rows = np.nonzero(hit)[0]
    bary[rows] = lam[rows, best[rows]]
    return face, bary


def locate_nearest(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                   eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point, a triangle that holds it, else the nearest triangle.

    Where several triangles hold a point (a mesh that overlaps itself) the highest face
    index wins. A point outside the mesh gets the triangle nearest to it and barycentric
    coordinates that extrapolate that triangle's affine map (some are negative).

    Returns:
        face: (N,) int64 (-1 only when there are no usable triangles).
        bary: (N, 3) float64, summing to 1.
        inside: (N,) bool, the point lies in ``face``.
    """
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    p = np.asarray(points, float).reshape(-1, 2)
    N = len(p)
    if len(f) == 0:
        return np.full(N, -1, np.int64), np.zeros((N, 3)), np.zeros(N, bool)
    lam = barycentric(vertices, f, p)  # (N, F, 3)
    ok = np.isfinite(lam).all(-1)  # (N, F): non-degenerate
    inside = ok & (lam >= -eps).all(-1)
    idx = np.arange(len(f))[None, :]
    best_in = np.where(inside, idx, -1).max(1)
    # distance to a triangle: 0 inside, else to its nearest edge
    v = np.asarray(vertices, float)
    tri = v[f]  # (F, 3, 2)
    d = np.full((N, len(f)), np.inf)
    for e in range(3):
        a, b = tri[:, e], tri[:, (e + 1) % 3]  # (F, 2)
        ab = b - a
        t = ((p[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300)[None]
        q = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
        d = np.minimum(d, np.linalg.norm(p[:, None] - q, axis=-1))
    d = np.where(ok, d, np.inf)
    nearest = d.argmin(1)
    hit = best_in >= 0
    face = np.where(hit, best_in, nearest)
    usable = ok[np.arange(N), face]
    face = np.where(usable, face, -1)
    bary = np.zeros((N, 3))
    rows = np.nonzero(face >= 0)[0]
    bary[rows] = lam[rows, face[rows]]
    return face, bary, hit & usable


def carry_points(face: np.ndarray, bary: np.ndarray, faces: np.ndarray, vertices_b: np.ndarray) -> np.ndarray:
    """Positions of located points on another deformation of the same mesh, (N, 2); NaN where face is -1."""
    out = np.full((len(face), 2), np.nan)
    ok = face >= 0
    tri = np.asarray(vertices_b, float)[np.asarray(faces)[face[ok]]]  # (n, 3, 2)
    out[ok] = (bary[ok, :, None] * tri).sum(1)
    return out


def correspond(vertices_a: np.ndarray, vertices_b: np.ndarray, faces: np.ndarray, face_layer: np.ndarray,
               points_a: np.ndarray, snap: float = 0.0) -> np.ndarray:
    """Carry points of frame A to frame B through the template (paper section 4.3).

    Each point is located on A's fitted mesh (top-most triangle, barycentric coordinates)
    and moved with the same coordinates on B's fitted mesh. A point outside A's mesh but
    within ``snap`` (the units of the vertices) of one of its triangles (a hand tip, an
    outline pixel just past the fitted mesh) is carried by the nearest triangle's affine map
    (:func:`locate_nearest`); one farther out is not carried. (N, 2); NaN for points not
    carried.
    """
    face, bary = locate_points(vertices_a, faces, face_layer, points_a)
    miss = np.nonzero(face < 0)[0]
    if snap > 0 and len(miss):
        near_face, near_bary, _ = locate_nearest(vertices_a, faces, np.asarray(points_a, float).reshape(-1, 2)[miss])
        ok = near_face >= 0
        if ok.any():
            tri = np.asarray(vertices_a, float)[np.asarray(faces, np.int64)[near_face[ok]]]  # (n, 3, 2)
            q = np.asarray(points_a, float).reshape(-1, 2)[miss[ok]]
            ok[ok] = _distance_to_triangles(q, tri) <= snap
        face[miss[ok]], bary[miss[ok]] = near_face[ok], near_bary[ok]
    return carry_points(face, bary, faces, vertices_b)


def _distance_to_triangles(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(n,) distance of each point (n, 2) to its triangle (n, 3, 2), from outside (to the
    nearest edge)."""
    d = np.full(len(points), np.inf)
    for e in range(3):
        a, b = tri[:, e], tri[:, (e + 1) % 3]
        ab = b - a
        t = np.clip(((points - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0, 1)
        d = np.minimum(d, np.linalg.norm(points - (a + t[:, None] * ab), axis=-1))
    return d
