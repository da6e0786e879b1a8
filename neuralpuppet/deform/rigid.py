"""Rigid motions of a part and what hangs from it, on (B, V, 2) poses.

The limb search (:mod:`neuralpuppet.deform.search`), the look-alike trade
(:mod:`neuralpuppet.deform.look_alike`) and the pose augmentation turn parts about a point and
read a part's rigid pose off a fit; this module holds those pieces below all of them.
"""

from __future__ import annotations

import numpy as np
import torch

from neuralpuppet.deform.arap import rotate2d


def part_centres(vertices: torch.Tensor, part_mask: torch.Tensor) -> torch.Tensor:
    """(B, 2) centroid of the vertices selected by the (V,) bool ``part_mask`` in each pose."""
    return vertices[:, part_mask].mean(1)


def rotate_about(vertices: torch.Tensor, moving: torch.Tensor, pivot: torch.Tensor,
                 angle: float | torch.Tensor) -> torch.Tensor:
    """Rotate the ``moving`` vertices of (B, V, 2) by ``angle`` radians about (B, 2) ``pivot``.

    ``angle`` is one float for all frames or a (B,) tensor, one per frame. The rotation is in
    canvas coordinates (x right, y down): positive angles turn clockwise on screen. Returns a
    new tensor.
    """
    if isinstance(angle, torch.Tensor):
        c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]  # (B, 1): one per frame
    else:
        c, s = float(np.cos(angle)), float(np.sin(angle))
    out = vertices.clone()
    out[:, moving] = pivot[:, None] + rotate2d(vertices[:, moving] - pivot[:, None], c, s)
    return out


def rigid_pose(rest: torch.Tensor, fitted: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Angle (B,) and centroid (B, 2) of the best rigid map of (n, 2) ``rest`` onto (B, n, 2)
    ``fitted`` in the least-squares sense (2D Procrustes about the centroids, closed form)."""
    a = rest - rest.mean(0)
    q0 = fitted.mean(1)
    b = fitted - q0[:, None]
    dot = (a[None, :, 0] * b[..., 0] + a[None, :, 1] * b[..., 1]).sum(1)
    cross = (a[None, :, 0] * b[..., 1] - a[None, :, 1] * b[..., 0]).sum(1)
    return torch.atan2(cross, dot), q0
