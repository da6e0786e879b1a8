"""Fit quality against ground truth: template-point error, PCK, coverage IoU, correspondences.

All positions in pixels of the evaluation canvas unless stated otherwise. PCK follows the
paper (section 4.3): a point is correct when it lies within ``alpha * L`` of the truth,
``L = max(width, height)``.
"""

from __future__ import annotations

import numpy as np

from neuralpuppet.geometry.locate import carry_points, locate_points  # noqa: F401 (re-exported)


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


def correspond(vertices_a: np.ndarray, vertices_b: np.ndarray, faces: np.ndarray, face_layer: np.ndarray,
               points_a: np.ndarray) -> np.ndarray:
    """Carry points of frame A to frame B through the template (paper section 4.3).

    Each point is located on A's fitted mesh (top-most triangle, barycentric coordinates)
    and moved with the same coordinates on B's fitted mesh. (N, 2); NaN for points outside
    the character in A.
    """
    face, bary = locate_points(vertices_a, faces, face_layer, points_a)
    return carry_points(face, bary, faces, vertices_b)
