"""Part masks to simplified polygons with holes.

A mask (H, W) bool is read as the union of its pixel squares: pixel (row r, col c) is the
square ``[c, c+1] x [r, r+1]`` around its centre ``(c + 0.5, r + 0.5)``. That outline is
exact (no half-pixel shrink) and is then simplified by Douglas-Peucker within a tolerance
(``simplify_px``), so the polygon stays within that distance of the mask.

Connectivity: two pixels touching only at a corner count as connected, and such corner
pinches are bridged by adding one pixel (:func:`bridge_diagonals`), so every connected
mask gives one simple polygon (with holes) whose boundary never touches itself.
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy import ndimage
from shapely.geometry.polygon import orient

_FOUR = ndimage.generate_binary_structure(2, 1)
_EIGHT = ndimage.generate_binary_structure(2, 2)


def bridge_diagonals(mask: np.ndarray) -> np.ndarray:
    """Fill one pixel of every 2x2 checkerboard (pixels touching only at a corner).

    Returns a new (H, W) bool mask; only pixels next to a pinch are added, so a
    4-connected component of the result is an 8-connected component of the input.
    """
    m = np.asarray(mask, dtype=bool).copy()
    while True:
        a, b, c, d = m[:-1, :-1], m[:-1, 1:], m[1:, :-1], m[1:, 1:]
        diag = a & d & ~b & ~c  # pattern [[1, 0], [0, 1]] -> fill the top-right pixel
        anti = b & c & ~a & ~d  # pattern [[0, 1], [1, 0]] -> fill the top-left pixel
        if not (diag.any() or anti.any()):
            return m
        r, cc = np.nonzero(diag)
        m[r, cc + 1] = True
        r, cc = np.nonzero(anti)
        m[r, cc] = True


def mask_pieces(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """8-connected pieces of a mask.

    Returns:
        labels (H, W) int32 (0 = background, 1..n the pieces) and sizes (n,) int64 pixels.
    """
    labels, n = ndimage.label(np.asarray(mask, dtype=bool), structure=_EIGHT)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:].astype(np.int64)
    return labels.astype(np.int32), sizes


def remove_specks(mask: np.ndarray, min_px: int) -> tuple[np.ndarray, int, int]:
    """Drop pieces smaller than ``min_px`` pixels and fill holes smaller than ``min_px``.

    Returns:
        (cleaned mask, number of pieces dropped, number of holes filled).
    """
    m = np.asarray(mask, dtype=bool)
    labels, sizes = mask_pieces(m)
    small = np.flatnonzero(sizes < min_px) + 1
    out = m & ~np.isin(labels, small) if len(small) else m.copy()
    # holes: 4-connected background pieces that do not reach the (padded) border
    bg, n_bg = ndimage.label(np.pad(~out, 1, constant_values=True), structure=_FOUR)
    outside_label = bg[0, 0]
    bsizes = np.bincount(bg.ravel(), minlength=n_bg + 1)
    tiny_holes = [k for k in range(1, n_bg + 1) if k != outside_label and bsizes[k] < min_px]
    if tiny_holes:
        out = out | np.isin(bg[1:-1, 1:-1], tiny_holes)
    return out, len(small), len(tiny_holes)


def pixel_region(mask: np.ndarray):
    """The union of the mask's pixel squares as a shapely (Multi)Polygon, in pixels."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return shapely.Polygon()
    H, W = m.shape
    padded = np.zeros((H, W + 2), dtype=np.int8)
    padded[:, 1:-1] = m
    d = np.diff(padded, axis=1)
    rs, cs = np.nonzero(d == 1)  # run starts (column of first pixel)
    re, ce = np.nonzero(d == -1)  # run ends (column after last pixel); same row order
    boxes = shapely.box(cs, rs, ce, rs + 1)
    return shapely.union_all(boxes)


def _chamfer_ring(ring) -> np.ndarray:
    """Midpoints of the unit edges of a pixel-outline ring: every stair corner cut at 45 degrees."""
    unit = np.asarray(shapely.segmentize(ring, 1.0).coords)[:-1]
    mids = 0.5 * (unit + np.roll(unit, -1, axis=0))
    return np.vstack([mids, mids[:1]])


def chamfer(region: shapely.Polygon) -> shapely.Polygon:
    """The pixel outline with its stair corners cut (a marching-squares outline).

    It runs through the midpoints of the mask's boundary pixel edges, so it stays within
    0.36 px of the pixel squares and every pixel centre stays inside; 45-degree staircases
    become straight lines, which Douglas-Peucker then simplifies well.
    """
    poly = shapely.Polygon(_chamfer_ring(region.exterior), [_chamfer_ring(r) for r in region.interiors])
    return poly if poly.is_valid else region


def _drop_tiny_holes(poly: shapely.Polygon, min_area: float) -> shapely.Polygon:
    holes = [r for r in poly.interiors if shapely.Polygon(r).area >= min_area]
    return shapely.Polygon(poly.exterior, holes)


def chop_sharp_corners(poly: shapely.Polygon, min_angle_deg: float = 60.0, cut_px: float = 1.0) -> shapely.Polygon:
    """Cut off every convex corner sharper than ``min_angle_deg``.

    The tip is replaced by a short segment ``cut_px`` (or less, on short edges) from the
    corner, leaving two corners of ``90 + angle / 2`` degrees. The area lost is about
    ``cut_px**2 * sin(angle) / 2`` per corner. A cut that would make the polygon invalid
    is not made.
    """
    poly = orient(poly, sign=1.0)  # the region is on the left of every ring

    def chop_ring(ring: np.ndarray) -> np.ndarray:
        pts = ring[:-1]
        n = len(pts)
        if n < 3:
            return ring
        out = []
        for i in range(n):
            p, v, q = pts[i - 1], pts[i], pts[(i + 1) % n]
            din, dout = v - p, q - v
            lin, lout = np.hypot(*din), np.hypot(*dout)
            if lin == 0 or lout == 0:
                out.append(v)
                continue
            turn = np.degrees(np.arctan2(din[0] * dout[1] - din[1] * dout[0], din @ dout))
            interior = 180.0 - turn
            if interior < min_angle_deg:
                d = min(cut_px, 0.4 * lin, 0.4 * lout)
                out.append(v - din / lin * d)
                out.append(v + dout / lout * d)
            else:
                out.append(v)
        out = np.asarray(out)
        return np.vstack([out, out[:1]])

    ext = chop_ring(np.asarray(poly.exterior.coords))
    holes = [chop_ring(np.asarray(r.coords)) for r in poly.interiors]
    cut = shapely.Polygon(ext, holes)
    if cut.is_valid and not cut.is_empty:
        return cut
    return poly


def mask_to_polygon(mask: np.ndarray, simplify_px: float = 0.5, min_corner_deg: float = 60.0) -> shapely.Polygon:
    """One connected mask -> a simplified polygon with holes, sharp corners cut.

    Args:
        mask: (H, W) bool, one 8-connected piece (see :func:`mask_pieces`).
        simplify_px: Douglas-Peucker tolerance in pixels.
        min_corner_deg: convex corners sharper than this are cut (see
            :func:`chop_sharp_corners`); 60 degrees lets Delaunay refinement terminate.

    Raises:
        ValueError: the mask is empty or not in one piece (callers check that first and
            raise a user-facing error).
    """
    m = bridge_diagonals(mask)
    region = pixel_region(m)
    if region.is_empty:
        raise ValueError("empty mask")
    if region.geom_type != "Polygon":
        raise ValueError(f"mask is in {len(region.geoms)} pieces")
    smooth = chamfer(region)
    poly = smooth.simplify(simplify_px, preserve_topology=True) if simplify_px > 0 else smooth
    if poly.geom_type != "Polygon" or poly.is_empty:  # pragma: no cover - simplify keeps topology
        poly = smooth
    poly = _drop_tiny_holes(poly, min_area=1.0)
    poly = shapely.Polygon(shapely.remove_repeated_points(poly.exterior), [shapely.remove_repeated_points(r) for r in poly.interiors])
    return chop_sharp_corners(poly, min_corner_deg)


def polygon_rings(poly: shapely.Polygon) -> list[np.ndarray]:
    """The rings of a polygon, exterior first, each (N, 2) float64 without the closing point."""
    poly = orient(poly, sign=1.0)
    rings = [poly.exterior, *poly.interiors]
    return [np.asarray(r.coords, dtype=np.float64)[:-1] for r in rings]
