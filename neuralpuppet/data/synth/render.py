"""Rendering a frame: each part's premultiplied sprite warped by its affine map (continuous
pixel coordinates, docs/CONVENTIONS.md) and composited back to front.
"""

from __future__ import annotations


import cv2
import numpy as np

from neuralpuppet.errors import InputError
from neuralpuppet.utils.images import cv2_affine, premultiply, unpremultiply



# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
def _render_one(premult_sprites, A: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Warp K premultiplied sprites by A (K, 2, 3), back to front.

    Returns:
        (S, S, 4) float32 premultiplied RGBA, (S, S) uint8 visible labels (k + 1, 0 empty).
    """
    S = int(size)
    acc = np.zeros((S, S, 4), np.float32)
    labels = np.zeros((S, S), np.uint8)
    for k, spr in enumerate(premult_sprites):
        w = cv2.warpAffine(spr, cv2_affine(A[k]), (S, S), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        a = w[..., 3:4]
        acc *= 1.0 - a
        acc += w
        labels[a[..., 0] >= 0.5] = k + 1
    return acc, labels


def render_parts(sprites: np.ndarray, affines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Warp part sprites by per-frame affines and composite them back to front.

    Args:
        sprites: (K, S, S, 4) uint8 straight RGBA, one per part, in reference pixels.
        affines: (N, K, 2, 3) or (K, 2, 3) float; reference pixels -> frame pixels.

    Returns:
        rgba: (N, S, S, 4) uint8 straight RGBA frames (transparent background).
        labels: (N, S, S) uint8 visible part labels (k + 1, 0 background).
    """
    sprites = np.asarray(sprites)
    A = np.asarray(affines, dtype=np.float64)
    if A.ndim == 3:
        A = A[None]
    if sprites.ndim != 4 or sprites.shape[3] != 4 or sprites.dtype != np.uint8:
        raise InputError(f"render_parts: sprites must be (K, S, S, 4) uint8, got {sprites.shape} {sprites.dtype}")
    if A.shape[1:] != (len(sprites), 2, 3):
        raise InputError(f"render_parts: affines must be (N, {len(sprites)}, 2, 3), got {A.shape}")
    S = sprites.shape[1]
    pm = [premultiply(s) for s in sprites]
    rgba = np.empty((len(A), S, S, 4), np.uint8)
    labels = np.empty((len(A), S, S), np.uint8)
    for n in range(len(A)):
        acc, labels[n] = _render_one(pm, A[n], S)
        rgba[n] = unpremultiply(acc)
    return rgba, labels
