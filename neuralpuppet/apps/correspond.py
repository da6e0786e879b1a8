"""Correspondence estimation through the template (paper section 4.3).

Both frames are fitted; a point of frame A is located on A's fitted mesh (top-most
triangle, barycentric coordinates) and carried with the same coordinates to B's fit
(:func:`neuralpuppet.geometry.locate.correspond`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from neuralpuppet.geometry.locate import correspond

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel


def correspond_frames(model: DeformationModel, image_a: torch.Tensor, image_b: torch.Tensor, points_a_canvas_px,
                      fit=None, masks: torch.Tensor | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Carry points of frame A to frame B.

    Args:
        model: a :class:`~neuralpuppet.deform.stage.DeformationModel`.
        image_a, image_b: (3, S, S) or (1, 3, S, S) float in [0, 1] on the run's canvas.
        points_a_canvas_px: (N, 2) points of A in canvas pixels.
        fit: the test-time fit (:class:`~neuralpuppet.deform.fit_settings.FitSettings`; default
            the one every command uses).
        masks: (2, 1, S, S) the frames' foreground masks, or None.

    Returns:
        points_b: (N, 2) float64 canvas pixels in B (NaN where the point is outside the
        character in A); inside: (N,) bool.
    """
    from neuralpuppet.deform.fit import fit_frames

    S = model.canvas_size
    x = torch.cat([image_a.reshape(1, 3, S, S), image_b.reshape(1, 3, S, S)]).to(model.device)
    m = None if masks is None else masks.reshape(2, 1, S, S).to(model.device)
    v = fit_frames(model, x, m, settings=fit).vertices.detach().cpu().numpy().astype(np.float64) * S
    p = np.asarray(points_a_canvas_px, dtype=np.float64).reshape(-1, 2)
    pb = correspond(v[0], v[1], model.puppet.faces, model.puppet.face_part, p)
    return pb, ~np.isnan(pb[:, 0])
