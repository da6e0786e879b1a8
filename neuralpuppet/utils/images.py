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
