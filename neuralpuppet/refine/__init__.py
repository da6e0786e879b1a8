"""Appearance refinement (paper section 3.3): a conditional WGAN-GP that turns the rendering of
the fitted puppet into the final frame.

- ``config``    :class:`RefineConfig`, the settings (saved beside every checkpoint)
- ``networks``  :class:`UNetGenerator` (pix2pix U-Net, residual) and :class:`PatchCritic`
- ``losses``    Eq. 5 and 6 as pure functions, with the gradient penalty on its own
- ``train``     :func:`train_refinement`, :func:`load_generator`, :func:`refine_images`
"""

from neuralpuppet.refine.config import RefineConfig
from neuralpuppet.refine.losses import (
    critic_loss,
    generator_loss,
    gradient_penalty,
    l1_term,
)
from neuralpuppet.refine.networks import PatchCritic, UNetGenerator
from neuralpuppet.refine.train import (
    RefineResult,
    load_generator,
    refine_images,
    train_refinement,
)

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
