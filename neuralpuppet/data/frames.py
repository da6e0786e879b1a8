"""Loading and normalising the frames of a character.

Frames come from a folder of images (PNG, JPEG, WebP; RGBA, RGB, palette or greyscale), a
video or animated GIF (through imageio and its ffmpeg plugin), or a sprite sheet cut along a
grid. Every later stage sees them the same way (:class:`FrameSet`):

- each frame is composited over one background colour, and its alpha is kept as the
  foreground mask. A frame without a usable alpha channel (RGB, greyscale, JPEG, video, or an
  alpha channel that is fully opaque) gets a mask *estimated* from its difference to the
  background colour; ``FrameSet.mask_sources`` says which frames that was done for.
- all frames are fitted into the square training canvas by ONE shared transform
  (:class:`CanvasTransform`), so the character keeps its scale across frames. The transform
  fits the union bounding box of the character over all frames (plus a margin); frames of
  different sizes share their top-left corner as origin. It is stored, so results map back
  to the original pixels (``transform.to_original``), and it can be applied to any other
  image in the same original coordinates, e.g. the puppet's reference frame
  (``transform.apply_image``).

Coordinates follow docs/CONVENTIONS.md: ``(x, y)``, the centre of pixel (row r, col c) at
``(c + 0.5, r + 0.5)``, both in the original frames and in the canvas.

The readers of the sources are :mod:`neuralpuppet.data.readers`, the canvas transform and the
per-frame normalisation :mod:`neuralpuppet.data.canvas`; this module puts them together
(:func:`load_frames`) and re-exports what callers use.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuralpuppet.data.canvas import (ALPHA_THRESHOLD, ESTIMATE_THRESHOLD, CanvasTransform,  # noqa: F401
                                      _alpha_of, _foreground_box, _parse_background, _warp_premultiplied,
                                      fit_transform, normalize_frame, reference_on_canvas)
from neuralpuppet.data.readers import (MAX_FRAMES, MAX_SOURCE_PIXELS, VIDEO_SUFFIXES, FrameWarning,  # noqa: F401
                                       RawFrame, SheetGrid, SourceTooLarge, _make_source, iter_source_frames,
                                       parse_sheet_grid)
from neuralpuppet.errors import InputError

#: the most canvas pixels a frame set holds, frames x S x S: 2048 frames of 256 x 256, 512 of
#: 512 x 512. The images and masks take 4 bytes a pixel (512 MB here), their float32 tensors 16.
MAX_CANVAS_PIXELS = 2 ** 27


# ---------------------------------------------------------------------------------------------
# the frame set
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameSet:
    """Normalised frames of one character.

    Attributes:
        images: (N, S, S, 3) uint8, composited over ``background``.
        masks: (N, S, S) uint8 foreground alpha (255 = character), from the frame's alpha, or
            estimated from the difference to the background colour (see ``mask_sources``).
        names: (N,) source file names, ``video.mp4#0012`` frame indices, or
            ``sheet.png[r1c2]`` sprite-sheet cells.
        transform: the shared original -> canvas transform.
        source_sizes: (N,) ``(W, H)`` of each original frame (of the cell, for a sheet).
        origins: (N,) ``(x, y)`` of the frame's top-left corner inside its source file:
            (0, 0) except for sprite-sheet cells. ``transform.to_original`` gives coordinates
            inside the frame; add the origin for coordinates in the sheet.
        mask_sources: (N,) ``"alpha"`` or ``"estimated"``.
        background: the RGB background colour the frames were composited over.
    """

    images: np.ndarray
    masks: np.ndarray
    names: tuple[str, ...]
    transform: CanvasTransform
    source_sizes: tuple[tuple[int, int], ...]
    origins: tuple[tuple[int, int], ...] = ()
    mask_sources: tuple[str, ...] = ()
    background: tuple[int, int, int] = (255, 255, 255)

    def __post_init__(self) -> None:
        N = len(self.names)
        S = self.transform.canvas_size
        if self.images.shape != (N, S, S, 3) or self.images.dtype != np.uint8:
            raise InputError(f"FrameSet: images must be ({N}, {S}, {S}, 3) uint8, got {self.images.shape} {self.images.dtype}")
        if self.masks.shape != (N, S, S) or self.masks.dtype != np.uint8:
            raise InputError(f"FrameSet: masks must be ({N}, {S}, {S}) uint8, got {self.masks.shape} {self.masks.dtype}")
        if len(self.source_sizes) != N:
            raise InputError(f"FrameSet: {len(self.source_sizes)} source sizes for {N} frames")

    def __len__(self) -> int:
        return len(self.names)

    @property
    def canvas_size(self) -> int:
        return self.transform.canvas_size

    def summary(self) -> dict:
        """Counts and sizes, JSON-serialisable (for the CLI and manifests)."""
        sizes = sorted({tuple(s) for s in self.source_sizes})
        n_est = sum(1 for m in self.mask_sources if m == "estimated")
        return {
            "frames": len(self),
            "canvas_size": self.canvas_size,
            "source_sizes": [list(s) for s in sizes],
            "masks_from_alpha": len(self) - n_est if self.mask_sources else len(self),
            "masks_estimated": n_est,
            "transform": self.transform.to_dict(),
        }


def to_tensor(frameset: FrameSet, device="cpu"):
    """The frames as torch tensors.

    Returns:
        images: (N, 3, S, S) float32 in [0, 1].
        masks: (N, 1, S, S) float32 in [0, 1].
    """
    import torch

    images = torch.from_numpy(np.ascontiguousarray(frameset.images)).to(device)
    images = images.permute(0, 3, 1, 2).float().div_(255.0)
    masks = torch.from_numpy(np.ascontiguousarray(frameset.masks)).to(device)
    masks = masks[:, None].float().div_(255.0)
    return images.contiguous(), masks.contiguous()


def load_frames(
    source: str | Path,
    canvas_size: int = 128,
    background=(255, 255, 255),
    sheet_grid=None,
    margin: float = 0.05,
    fit: str = "content",
    max_frames: int | None = None,
    transform: CanvasTransform | None = None,
) -> FrameSet:
    """Load and normalise the frames of a character.

    Args:
        source: a folder of images, a video / animated GIF, or a sprite sheet (with
            ``sheet_grid``), or a single image (one frame).
        canvas_size: side S of the square training canvas.
        background: RGB colour the frames are composited over (and, for frames without
            alpha, the colour whose difference gives the estimated mask).
        sheet_grid: None, ``(rows, cols)``, a square cell size (int), a :class:`SheetGrid`,
            or ``"2x4"`` / ``"cell:64x48"``: cut ``source`` as a sprite sheet, skipping
            empty cells (fully transparent or of one colour).
        margin: free border of the canvas on each side, fraction of S.
        fit: ``"content"`` fits the union bounding box of the character over all frames;
            ``"frame"`` fits the union of the full frames.
        max_frames: keep only the first frames (videos can be long).
        transform: use this canvas transform instead of fitting one (e.g. a trained run's,
            so new frames of the same footage land where the training frames did).

    Returns:
        the :class:`FrameSet`.

    Raises:
        InputError: missing source, empty folder, no readable image, a video without frames,
            a grid that does not divide the sheet, bad arguments. Non-image files in a folder
            are skipped with a :class:`FrameWarning` naming each one.
        SourceTooLarge: more than :data:`MAX_FRAMES` frames, :data:`MAX_SOURCE_PIXELS`
            decoded pixels (refused from the headers before decoding where they tell: image
            sizes, a sheet's grid, a video's size and duration) or :data:`MAX_CANVAS_PIXELS`
            canvas pixels; ``max_frames`` counts, only the frames read are.
    """
    source = Path(source)
    if int(canvas_size) < 8:
        raise InputError(f"canvas size must be at least 8 pixels, got {canvas_size}")
    if fit not in ("content", "frame"):
        raise InputError(f"fit must be 'content' or 'frame', got {fit!r}")
    if max_frames is not None and max_frames < 1:
        raise InputError(f"max_frames must be >= 1, got {max_frames}")
    bg = _parse_background(background)
    grid = parse_sheet_grid(sheet_grid)
    S = int(canvas_size)

    def check_canvas(n: int) -> None:
        if n * S * S > MAX_CANVAS_PIXELS:
            raise SourceTooLarge(f"{source}: {n} frame(s) on a {S} x {S} canvas take {n * S * S * 4 / 1e6:.0f} MB, "
                                 f"more than the {MAX_CANVAS_PIXELS * 4 / 1e6:.0f} MB this tool holds; use a smaller "
                                 "canvas or fewer frames (--max-frames)")

    check_canvas(1)
    stream, kind = _make_source(source, grid, max_frames)

    # pass 1: sizes and foreground boxes
    names, sizes, origins, mask_sources, boxes = [], [], [], [], []
    for name, frame, origin in stream():
        check_canvas(len(names) + 1)
        alpha, how = _alpha_of(frame, bg)
        names.append(name)
        sizes.append((int(frame.shape[1]), int(frame.shape[0])))
        origins.append(origin)
        mask_sources.append(how)
        boxes.append(_foreground_box(alpha))
    if not names:
        what = {"video": "video yields no frames", "sprite sheet": "sprite sheet has only empty cells"}.get(kind, "no frames")
        raise InputError(f"{source}: {what}")
    content = [b for b in boxes if b is not None]
    if transform is not None:
        if int(transform.canvas_size) != int(canvas_size):
            raise InputError(f"the given transform is for a {transform.canvas_size} canvas, not {canvas_size}")
    elif fit == "content" and content:
        transform = fit_transform(np.asarray(content), canvas_size, margin)
    else:
        transform = fit_transform(np.asarray(sizes), canvas_size, margin)

    # pass 2: warp every frame with the shared transform
    S = transform.canvas_size
    images = np.empty((len(names), S, S, 3), np.uint8)
    masks = np.empty((len(names), S, S), np.uint8)
    for i, (name, frame, _) in enumerate(stream()):
        if i >= len(names) or name != names[i]:
            raise InputError(f"{source}: changed while it was being read")
        images[i], masks[i], _ = normalize_frame(frame, transform, bg)
    return FrameSet(images=images, masks=masks, names=tuple(names), transform=transform,
                    source_sizes=tuple(sizes), origins=tuple(origins), mask_sources=tuple(mask_sources),
                    background=tuple(int(v) for v in bg))
