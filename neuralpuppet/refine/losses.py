"""Losses of the refinement cGAN (paper Eq. 5 and 6): WGAN-GP plus an L1 term.

Pure functions over a critic (any callable from images to scores) and tensors; the trainer
only calls them. A frame's critic score is the mean of its patch scores, so ``E[D(x)]`` is
the mean over batch and patches.

The L1 term ``||G(x_rend) - x_input||_1`` is a **mean** over pixels and channels (values in
[0, 1]), not a sum: its value reads the same at every image size (mean absolute error per
channel value). Its weight must be set against the critic: the gradient penalty holds the
critic's gradient near norm 1 over the whole frame, while the mean L1's gradient has norm
``gamma_1 / sqrt(C*H*W)`` per frame. The default ``gamma_1 = 500`` makes that about 2.3 at
128x128 (L1 dominant); at other sizes scale gamma_1 by the square root of the pixel ratio to
keep the same balance.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from neuralpuppet.errors import InputError

Critic = Callable[[Tensor], Tensor]  # (B, C, H, W) -> (B, ...) scores


def critic_score(critic: Critic, images: Tensor) -> Tensor:
    """Per-frame critic score D(x): the mean of the critic's outputs over all but the batch axis.

    Shape: (B, C, H, W) -> (B,).
    """
    scores = critic(images)
    return scores.reshape(scores.shape[0], -1).mean(dim=1)


def interpolate(real: Tensor, fake: Tensor, eps: Tensor) -> Tensor:
    """x_hat = eps * fake + (1 - eps) * real, one eps per frame (the paper's convention).

    Shape: real, fake (B, C, H, W); eps (B,) -> (B, C, H, W).
    """
    e = eps.reshape(-1, *([1] * (real.ndim - 1))).to(real)
    return e * fake + (1.0 - e) * real


def gradient_penalty(
    critic: Critic,
    real: Tensor,
    fake: Tensor,
    eps: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """The last term of Eq. 6 without its weight: E[(||grad_x_hat D(x_hat)||_2 - 1)^2].

    The norm is taken per frame over all of (C, H, W); the gradient keeps its graph
    (``create_graph=True``) so the penalty can be minimised over the critic's parameters.
    ``real`` and ``fake`` are treated as constants (detached).

    Args:
        critic: images (B, C, H, W) -> scores (B, ...); frames must not interact (no batch norm).
        real: (B, C, H, W) frames x_real from the training set.
        fake: (B, C, H, W) generated frames G(x_rend).
        eps: (B,) interpolation weights of ``fake`` in [0, 1]; drawn uniformly if None.
        generator: torch.Generator for drawing eps (CPU), for reproducible runs.

    Returns:
        scalar tensor.
    """
    if real.shape != fake.shape:
        raise InputError(f"gradient_penalty: real {tuple(real.shape)} and fake {tuple(fake.shape)} differ")
    B = real.shape[0]
    if eps is None:
        eps = torch.rand(B, generator=generator)
    if eps.shape != (B,):
        raise InputError(f"gradient_penalty: eps must have shape ({B},), got {tuple(eps.shape)}")
    x_hat = interpolate(real.detach(), fake.detach(), eps).requires_grad_(True)
    scores = critic_score(critic, x_hat)  # (B,)
    # Frames are independent, so the gradient of the sum holds each frame's own gradient.
    (grad,) = torch.autograd.grad(scores.sum(), x_hat, create_graph=True)
    norms = grad.reshape(B, -1).norm(2, dim=1)  # (B,)
    return ((norms - 1.0) ** 2).mean()


def l1_term(fake: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean absolute error ||fake - target||_1 / (C*H*W), averaged over the batch.

    With ``mask`` (B, 1, H, W) in [0, 1], only masked pixels count and the mean is over them
    (characters in the wild: the background of the input frame is not the character's).
    """
    diff = (fake - target).abs()  # (B, C, H, W)
    if mask is None:
        return diff.mean()
    m = mask.expand_as(diff)
    return (diff * m).sum() / m.sum().clamp_min(1.0)


def generator_loss(
    critic: Critic,
    fake: Tensor,
    target: Tensor,
    gamma_1: float,
    mask: Tensor | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 5: L_G = -E[D(G(x_rend))] + gamma_1 * ||G(x_rend) - x_input||_1.

    Args:
        critic: images -> scores.
        fake: (B, 3, H, W) G(x_rend), with its graph to G.
        target: (B, 3, H, W) x_input, the frames the renderings were fitted to.
        gamma_1: weight of the (mean) L1 term.
        mask: optional (B, 1, H, W); the critic then sees ``fake * mask`` and L1 is masked.

    Returns:
        (scalar loss, {"adversarial": -E[D], "l1": mean L1}) with the parts detached.
    """
    critic_input = fake if mask is None else fake * mask
    adversarial = -critic_score(critic, critic_input).mean()
    l1 = l1_term(fake, target, mask)
    loss = adversarial + gamma_1 * l1
    return loss, {"adversarial": adversarial.detach(), "l1": l1.detach()}


def critic_loss(
    critic: Critic,
    real: Tensor,
    fake: Tensor,
    gamma_2: float,
    eps: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 6: L_D = E[D(G(x_rend))] - E[D(x_real)] + gamma_2 * GP.

    ``real`` and ``fake`` (B, 3, H, W) are taken as given (masked by the caller if needed) and
    detached. Returns (scalar loss, {"wasserstein": E[D(real)] - E[D(fake)], "gp": GP}),
    the parts detached; the Wasserstein estimate is the curve worth watching.
    """
    real, fake = real.detach(), fake.detach()
    d_real = critic_score(critic, real).mean()
    d_fake = critic_score(critic, fake).mean()
    gp = gradient_penalty(critic, real, fake, eps=eps, generator=generator)
    loss = d_fake - d_real + gamma_2 * gp
    return loss, {"wasserstein": (d_real - d_fake).detach(), "gp": gp.detach()}
