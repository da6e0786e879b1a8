"""Applying a trained deformation network to frames, with optional test-time refinement.

Test-time refinement (beyond the paper): starting from the network's prediction
v = D(E(x)), a few Adam steps on the latent z (the fit stays on the learned pose manifold)
or on the vertices directly (freer, can fix what the network missed), with the same loss
as training (Eq. 4, full resolution); or ``refine="search"``: two rounds of the limb search
(:mod:`neuralpuppet.deform.search`: discrete rotations of each part about its hinge, kept where
they lower the loss) each followed by ``refine_steps`` vertex steps, which gets limbs out of
the minima that gradients cannot leave (an arm fitted down by the side that is drawn raised).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from neuralpuppet.deform.model import frozen
from neuralpuppet.errors import InputError


@dataclass
class FitResult:
    """vertices: (B, V, 2) normalised canvas coordinates; z: (B, Z) latent (after refinement when refined on z)."""

    vertices: torch.Tensor
    z: torch.Tensor


def fit_frames(model, images: torch.Tensor, masks: torch.Tensor | None = None, refine_steps: int = 0,
               refine: str = "z", lr: float | None = None) -> FitResult:
    """Fit the puppet to frames.

    Args:
        model: a :class:`~neuralpuppet.deform.train.DeformationModel`.
        images: (B, 3, S, S) float in [0, 1] on the model's device.
        masks: (B, 1, S, S) foreground masks or None (the mask term is then skipped).
        refine_steps: 0 for the network's prediction alone ("z", "vertices"); for "search",
            the vertex steps after each search round (0: the search alone).
        refine: "z", "vertices" or "search".
        lr: Adam step size; default 1e-2 for z, 2e-3 (about 1/4 pixel at 128 px) for vertices.
    """
    if refine not in ("z", "vertices", "search"):
        raise InputError(f"refine must be 'z', 'vertices' or 'search', got {refine!r}")
    net = model.network
    net.eval()
    with torch.no_grad():
        z = net.encode(images)
        verts = net.decode(z)
    if refine == "search":
        from neuralpuppet.deform.search import search_and_refine

        return FitResult(search_and_refine(model, verts, images, masks, refine_steps=max(0, refine_steps)), z)
    if refine_steps <= 0:
        return FitResult(verts, z)
    with frozen(net):
        if refine == "z":
            z = refine_adam(model, z, images, masks, refine_steps, lr or 1e-2, net.decode)
            with torch.no_grad():
                verts = net.decode(z)
        else:
            verts = refine_adam(model, verts, images, masks, refine_steps, lr or 2e-3)
    return FitResult(verts, z)


def refine_adam(model, var: torch.Tensor, images: torch.Tensor, masks: torch.Tensor | None, steps: int, lr: float,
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
