"""Fit quality against ground truth: template-point error, PCK, coverage IoU.

Correspondences through the template are :func:`neuralpuppet.geometry.locate.correspond`.

All positions in pixels of the evaluation canvas unless stated otherwise. PCK follows the
paper (section 4.3): a point is correct when it lies within ``alpha * L`` of the truth,
``L = max(width, height)``.
"""

from __future__ import annotations

import numpy as np

from neuralpuppet.geometry.locate import correspond  # noqa: F401 (with the metrics it is scored by)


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
