"""Loading a user's image onto a trained run's canvas, and mapping its pixel coordinates.

An image with the training frames' size is taken to be from the same footage and put on
the canvas with the run's own transform (as ``neuralpuppet fit`` does), so a point in its
pixels lands where the character's training frames put it; another size is fitted into the
canvas on its own.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from neuralpuppet.data.frames import CanvasTransform
from neuralpuppet.errors import InputError

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel


@dataclass(frozen=True)
class RunImage:
    """An image on a run's canvas.

    Attributes:
        path: the file.
        image: (1, 3, S, S) float32 in [0, 1] over the run's background.
        mask: (1, 1, S, S) float32 foreground.
        transform: its original -> canvas transform.
        size: (W, H) of the original image.
        same_footage: True when it had the training frames' size (the run's transform was used).
    """

    path: Path
    image: torch.Tensor
    mask: torch.Tensor
    transform: CanvasTransform
    size: tuple[int, int]
    same_footage: bool

    def to_canvas(self, points_px, what: str = "point") -> np.ndarray:
        """(N, 2) points in the image's own pixels -> canvas pixels.

        Raises:
            InputError: a point lies outside the image (``what`` names it in the message).
        """
        p = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        W, H = self.size
        for i, (x, y) in enumerate(p):
            if not (0 <= x <= W and 0 <= y <= H):
                raise InputError(f"{what} {i + 1} ({x:g}, {y:g}) is outside {self.path.name} ({W} x {H} pixels)")
        return self.transform.to_canvas(p)

    def to_original(self, points_canvas_px) -> np.ndarray:
        return self.transform.to_original(np.asarray(points_canvas_px, dtype=np.float64).reshape(-1, 2))


#: the smallest image side fitted, pixels: a smaller image (a stray 1 x 1 pixel) holds no character
MIN_FIT_SIDE = 8


def check_something_to_fit(path, frames) -> None:
    """Refuse an image (a one-frame :class:`~neuralpuppet.data.frames.FrameSet` read from
    ``path``) that holds nothing to fit.

    Raises:
        InputError: a side under :data:`MIN_FIT_SIDE` pixels, or no foreground on the canvas
            (every pixel transparent or of the background colour).
    """
    W, H = (int(v) for v in frames.source_sizes[0])
    if min(W, H) < MIN_FIT_SIDE:
        raise InputError(f"{path}: nothing to fit: the image is {W} x {H} pixels (at least "
                         f"{MIN_FIT_SIDE} x {MIN_FIT_SIDE})")
    if not np.asarray(frames.masks[0]).any():
        bg = ",".join(str(int(c)) for c in frames.background)
        raise InputError(f"{path}: nothing to fit: no foreground (every pixel is transparent or of the "
                         f"run's background colour {bg})")


def load_run_image(model: DeformationModel, path) -> RunImage:
    """Load one image file onto ``model``'s canvas (see the module doc).

    Raises:
        InputError: not an image, or nothing to fit in it (:func:`check_something_to_fit`).
    """
    from neuralpuppet.data.frames import FrameWarning, load_frames, to_tensor

    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected an image file")
    S = model.canvas_size
    bg255 = tuple(int(round(c * 255)) for c in model.background)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FrameWarning)
        probe = load_frames(path, canvas_size=S, background=bg255)
        size = tuple(int(v) for v in probe.source_sizes[0])
        same = size == tuple(model.source_size or model.puppet.image_size)
        frames = load_frames(path, canvas_size=S, background=bg255, transform=model.transform) if same else probe
    check_something_to_fit(path, frames)
    x, m = to_tensor(frames, device=model.device)
    return RunImage(path, x[:1], m[:1], frames.transform, size, same)


def upscale_factor(S: int, min_size: int = 384) -> int:
    """Whole factor that brings an S-pixel canvas to at least ``min_size`` pixels (legible pictures)."""
    return max(1, -(-min_size // S))
