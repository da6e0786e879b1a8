"""High-resolution output (supplementary Figure D): the fitted vertices rendered at any size.

The vertices are normalised (pixels / S), so the same fit renders at 32..2048 px from the
puppet's layered texture atlas. The atlas is at the reference frame's resolution: that is
the limit of texture detail; above it the renderer samples the atlas bilinearly (sharp
silhouettes and layer edges, smooth but not more detailed texture).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from neuralpuppet.apps.export import straight_rgba
from neuralpuppet.utils.images import to_uint8
from neuralpuppet.errors import InputError

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel

MIN_SIZE, MAX_SIZE = 32, 2048


def render_high_res(model: DeformationModel, vertices: torch.Tensor, size: int, background=None) -> np.ndarray:
    """Render fitted vertices at ``size`` x ``size``.

    Args:
        model: a :class:`~neuralpuppet.deform.stage.DeformationModel`.
        vertices: (B, V, 2) normalised canvas coordinates.
        size: output side in pixels, 32..2048.
        background: None for transparent (straight-alpha RGBA), or (r, g, b) in [0, 1].

    Returns:
        (B, size, size, 4) uint8 RGBA (straight alpha), or (B, size, size, 3) with a background.
    """
    if not MIN_SIZE <= int(size) <= MAX_SIZE:
        raise InputError(f"size must lie in {MIN_SIZE}..{MAX_SIZE}, got {size}")
    out = []
    with torch.no_grad():
        for b in range(len(vertices)):  # one at a time: a 2048 render holds ~1 GB of fragments
            r = model.renderer(vertices[b:b + 1], int(size), background=background)
            if background is None:
                out.append(straight_rgba(r.rgba))
            else:
                out.append(to_uint8(r.rgb))
    return np.concatenate(out)
