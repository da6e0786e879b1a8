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
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import cv2
import numpy as np

from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import UNREADABLE_IMAGE, ImageTooLarge, open_image

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".gif")

#: a pixel counts as foreground when alpha >= this (0..255), for bounding boxes
ALPHA_THRESHOLD = 128
#: when a frame has no alpha: max channel difference to the background counted as foreground
ESTIMATE_THRESHOLD = 32


class FrameWarning(UserWarning):
    """A file was skipped while loading frames (the message names it)."""


# ---------------------------------------------------------------------------------------------
# the shared transform
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CanvasTransform:
    """Original pixel coordinates -> canvas pixel coordinates: ``p_canvas = scale * p_orig + offset``.

    Attributes:
        scale: uniform scale (canvas pixels per original pixel).
        offset: (ox, oy) in canvas pixels.
        canvas_size: side S of the square canvas.
    """

    scale: float
    offset: tuple[float, float]
    canvas_size: int

    def __post_init__(self) -> None:
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise InputError(f"CanvasTransform: scale must be a positive number, got {self.scale}")
        if int(self.canvas_size) < 1:
            raise InputError(f"CanvasTransform: canvas_size must be >= 1, got {self.canvas_size}")

    def to_canvas(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) original pixel coordinates -> (N, 2) float64 canvas pixel coordinates."""
        p = np.asarray(points, dtype=np.float64)
        return p * self.scale + np.asarray(self.offset, dtype=np.float64)

    def to_original(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) canvas pixel coordinates -> (N, 2) float64 original pixel coordinates."""
        p = np.asarray(points, dtype=np.float64)
        return (p - np.asarray(self.offset, dtype=np.float64)) / self.scale

    def matrix(self) -> np.ndarray:
        """(2, 3) float64 affine matrix of :meth:`to_canvas` (continuous pixel coordinates)."""
        s = self.scale
        return np.array([[s, 0.0, self.offset[0]], [0.0, s, self.offset[1]]])

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "offset": [float(self.offset[0]), float(self.offset[1])],
                "canvas_size": int(self.canvas_size)}

    @classmethod
    def from_dict(cls, d: dict) -> "CanvasTransform":
        try:
            return cls(scale=float(d["scale"]), offset=(float(d["offset"][0]), float(d["offset"][1])),
                       canvas_size=int(d["canvas_size"]))
        except (KeyError, TypeError, IndexError, ValueError) as exc:
            raise InputError(f"not a canvas transform: {d!r} ({exc})") from None

    def apply_image(self, image: np.ndarray) -> np.ndarray:
        """Warp an image given in original pixel coordinates onto the canvas.

        Args:
            image: (H, W, 4) uint8 RGBA, or (H, W, 3) / (H, W) uint8 (taken as opaque).

        Returns:
            (S, S, 4) uint8 RGBA, straight (not premultiplied) alpha; outside the image is
            transparent. Interpolation is bilinear on premultiplied colour, with area
            pre-filtering when shrinking by more than 2x, so edges do not fringe or alias.
        """
        rgba = _as_rgba(image)
        premult = _warp_premultiplied(rgba, self)  # (S, S, 4) float32, premultiplied, [0, 1]
        return _unpremultiply(premult)


def fit_transform(boxes_or_sizes: np.ndarray | Sequence, canvas_size: int, margin: float = 0.05) -> CanvasTransform:
    """The one transform that fits every frame's content into the canvas.

    Args:
        boxes_or_sizes: (N, 2) frame sizes ``(W, H)`` (the full frames are fitted) or
            (N, 4) bounding boxes ``(x0, y0, x1, y1)`` in original pixel coordinates
            (continuous: a box around pixels c0..c1 is ``(c0, ., c1 + 1, .)``).
        canvas_size: side S of the square canvas.
        margin: free border on each side, as a fraction of S (0 <= margin < 0.5).

    Returns:
        the transform that maps the union box, centred, into the canvas less its margins.
    """
    b = np.asarray(boxes_or_sizes, dtype=np.float64)
    if b.ndim != 2 or b.shape[0] == 0 or b.shape[1] not in (2, 4):
        raise InputError(f"fit_transform: expected (N, 2) sizes or (N, 4) boxes, got shape {b.shape}")
    if not 0 <= margin < 0.5:
        raise InputError(f"fit_transform: margin must lie in [0, 0.5), got {margin}")
    if int(canvas_size) < 1:
        raise InputError(f"fit_transform: canvas size must be >= 1, got {canvas_size}")
    if b.shape[1] == 2:
        b = np.concatenate([np.zeros_like(b), b], axis=1)
    x0, y0 = b[:, 0].min(), b[:, 1].min()
    x1, y1 = b[:, 2].max(), b[:, 3].max()
    w, h = x1 - x0, y1 - y0
    if not (w > 0 and h > 0):
        raise InputError(f"fit_transform: the union box ({x0}, {y0}, {x1}, {y1}) is empty")
    S = float(canvas_size)
    scale = S * (1.0 - 2.0 * margin) / max(w, h)
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    return CanvasTransform(scale=float(scale), offset=(float(S / 2 - scale * cx), float(S / 2 - scale * cy)),
                           canvas_size=int(canvas_size))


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


# ---------------------------------------------------------------------------------------------
# sprite sheets
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SheetGrid:
    """How to cut a sprite sheet: by ``rows`` and ``cols``, or by cell size ``(cell_w, cell_h)``."""

    rows: int | None = None
    cols: int | None = None
    cell_w: int | None = None
    cell_h: int | None = None

    def __post_init__(self) -> None:
        by_count = self.rows is not None or self.cols is not None
        by_cell = self.cell_w is not None or self.cell_h is not None
        if by_count == by_cell:
            raise InputError("sprite-sheet grid: give either rows and columns, or a cell size, not both")
        vals = (self.rows, self.cols) if by_count else (self.cell_w, self.cell_h)
        if any(v is None or int(v) < 1 for v in vals):
            raise InputError(f"sprite-sheet grid: values must be positive integers, got {vals}")

    def cells(self, width: int, height: int, sheet: str = "sprite sheet") -> tuple[int, int, int, int]:
        """(rows, cols, cell_w, cell_h) for a sheet of ``width`` x ``height``.

        Raises:
            InputError: the grid does not divide the sheet.
        """
        if self.rows is not None:
            rows, cols = int(self.rows), int(self.cols)
            if width % cols or height % rows:
                raise InputError(
                    f"{sheet}: a grid of {rows} rows x {cols} columns does not divide the {width}x{height} sheet "
                    f"({width} / {cols} = {width / cols:g}, {height} / {rows} = {height / rows:g})")
            return rows, cols, width // cols, height // rows
        cw, ch = int(self.cell_w), int(self.cell_h)
        if width % cw or height % ch:
            raise InputError(
                f"{sheet}: cells of {cw}x{ch} do not divide the {width}x{height} sheet "
                f"({width} / {cw} = {width / cw:g}, {height} / {ch} = {height / ch:g})")
        return height // ch, width // cw, cw, ch


def parse_sheet_grid(value) -> SheetGrid | None:
    """Normalise the ``sheet_grid`` argument.

    Accepts None, a :class:`SheetGrid`, ``(rows, cols)``, an int (square cell size), or the
    strings ``"ROWSxCOLS"`` (e.g. ``"2x4"``) / ``"cell:WxH"`` / ``"cell:N"`` used by the CLI.
    """
    if value is None or isinstance(value, SheetGrid):
        return value
    if isinstance(value, (int, np.integer)):
        return SheetGrid(cell_w=int(value), cell_h=int(value))
    if isinstance(value, str):
        s = value.strip().lower()
        cell = s.startswith("cell:")
        body = s[5:] if cell else s
        m = re.fullmatch(r"(\d+)(?:x(\d+))?", body)
        if not m or (not cell and m.group(2) is None):
            raise InputError(f"sprite-sheet grid {value!r}: expected ROWSxCOLS (e.g. 2x4) or cell:WxH / cell:N")
        a, b = int(m.group(1)), int(m.group(2) or m.group(1))
        return SheetGrid(cell_w=a, cell_h=b) if cell else SheetGrid(rows=a, cols=b)
    try:
        rows, cols = value
    except (TypeError, ValueError):
        raise InputError(f"sprite-sheet grid {value!r}: expected (rows, cols) or a cell size") from None
    return SheetGrid(rows=int(rows), cols=int(cols))


# ---------------------------------------------------------------------------------------------
# reading sources: each yields (name, image (H, W, C) uint8, origin (x, y))
# ---------------------------------------------------------------------------------------------
RawFrame = tuple[str, np.ndarray, tuple[int, int]]


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _read_still(path: Path) -> np.ndarray:
    """One image file as (H, W, 4) RGBA if it has transparency, else (H, W, 3) RGB."""
    with open_image(path) as im:
        im.load()
        has_alpha = im.mode in ("RGBA", "LA", "PA", "La", "RGBa") or (im.mode == "P" and "transparency" in im.info) \
            or (im.mode in ("RGB", "L") and "transparency" in im.info)
        return np.array(im.convert("RGBA" if has_alpha else "RGB"))


def _folder_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")]
    if not files:
        raise InputError(f"{folder}: folder holds no files (expected PNG, JPEG or WebP frames)")
    return sorted(files, key=lambda p: _natural_key(p.name))


def _scan_folder(folder: Path) -> list[Path]:
    """The readable image files of a folder, warning (FrameWarning) about each other file."""
    good = []
    for p in _folder_files(folder):
        try:
            with open_image(p) as im:
                im.verify()
            good.append(p)
        except ImageTooLarge as exc:
            warnings.warn(f"skipped {exc}", FrameWarning, stacklevel=3)
        except (InputError, *UNREADABLE_IMAGE) as exc:
            warnings.warn(f"{p}: skipped, not a readable image ({exc.__class__.__name__})", FrameWarning, stacklevel=3)
    if not good:
        raise InputError(f"{folder}: no readable image among its {len(_folder_files(folder))} file(s)")
    return good


def _iter_folder(files: list[Path]) -> Iterator[RawFrame]:
    for p in files:
        try:
            yield p.name, _read_still(p), (0, 0)
        except UNREADABLE_IMAGE as exc:
            raise InputError(f"{p}: not a readable image ({exc.__class__.__name__}: {exc})") from None


def _iter_video(path: Path) -> Iterator[RawFrame]:
    import imageio.v3 as iio

    plugin = "pillow" if path.suffix.lower() == ".gif" else "FFMPEG"
    kwargs = {"mode": "RGBA"} if plugin == "pillow" else {}
    try:
        for i, frame in enumerate(iio.imiter(path, plugin=plugin, **kwargs)):
            frame = np.asarray(frame)
            if frame.dtype != np.uint8:
                frame = np.clip(frame, 0, 255).astype(np.uint8)
            if frame.ndim == 2:
                frame = np.repeat(frame[..., None], 3, axis=2)
            yield f"{path.name}#{i:04d}", frame, (0, 0)
    except (OSError, RuntimeError, ValueError, IndexError, StopIteration) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        raise InputError(f"{path}: cannot read frames from this video ({first}); "
                         "it may hold no video stream, or be damaged") from None


def _cell_is_empty(cell: np.ndarray) -> bool:
    if cell.shape[2] == 4 and cell[..., 3].max() < ALPHA_THRESHOLD // 4:
        return True
    flat = cell[..., :3].reshape(-1, 3).astype(np.int16)
    return bool((np.abs(flat - flat[0]).max()) <= 2)


def _iter_sheet(path: Path, grid: SheetGrid) -> Iterator[RawFrame]:
    try:
        sheet = _read_still(path)
    except UNREADABLE_IMAGE as exc:
        raise InputError(f"{path}: not a readable image ({exc.__class__.__name__})") from None
    H, W = sheet.shape[:2]
    rows, cols, cw, ch = grid.cells(W, H, str(path))
    for r in range(rows):
        for c in range(cols):
            cell = sheet[r * ch:(r + 1) * ch, c * cw:(c + 1) * cw]
            if not _cell_is_empty(cell):
                yield f"{path.name}[r{r}c{c}]", np.ascontiguousarray(cell), (c * cw, r * ch)


def iter_source_frames(source: str | Path) -> Iterator[RawFrame]:
    """The frames of a folder, video, GIF or image, unscaled and in order, as the loader reads them.

    Yields ``(name, (H, W, C) uint8 frame, ...)`` records (:data:`RawFrame`); used where
    the original frames are needed, e.g. to crop characters in the wild.

    Raises:
        InputError: a missing source or one that cannot be read.
    """
    frames_of, _ = _make_source(Path(source), None)
    yield from frames_of()


def _make_source(source: Path, grid: SheetGrid | None) -> tuple[Callable[[], Iterator[RawFrame]], str]:
    """A re-iterable frame source (frames are streamed twice: bounding boxes, then warping)."""
    if not source.exists():
        raise InputError(f"{source}: no such file or folder")
    if source.is_dir():
        if grid is not None:
            raise InputError(f"{source}: a sprite-sheet grid needs one image file, got a folder")
        files = _scan_folder(source)
        return (lambda: _iter_folder(files)), "folder"
    suffix = source.suffix.lower()
    if grid is not None:
        return (lambda: _iter_sheet(source, grid)), "sprite sheet"
    if suffix in VIDEO_SUFFIXES:
        return (lambda: _iter_video(source)), "video"
    try:
        with open_image(source) as im:
            im.verify()
    except ImageTooLarge:
        raise
    except (InputError, *UNREADABLE_IMAGE):
        raise InputError(f"{source}: not a readable image or video (known video types: "
                         f"{', '.join(VIDEO_SUFFIXES)})") from None
    return (lambda: _iter_folder([source])), "image"


# ---------------------------------------------------------------------------------------------
# per-frame normalisation
# ---------------------------------------------------------------------------------------------
def _alpha_of(frame: np.ndarray, background: np.ndarray) -> tuple[np.ndarray, str]:
    """(H, W) uint8 alpha of a raw frame, and where it came from ("alpha" | "estimated")."""
    if frame.shape[2] == 4 and frame[..., 3].min() < 255:
        return frame[..., 3], "alpha"
    diff = np.abs(frame[..., :3].astype(np.int16) - background.astype(np.int16)).max(axis=2)
    # soft ramp around the threshold so anti-aliased edges keep partial alpha
    a = np.clip((diff - ESTIMATE_THRESHOLD / 2) * (255.0 / ESTIMATE_THRESHOLD), 0, 255)
    return a.astype(np.uint8), "estimated"


def _foreground_box(alpha: np.ndarray) -> tuple[float, float, float, float] | None:
    ys, xs = np.nonzero(alpha >= ALPHA_THRESHOLD)
    if len(xs) == 0:
        return None
    return float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)


def _as_rgba(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise InputError(f"expected a uint8 image, got {a.dtype}")
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise InputError(f"expected an (H, W), (H, W, 3) or (H, W, 4) image, got {a.shape}")
    if a.shape[2] == 3:
        a = np.concatenate([a, np.full(a.shape[:2] + (1,), 255, np.uint8)], axis=2)
    return a


def _index_matrix(scale: float, offset: tuple[float, float]) -> np.ndarray:
    """The continuous-coordinate map p' = s p + o in pixel-index coordinates (for cv2)."""
    t = 0.5 * scale - 0.5
    return np.array([[scale, 0.0, offset[0] + t], [0.0, scale, offset[1] + t]], dtype=np.float64)


def _warp_premultiplied(rgba: np.ndarray, transform: CanvasTransform) -> np.ndarray:
    """(H, W, 4) uint8 RGBA -> (S, S, 4) float32 premultiplied RGBA in [0, 1] on the canvas."""
    img = rgba.astype(np.float32) / 255.0
    img[..., :3] *= img[..., 3:4]
    scale, offset = transform.scale, transform.offset
    # halve exactly (area filter) while shrinking by more than 2x: no aliasing
    while scale < 0.5 and min(img.shape[:2]) >= 2:
        H, W = img.shape[:2]
        img = np.pad(img, ((0, H % 2), (0, W % 2), (0, 0)))
        img = cv2.resize(img, ((W + 1) // 2, (H + 1) // 2), interpolation=cv2.INTER_AREA)
        scale *= 2.0
    S = transform.canvas_size
    M = _index_matrix(scale, offset)
    out = cv2.warpAffine(img, M, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(S, S, 4)


def _unpremultiply(premult: np.ndarray) -> np.ndarray:
    a = premult[..., 3:4]
    rgb = np.where(a > 1e-6, premult[..., :3] / np.maximum(a, 1e-6), 0.0)
    out = np.concatenate([rgb, a], axis=2)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


def _composite(premult: np.ndarray, background: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = premult[..., 3:4]
    rgb = premult[..., :3] + (background.astype(np.float32) / 255.0) * (1.0 - a)
    return (np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8),
            np.clip(np.rint(a[..., 0] * 255.0), 0, 255).astype(np.uint8))


def normalize_frame(frame: np.ndarray, transform: CanvasTransform, background) -> tuple[np.ndarray, np.ndarray, str]:
    """Put one raw frame on the canvas: composite over the background, keep its mask.

    Args:
        frame: (H, W, 3) or (H, W, 4) uint8 frame in original pixels.
        transform: the shared original -> canvas transform.
        background: RGB colour (0..255).

    Returns:
        image (S, S, 3) uint8, mask (S, S) uint8, and ``"alpha"`` or ``"estimated"``
        (where the mask came from).
    """
    bg = _parse_background(background)
    frame = _as_rgba(frame) if frame.ndim == 2 else frame
    alpha, how = _alpha_of(frame, bg)
    if how == "alpha":
        rgba = np.concatenate([frame[..., :3], alpha[..., None]], axis=2)
        image, mask = _composite(_warp_premultiplied(rgba, transform), bg)
    else:
        # the pixels already hold the background: warp them as opaque, the mask separately
        image, _ = _composite(_warp_premultiplied(_as_rgba(frame[..., :3]), transform), bg)
        warped = _warp_premultiplied(_as_rgba(alpha), transform)[..., 0]  # (S, S) in [0, 1]
        mask = np.clip(np.rint(warped * 255.0), 0, 255).astype(np.uint8)
    return image, mask, how


def reference_on_canvas(reference: np.ndarray, transform: CanvasTransform, source_size=None,
                        background=(255, 255, 255)) -> np.ndarray:
    """A puppet's reference frame placed on the canvas like a frame of its footage.

    Args:
        reference: (H, W, 4) uint8 RGBA reference frame.
        transform: the frames' shared original -> canvas transform.
        source_size: (W, H) of the frames; a reference of another size (same aspect ratio) is
            resized to it first.

    Returns:
        (S, S, 3) uint8.
    """
    import cv2

    ref = np.asarray(reference)
    if source_size is not None and (ref.shape[1], ref.shape[0]) != tuple(source_size):
        ref = cv2.resize(ref, tuple(int(v) for v in source_size), interpolation=cv2.INTER_AREA)
    image, _, _ = normalize_frame(ref, transform, background)
    return image


def _parse_background(background) -> np.ndarray:
    try:
        bg = np.asarray([int(v) for v in background], dtype=np.int64)
    except (TypeError, ValueError):
        raise InputError(f"background colour {background!r}: expected three integers 0..255") from None
    if bg.shape != (3,) or bg.min() < 0 or bg.max() > 255:
        raise InputError(f"background colour {background!r}: expected three integers 0..255")
    return bg.astype(np.uint8)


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
    frames_of, kind = _make_source(source, grid)

    def stream():
        for i, item in enumerate(frames_of()):
            if max_frames is not None and i >= max_frames:
                return
            yield item

    # pass 1: sizes and foreground boxes
    names, sizes, origins, mask_sources, boxes = [], [], [], [], []
    for name, frame, origin in stream():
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
