"""Appearance refinement (paper section 3.3): a conditional WGAN-GP that turns the rendering of
the fitted puppet into the final frame.

- ``config``    :class:`RefineConfig`, the settings (saved beside every checkpoint)
- ``networks``  :class:`UNetGenerator` (pix2pix U-Net, residual) and :class:`PatchCritic`
- ``losses``    Eq. 5 and 6 as pure functions, with the gradient penalty on its own
- ``stage``     the trained G of a run: :func:`load_generator`, :func:`refine_images`
- ``train``     :func:`train_refinement`, the WGAN-GP training loop
"""

from neuralpuppet.refine.config import RefineConfig
from neuralpuppet.refine.losses import (
    critic_loss,
    generator_loss,
    gradient_penalty,
    l1_term,
)
from neuralpuppet.refine.networks import PatchCritic, UNetGenerator
from neuralpuppet.refine.stage import load_generator, refine_images


def __getattr__(name: str):
    # the training loop is imported only when asked for, so that using a trained generator
    # (``neuralpuppet.refine.stage``) does not load it
    if name in ("RefineResult", "train_refinement"):
        from neuralpuppet.refine import train

        return getattr(train, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "RefineConfig",
    "UNetGenerator",
    "PatchCritic",
    "gradient_penalty",
    "generator_loss",
    "critic_loss",
    "l1_term",
    "RefineResult",
    "train_refinement",
    "load_generator",
    "refine_images",
]
