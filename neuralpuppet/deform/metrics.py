"""Fit quality against ground truth: template-point error, PCK, coverage IoU, correspondences.

All positions in pixels of the evaluation canvas unless stated otherwise. PCK follows the
paper (section 4.3): a point is correct when it lies within ``alpha * L`` of the truth,
``L = max(width, height)``.
"""

from __future__ import annotations

import numpy as np


def vertex_errors(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean error per point. pred, truth: (..., N, 2) -> (..., N)."""
    return np.linalg.norm(np.asarray(pred, float) - np.asarray(truth, float), axis=-1)


def pck(errors: np.ndarray, size: float, alpha: float) -> float:
    """Fraction of errors within ``alpha * size`` (errors in pixels, NaN counts as wrong)."""
    e = np.asarray(errors, float).ravel()
    if e.size == 0:
        return float("nan")
    return float(np.mean(np.nan_to_num(e, nan=np.inf) <= alpha * size))


def mask_iou(a: np.ndarray, b: np.ndarray, threshold: float = 0.5) -> float:
    """IoU of two masks (any shape, values in [0, 1] or bool), thresholded."""
    a = np.asarray(a, float) > threshold
    b = np.asarray(b, float) > threshold
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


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
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    p = np.asarray(points, float).reshape(-1, 2)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]  # (F, 2)
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])  # (F,)
    det = np.where(np.abs(det) < 1e-15, np.nan, det)
    dx = p[:, None, 0] - a[None, :, 0]  # (N, F)
    dy = p[:, None, 1] - a[None, :, 1]
    l1 = (dx * (c[:, 1] - a[:, 1]) - dy * (c[:, 0] - a[:, 0])) / det
    l2 = ((b[:, 0] - a[:, 0]) * dy - (b[:, 1] - a[:, 1]) * dx) / det
    l0 = 1 - l1 - l2
    inside = (l0 >= -eps) & (l1 >= -eps) & (l2 >= -eps)  # NaN compares False
    key = np.asarray(face_layer, np.int64)[None, :] * (len(f) + 1) + np.arange(len(f))[None, :]
    key = np.where(inside, key, -1)
    best = key.argmax(1)
    hit = key[np.arange(len(p)), best] >= 0
    face = np.where(hit, best, -1)
    bary = np.zeros((len(p), 3))
    rows = np.nonzero(hit)[0]
    bary[rows] = np.stack([l0[rows, best[rows]], l1[rows, best[rows]], l2[rows, best[rows]]], -1)
    return face, bary


def carry_points(face: np.ndarray, bary: np.ndarray, faces: np.ndarray, vertices_b: np.ndarray) -> np.ndarray:
    """Positions of located points on another deformation of the same mesh, (N, 2); NaN where face is -1."""
    out = np.full((len(face), 2), np.nan)
    ok = face >= 0
    tri = np.asarray(vertices_b, float)[np.asarray(faces)[face[ok]]]  # (n, 3, 2)
    out[ok] = (bary[ok, :, None] * tri).sum(1)
    return out


def correspond(vertices_a: np.ndarray, vertices_b: np.ndarray, faces: np.ndarray, face_layer: np.ndarray,
               points_a: np.ndarray) -> np.ndarray:
    """Carry points of frame A to frame B through the template (paper section 4.3).

    Each point is located on A's fitted mesh (top-most triangle, barycentric coordinates)
    and moved with the same coordinates on B's fitted mesh. (N, 2); NaN for points outside
    the character in A.
    """
    face, bary = locate_points(vertices_a, faces, face_layer, points_a)
    return carry_points(face, bary, faces, vertices_b)
