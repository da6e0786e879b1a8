"""Quality triangulation of polygons with holes.

Two backends, one interface (:func:`triangulate_polygon`):

- ``"delaunay"`` (default, built in, BSD-licensed dependencies only): Ruppert's Delaunay
  refinement in its *conforming* form, over ``scipy.spatial.Delaunay`` (Qhull). Boundary
  segments are split at their midpoint (or at a power-of-two distance from an input corner:
  Shewchuk's concentric shells) while any vertex lies in their diametral circle; such
  segments are then edges of the Delaunay triangulation, so the triangles whose centroid is
  inside the polygon tile it exactly. Triangles with an angle below the bound or a
  circumradius above the size bound get their circumcentre inserted, unless that point would
  encroach a segment, in which case the segment is split instead. With every input corner at
  least 60 degrees (:func:`neuralpuppet.geometry.polygon.chop_sharp_corners`) this
  terminates for bounds up to about 20.7 degrees in theory and ~30 in practice.
- ``"triangle"``: Shewchuk's Triangle through the ``triangle`` package (optional extra
  ``neuralpuppet[triangle]``). Triangle's licence forbids commercial use without
  permission, so it is never the default.

Both keep the given Steiner points (joints) as vertices and return CCW faces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial import Delaunay

from neuralpuppet.errors import PuppetError
from neuralpuppet.geometry.mesh import circumcircles, orient_ccw, triangle_angles
from neuralpuppet.geometry.polygon import polygon_rings

BACKENDS = ("delaunay", "triangle")


@dataclass(frozen=True)
class TriMesh:
    """A triangulated part.

    Attributes:
        vertices: (V, 2) float64 positions in pixels.
        faces: (F, 3) int64, counter-clockwise (positive signed area, y down).
        steiner: (K,) int64 vertex index of each requested Steiner point, in input order.
        complete: False when the refinement stopped at its iteration limit.
    """

    vertices: np.ndarray
    faces: np.ndarray
    steiner: np.ndarray
    complete: bool = True


def triangulate_polygon(
    polygon: shapely.Polygon,
    target_edge_px: float,
    min_angle_deg: float = 25.0,
    steiner: np.ndarray | None = None,
    backend: str = "delaunay",
) -> TriMesh:
    """Quality-triangulate one polygon with holes.

    Args:
        polygon: a valid shapely Polygon (holes allowed), in pixels.
        target_edge_px: target edge length; boundary segments are split to at most this,
            and triangles whose circumradius exceeds ``target_edge_px / sqrt(3)`` (that of
            the equilateral triangle with this edge) are refined.
        min_angle_deg: every angle of the result is at least this (at most 30).
        steiner: (K, 2) points strictly inside the polygon that must be vertices (joints).
        backend: "delaunay" (built in) or "triangle" (needs the ``triangle`` package).

    Raises:
        PuppetError: unknown backend, missing package, bad arguments, Steiner point outside.
    """
    if backend not in BACKENDS:
        raise PuppetError(f"unknown triangulator {backend!r} (choose one of {', '.join(BACKENDS)})")
    if not (target_edge_px > 0 and math.isfinite(target_edge_px)):
        raise PuppetError(f"target edge length must be a positive number of pixels, got {target_edge_px}")
    if not 0 < min_angle_deg <= 30:
        raise PuppetError(f"minimum angle must lie in (0, 30] degrees, got {min_angle_deg}")
    if polygon.is_empty or polygon.geom_type != "Polygon" or not polygon.is_valid:
        raise PuppetError("cannot triangulate an empty, multi-part or invalid polygon")
    st = np.zeros((0, 2)) if steiner is None else np.asarray(steiner, dtype=np.float64).reshape(-1, 2)
    if len(st):
        inside = shapely.contains_xy(polygon, st[:, 0], st[:, 1])
        if not inside.all():
            bad = st[~inside][0]
            raise PuppetError(f"joint point ({bad[0]:.2f}, {bad[1]:.2f}) lies outside its part's polygon")
    if backend == "triangle":
        return _triangulate_shewchuk(polygon, target_edge_px, min_angle_deg, st)
    return _refine_conforming(polygon, target_edge_px, min_angle_deg, st)


# ---- built-in conforming Delaunay refinement -------------------------------------------------


def _initial_pslg(polygon: shapely.Polygon, h: float):
    """Points, input-corner flags and segments of the rings, long segments pre-split to <= h."""
    pts, corner, segs = [], [], []
    n = 0
    for ring in polygon_rings(polygon):
        ring_pts, ring_corner = [], []
        m = len(ring)
        for i in range(m):
            a, b = ring[i], ring[(i + 1) % m]
            k = max(1, int(math.ceil(np.hypot(*(b - a)) / h - 1e-9)))
            t = np.arange(k)[:, None] / k
            ring_pts.append(a + t * (b - a))
            ring_corner.append(np.r_[True, np.zeros(k - 1, dtype=bool)])
        rp = np.concatenate(ring_pts)
        idx = n + np.arange(len(rp))
        segs.append(np.stack([idx, np.roll(idx, -1)], axis=1))
        pts.append(rp)
        corner.append(np.concatenate(ring_corner))
        n += len(rp)
    return np.concatenate(pts), np.concatenate(corner), np.concatenate(segs).astype(np.int64)


def _encroached(points: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(S,) bool: some vertex other than the endpoints lies in the closed diametral disk."""
    from scipy.spatial import cKDTree

    a, b = points[segs[:, 0]], points[segs[:, 1]]
    mid = 0.5 * (a + b)
    r = 0.5 * np.hypot(*(b - a).T)
    tree = cKDTree(points)
    counts = tree.query_ball_point(mid, r * (1 + 1e-7) + 1e-12, return_length=True)
    return counts > 2


def _split_points(points: np.ndarray, corner: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(S, 2) split point of each segment: midpoint, or concentric shell next to one corner."""
    a, b = points[segs[:, 0]], points[segs[:, 1]]
    length = np.hypot(*(b - a).T)
    t = np.full(len(segs), 0.5)
    ca, cb = corner[segs[:, 0]], corner[segs[:, 1]]
    one = ca ^ cb
    if one.any():
        shell = 2.0 ** np.round(np.log2(np.maximum(length[one] / 2, 1e-12)))
        frac = np.clip(shell / np.maximum(length[one], 1e-300), 0.3, 0.7)
        t[one] = np.where(ca[one], frac, 1 - frac)
    return a + t[:, None] * (b - a)


def _refine_conforming(polygon: shapely.Polygon, h: float, min_angle: float, steiner: np.ndarray) -> TriMesh:
    points, corner, segs = _initial_pslg(polygon, h)
    n_ring = len(points)
    points = np.concatenate([points, steiner])
    corner = np.concatenate([corner, np.zeros(len(steiner), dtype=bool)])
    steiner_idx = np.arange(n_ring, n_ring + len(steiner), dtype=np.int64)
    r_max = h / math.sqrt(3.0)
    min_seg = 1e-3 * min(h, 1.0)
    shapely.prepare(polygon)
    max_points = max(20 * len(points), int(40 * polygon.area / (h * h)) + 200)
    complete = False
    for _ in range(500):
        # 1. split encroached segments until the boundary is a set of Delaunay edges
        for _inner in range(200):
            enc = _encroached(points, segs)
            seg_len = np.hypot(*(points[segs[:, 1]] - points[segs[:, 0]]).T)
            enc &= seg_len > min_seg
            if not enc.any():
                break
            points, corner, segs = _split(points, corner, segs, enc)
        if len(points) > max_points:
            break
        # 2. Delaunay triangulation, keep the triangles inside
        faces = _interior_faces(points, polygon)
        tri = points[faces]
        ang = triangle_angles(points, faces).min(1)
        centre, radius = circumcircles(tri)
        bad = (ang < min_angle) | (radius > r_max)
        if not bad.any():
            complete = True
            break
        order = np.flatnonzero(bad)
        order = order[np.lexsort((-radius[order], ang[order]))]
        cand, cand_r = centre[order], radius[order]
        # 3. circumcentres that encroach a segment split it instead
        a, b = points[segs[:, 0]], points[segs[:, 1]]
        mid, sr = 0.5 * (a + b), 0.5 * np.hypot(*(b - a).T)
        d2 = ((cand[:, None, :] - mid[None]) ** 2).sum(-1)  # (C, S)
        enc_by = d2 <= (sr[None] * (1 + 1e-7)) ** 2
        hits = enc_by.any(1)
        to_split = enc_by[hits].any(0) & (sr * 2 > min_seg)
        inside = shapely.contains_xy(polygon, cand[:, 0], cand[:, 1])
        keep = ~hits & inside
        if (~hits & ~inside).any():  # numerically outside without encroaching: split nearest
            for c in cand[~hits & ~inside]:
                to_split[np.argmin(((mid - c) ** 2).sum(1) - sr**2)] = True
        accepted: list[np.ndarray] = []
        for c, r in zip(cand[keep], cand_r[keep]):
            if accepted:
                acc = np.asarray(accepted)
                if (((acc - c) ** 2).sum(1) < (0.5 * r) ** 2).any():
                    continue
            accepted.append(c)
        if to_split.any():
            points, corner, segs = _split(points, corner, segs, to_split)
        if accepted:
            points = np.concatenate([points, np.asarray(accepted)])
            corner = np.concatenate([corner, np.zeros(len(accepted), dtype=bool)])
        if not to_split.any() and not accepted:
            break  # nothing left that refinement can fix
    faces = _interior_faces(points, polygon)
    # drop vertices no face uses (cannot normally happen), keeping Steiner indices valid
    used = np.zeros(len(points), dtype=bool)
    used[faces.ravel()] = True
    used[steiner_idx] = True
    remap = np.cumsum(used) - 1
    return TriMesh(points[used], remap[faces], remap[steiner_idx], complete)


def _split(points, corner, segs, which):
    new = _split_points(points, corner, segs[which])
    idx = len(points) + np.arange(len(new))
    a, b = segs[which, 0], segs[which, 1]
    segs = np.concatenate([segs[~which], np.stack([a, idx], 1), np.stack([idx, b], 1)])
    return np.concatenate([points, new]), np.concatenate([corner, np.zeros(len(new), dtype=bool)]), segs


def _interior_faces(points: np.ndarray, polygon: shapely.Polygon) -> np.ndarray:
    dt = Delaunay(points)
    faces = dt.simplices.astype(np.int64)
    tri = points[faces]
    area2 = np.abs(
        (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
        - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1])
    )
    c = tri.mean(1)
    keep = shapely.contains_xy(polygon, c[:, 0], c[:, 1]) & (area2 > 1e-12)
    return orient_ccw(points, faces[keep])


# ---- Shewchuk's Triangle (optional) ----------------------------------------------------------


def triangle_available() -> bool:
    try:
        import triangle  # noqa: F401
    except ImportError:
        return False
    return True


def _triangulate_shewchuk(polygon: shapely.Polygon, h: float, min_angle: float, steiner: np.ndarray) -> TriMesh:
    try:
        import triangle as tr
    except ImportError:
        raise PuppetError(
            "the 'triangle' triangulator needs the optional package: pip install 'neuralpuppet[triangle]' "
            "(Shewchuk's Triangle; non-commercial licence)"
        ) from None
    points, _corner, segs = _initial_pslg(polygon, h)
    holes = [shapely.Polygon(r).representative_point().coords[0] for r in polygon.interiors]
    n = len(points)
    data = {"vertices": np.concatenate([points, steiner]), "segments": segs}
    if holes:
        data["holes"] = np.asarray(holes)
    max_area = math.sqrt(3) / 4 * h * h
    out = tr.triangulate(data, f"pq{min_angle:g}a{max_area:.6g}Q")
    verts = np.asarray(out["vertices"], dtype=np.float64)
    faces = orient_ccw(verts, np.asarray(out["triangles"], dtype=np.int64))
    return TriMesh(verts, faces, np.arange(n, n + len(steiner), dtype=np.int64), True)
