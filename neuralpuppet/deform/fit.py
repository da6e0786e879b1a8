"""Applying a trained deformation network to frames, with an optional test-time fit.

The test-time fit (beyond the paper): starting from the network's prediction
v = D(E(x)), a few Adam steps on the latent z (the fit stays on the learned pose manifold)
or on the vertices directly (freer, can fix what the network missed), with the same loss
as training (Eq. 4, full resolution); or ``fit_mode="search"``: two rounds of the limb search
(:mod:`neuralpuppet.deform.search`: discrete rotations of each part about its hinge, kept where
they lower the loss) each followed by ``fit_steps`` vertex steps, which gets limbs out of
the minima that gradients cannot leave (an arm fitted down by the side that is drawn raised).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from neuralpuppet.deform.descent import VERTEX_LR, fit_adam
from neuralpuppet.deform.fit_settings import DEFAULT_FIT, FIT_MODES, FitSettings  # noqa: F401 (re-exported)
from neuralpuppet.deform.model import frozen
from neuralpuppet.deform.search import search_and_fit

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel


@dataclass
class FitResult:
    """vertices: (B, V, 2) normalised canvas coordinates; z: (B, Z) the latent code of the fit:
    E(x), the fitted latent, or for vertex and search fits the latent whose decoding is nearest
    to the fitted vertices (:func:`project_to_latent`)."""

    vertices: torch.Tensor
    z: torch.Tensor


def fit_frames(model: DeformationModel, images: torch.Tensor, masks: torch.Tensor | None = None, fit_steps: int | None = None,
               fit_mode: str | None = None, lr: float | None = None, settings: FitSettings | None = None) -> FitResult:
    """Fit the puppet to frames.

    Args:
        model: a :class:`~neuralpuppet.deform.stage.DeformationModel`.
        images: (B, 3, S, S) float in [0, 1] on the model's device.
        masks: (B, 1, S, S) foreground masks or None (the mask term is then skipped).
        fit_steps, fit_mode: as :class:`FitSettings` ``steps`` and ``mode`` (``fit_steps`` 0 with "z" or "vertices"
            is the network's prediction alone); either one left None comes from ``settings``.
        lr: Adam step size; default 1e-2 for z, 2e-3 (about 1/4 pixel at 128 px) for vertices.
        settings: the fit (default :data:`DEFAULT_FIT`).
    """
    st = settings or DEFAULT_FIT
    st = FitSettings(st.mode if fit_mode is None else fit_mode, st.steps if fit_steps is None else int(fit_steps))
    net = model.network
    net.eval()
    with torch.no_grad():
        z = net.encode(images)
        verts = net.decode(z)
    if st.network_only:
        return FitResult(verts, z)
    if st.mode == "search":
        verts = search_and_fit(model, verts, images, masks, fit_steps=st.steps)
        return FitResult(verts, project_to_latent(model, verts, z))
    with frozen(net):
        if st.mode == "z":
            z = fit_adam(model, z, images, masks, st.steps, lr or 1e-2, net.decode)
            with torch.no_grad():
                verts = net.decode(z)
            return FitResult(verts, z)
        verts = fit_adam(model, verts, images, masks, st.steps, lr or VERTEX_LR)
    return FitResult(verts, project_to_latent(model, verts, z))


def project_to_latent(model: DeformationModel, vertices: torch.Tensor, z0: torch.Tensor, steps: int = 60, lr: float = 2e-2) -> torch.Tensor:
    """The latent code whose decoding is nearest to ``vertices`` (B, V, 2): Adam on z from
    ``z0`` (B, Z), minimising the mean squared vertex distance. Decoder only, no rendering:
    a few milliseconds a frame. Gives the applications that work in the learned pose space
    (in-betweening, dragging) the same fit as every other command, as far as that space
    can hold it."""
    net = model.network
    target = vertices.detach()
    with frozen(net):
        z = z0.detach().clone().requires_grad_(True)
        opt = torch.optim.Adam([z], lr=lr)
        for _ in range(steps):
            loss = (net.decode(z) - target).pow(2).sum(-1).mean() * 1e4
            opt.zero_grad()
            loss.backward()
            opt.step()
    return z.detach()
