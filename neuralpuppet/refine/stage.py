"""The refinement stage as its trained part: the generator G of a run, loaded and applied.

Everything that uses a trained refinement network (the pipeline, the evaluation, the
benchmarks) imports it from here, not from the training loop (:mod:`neuralpuppet.refine.train`):

- :func:`load_generator`: the trained G of ``RUN/refine/`` in eval mode, one-line errors for
  missing, corrupt or foreign checkpoints.
- :func:`refine_images`: G applied to renderings of the fitted puppet, in batches.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from neuralpuppet.errors import CheckpointError, InputError
from neuralpuppet.refine.config import RefineConfig
from neuralpuppet.refine.networks import UNetGenerator
from neuralpuppet.utils import run_folder

CHECKPOINT_VERSION = 1
OLD_FORMATS = ("neuralpuppet-refine",)  # the format tag of the release before, still read
RANGE_TOLERANCE = 1e-3


def check_stack(t: Tensor | None, name: str, channels: int, n: int | None, size: tuple[int, int] | None) -> None:
    """An InputError naming ``name`` unless ``t`` is None or an (N, channels, H, W) float stack in [0, 1]
    (``n`` images of ``size`` when given), finite and not empty."""
    if t is None:
        return
    if not isinstance(t, Tensor):
        raise InputError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.ndim != 4 or t.shape[1] != channels:
        raise InputError(f"{name}: expected shape (N, {channels}, H, W), got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise InputError(f"{name}: expected a float tensor in [0, 1], got {t.dtype}")
    if n is not None and t.shape[0] != n:
        raise InputError(f"{name}: has {t.shape[0]} images, expected {n}")
    if size is not None and tuple(t.shape[-2:]) != size:
        raise InputError(f"{name}: images are {tuple(t.shape[-2:])}, expected {size} like the renderings")
    if t.shape[0] == 0:
        raise InputError(f"{name}: is empty")
    if not torch.isfinite(t).all():
        raise InputError(f"{name}: contains NaN or infinite values")
    if t.min() < -RANGE_TOLERANCE or t.max() > 1 + RANGE_TOLERANCE:
        raise InputError(f"{name}: values must lie in [0, 1], got [{t.min():.3g}, {t.max():.3g}]")


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict:
    """The refinement stage's checkpoint at ``path`` (also the release before's format tag)."""
    return run_folder.load_checkpoint(path, "refine", CHECKPOINT_VERSION, map_location, aliases=OLD_FORMATS)


def load_generator(run_dir: str | Path, device: str | torch.device = "cpu") -> UNetGenerator:
    """Load the trained G from a run folder (or a checkpoint file), in eval mode.

    Raises:
        CheckpointError: missing, corrupt or foreign checkpoint.
    """
    path = Path(run_dir)
    if path.is_dir():
        path = path / run_folder.CHECKPOINT
    state = load_checkpoint(path, map_location=device)
    for key in ("config", "generator"):
        if not isinstance(state.get(key), dict):
            raise CheckpointError(f"{path}: incomplete refinement checkpoint: {key!r} is missing or not a dict "
                                  "(a damaged file?)")
    try:
        config = RefineConfig.from_dict(state["config"])
        generator = UNetGenerator(config).to(device)
        generator.load_state_dict(state["generator"])
    except (InputError, KeyError, RuntimeError, TypeError, ValueError, AttributeError) as exc:
        # torch lists the weights that do not fit on several lines: one line here
        detail = " ".join(str(exc).split())
        detail = detail if len(detail) <= 240 else detail[:237] + "..."
        raise CheckpointError(f"{path}: generator cannot be restored ({detail}); the weights do not fit the "
                              "settings saved with them (a damaged file, or one of another release)") from None
    return generator.eval()


@torch.no_grad()
def refine_images(generator: UNetGenerator, rendered: Tensor, batch_size: int = 16) -> Tensor:
    """Apply G to renderings.

    Args:
        generator: a trained :class:`UNetGenerator` (see :func:`load_generator`).
        rendered: (B, 3, H, W) float32 in [0, 1] renderings of the fitted puppet, H and W
            multiples of ``2**depth``.
        batch_size: frames per forward pass (bounds memory).

    Returns:
        (B, 3, H, W) float32 in [0, 1], on the device of ``rendered``.
    """
    check_stack(rendered, "rendered", 3, None, None)
    device = next(generator.parameters()).device
    was_training = generator.training
    generator.eval()
    out = [generator(rendered[i:i + batch_size].to(device).clamp(0, 1)).to(rendered.device)
           for i in range(0, len(rendered), batch_size)]
    generator.train(was_training)
    return torch.cat(out)
