"""Gradient descent of the training loss (Eq. 4, full resolution) on fitted vertices or latents.

The test-time fit (:mod:`neuralpuppet.deform.fit`) and the limb search
(:mod:`neuralpuppet.deform.search`) both end in a few of these steps; they live here, below
both, so that neither imports the other's module for them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # for annotations only: the model's module needs nothing from here
    from neuralpuppet.deform.stage import DeformationModel

VERTEX_LR = 2e-3  # Adam step on vertices (normalised): about 1/4 pixel at 128 px


def fit_adam(model: DeformationModel, var: torch.Tensor, images: torch.Tensor, masks: torch.Tensor | None, steps: int, lr: float,
                to_vertices=None) -> torch.Tensor:
    """``steps`` Adam steps of the training loss (Eq. 4, full resolution) on ``var``.

    ``var`` is (B, V, 2) vertices, or a (B, Z) latent with ``to_vertices`` the decoder. The
    network's parameters should be frozen (:func:`~neuralpuppet.deform.model.frozen`).

    Returns:
        the optimised ``var``, detached.
    """
    var = var.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([var], lr=lr)
    for _ in range(steps):
        v = var if to_vertices is None else to_vertices(var)
        loss = model.loss(v, images, masks).total * images.shape[0]  # per-frame losses are independent
        opt.zero_grad()
        loss.backward()
        opt.step()
    return var.detach()
