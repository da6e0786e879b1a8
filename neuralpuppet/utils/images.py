"""Pixels between torch, OpenCV and files: the one home of image conversions.

- :func:`to_uint8`: float images in [0, 1] to 8-bit arrays, one rounding rule (round half up,
  clamped); every command, preview and export that turns a rendering into an image file goes
  through it, so the same rendering gives the same bytes everywhere.
- :func:`premultiply` / :func:`unpremultiply`: straight and premultiplied alpha.
- :func:`cv2_affine`: a map of continuous pixel coordinates as OpenCV's matrix.
- :func:`part_colours`, :func:`checkerboard`: the colours pictures give parts and transparency.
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


_PALETTE = np.array(
    [
        (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
        (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
    ],
    dtype=np.uint8,
)  # matplotlib tab10, RGB


def part_colours(n: int) -> np.ndarray:
    """(n, 3) uint8 RGB colour of each part (tab10, repeating with a brightness shift)."""
    k = np.arange(n)
    base = _PALETTE[k % len(_PALETTE)].astype(np.float64)
    shade = 1.0 - 0.25 * ((k // len(_PALETTE)) % 3)
    return np.clip(base * shade[:, None], 0, 255).astype(np.uint8)


def checkerboard(h: int, w: int, cell: int = 8) -> np.ndarray:
    """(h, w, 3) uint8 light grey checkerboard, to show transparency."""
    yy, xx = np.mgrid[0:h, 0:w]
    c = ((yy // cell + xx // cell) % 2).astype(np.uint8)
    return np.repeat((200 + 40 * c)[..., None], 3, axis=2).astype(np.uint8)
