"""Pixels between torch and files: float images in [0, 1] to 8-bit arrays, one rounding rule.

Every command, preview and export that turns a rendering into an image file goes through
:func:`to_uint8` (round half up, clamped), so the same rendering gives the same bytes everywhere.
"""

from __future__ import annotations

import numpy as np
import torch


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """(B, C, H, W) float in [0, 1] -> (B, H, W, C) uint8 (or (C, H, W) -> (H, W, C))."""
    if images.ndim == 3:
        return to_uint8(images[None])[0]
    return (images.detach().clamp(0, 1).permute(0, 2, 3, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def premultiply(rgba: np.ndarray) -> np.ndarray:
    """(..., 4) uint8 straight RGBA -> (..., 4) float32 premultiplied RGBA in [0, 1]."""
    out = rgba.astype(np.float32) / 255.0
    out[..., :3] *= out[..., 3:4]
    return out


def unpremultiply(premult: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(..., 4) float premultiplied RGBA in [0, 1] -> (..., 4) uint8 straight RGBA.

    Colour is divided by alpha where alpha exceeds ``eps`` and is 0 (black) elsewhere, so fully
    transparent pixels carry no stray colour; rounding is to nearest, clamped to 0..255.
    """
    a = premult[..., 3:4]
    rgb = np.where(a > eps, premult[..., :3] / np.maximum(a, eps), 0.0)
    out = np.concatenate([rgb, a], axis=-1)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


def cv2_affine(A: np.ndarray) -> np.ndarray:
    """(2, 3) map of continuous pixel coordinates -> the same map as OpenCV's matrix.

    Continuous coordinates put the centre of pixel (row r, col c) at ``(c + .5, r + .5)``
    (docs/CONVENTIONS.md); ``cv2.warpAffine`` and friends index pixel centres at integers. For
    ``p' = A[:, :2] p + A[:, 2]`` the index map is ``q' = A[:, :2] q + (A[:, :2] @ (.5, .5) + A[:, 2] - .5)``.
    Pass the map from destination to source with ``WARP_INVERSE_MAP``, or source to destination
    without it, exactly as OpenCV expects.
    """
    A = np.asarray(A, np.float64)
    M = A.copy()
    M[:, 2] = A[:, :2] @ np.array([0.5, 0.5]) + A[:, 2] - 0.5
    return M
