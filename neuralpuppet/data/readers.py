"""Reading a character's frames as they are stored: a folder of images (natural order, unreadable
files skipped with a :class:`FrameWarning`), a video or animated GIF, or a sprite sheet cut
along a grid (empty cells skipped). Each source yields ``(name, (H, W, C) uint8 frame, origin)``
records (:data:`RawFrame`), unscaled; :mod:`neuralpuppet.data.frames` normalises them.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import UNREADABLE_IMAGE, ImageTooLarge, check_image_size, open_image

#: a pixel counts as foreground when alpha >= this (0..255)
ALPHA_THRESHOLD = 128
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".gif")

#: the most frames read from one source. A 12 KB video or a 200 KB sprite sheet cut into 2 x 2
#: cells can hold tens of thousands; 2048 is over a minute of footage at 30 frames per second.
MAX_FRAMES = 2048
#: the most pixels decoded from one source, summed over the frames read: 256 frames of
#: 1024 x 1024, 1024 of 512 x 512. Frames are streamed, but a caller that keeps the decoded
#: frames (3 or 4 bytes a pixel) then holds at most about 1 GB.
MAX_SOURCE_PIXELS = 2 ** 28


class FrameWarning(UserWarning):
    """A file was skipped while loading frames (the message, one line, starts with its path)."""


class SourceTooLarge(InputError):
    """A frames source over :data:`MAX_FRAMES` frames or :data:`MAX_SOURCE_PIXELS` decoded pixels."""


def check_source_budget(source, count: int, pixels: int, frame: str = "") -> None:
    """Refuse a source of ``count`` frames holding ``pixels`` decoded pixels in all, before
    (from its header) or while it is decoded.

    Raises:
        SourceTooLarge: over :data:`MAX_FRAMES` or :data:`MAX_SOURCE_PIXELS`.
    """
    if count > MAX_FRAMES:
        raise SourceTooLarge(f"{source}: {count} frames{frame}, more than the {MAX_FRAMES} frames this tool reads "
                             "from one source; keep fewer (--max-frames) or split the footage")
    if pixels > MAX_SOURCE_PIXELS:
        raise SourceTooLarge(f"{source}: {count} frames{frame} decode to {pixels / 1e6:.0f} megapixels, more than "
                             f"the {MAX_SOURCE_PIXELS / 1e6:.0f} megapixels this tool decodes from one source; "
                             "keep fewer frames (--max-frames) or scale them down")


def _skip_warning(path: Path, reason: str) -> None:
    """Warn (:class:`FrameWarning`) that ``path`` was skipped, in one line that starts with the path."""
    reason = " ".join(str(reason).split())
    if reason.startswith(f"{path}: "):
        reason = reason[len(f"{path}: "):]
    warnings.warn(f"{path}: skipped, {reason}", FrameWarning, stacklevel=4)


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


def _scan_folder(folder: Path) -> tuple[list[Path], list[int]]:
    """The readable image files of a folder and their sizes in pixels (from their headers),
    warning (FrameWarning) about each other file."""
    good, pixels = [], []
    for p in _folder_files(folder):
        try:
            with open_image(p) as im:
                size = im.size
                im.verify()
            good.append(p)
            pixels.append(int(size[0]) * int(size[1]))
        except ImageTooLarge as exc:
            _skip_warning(p, str(exc))
        except (InputError, *UNREADABLE_IMAGE) as exc:
            _skip_warning(p, f"not a readable image ({exc.__class__.__name__})")
    if not good:
        raise InputError(f"{folder}: no readable image among its {len(_folder_files(folder))} file(s)")
    return good, pixels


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


def _video_header(path: Path) -> tuple[int, int, int] | None:
    """(frames, width, height) of a video or GIF as its header tells (frames estimated from the
    duration and frame rate for a video), or None where it does not; nothing is decoded."""
    try:
        if path.suffix.lower() == ".gif":
            with open_image(path) as im:
                W, H = im.size
                return int(getattr(im, "n_frames", 1)), int(W), int(H)
        import imageio.v3 as iio

        meta = iio.immeta(path, plugin="FFMPEG")
        W, H = (int(v) for v in meta["size"])
        n = float(meta.get("fps") or 0) * float(meta.get("duration") or 0)
        return (int(round(n)) if np.isfinite(n) and n > 0 else 1), W, H
    except ImageTooLarge:
        raise
    except Exception:  # a damaged file: the reader says so when it gets there
        return None


def _budgeted(source: Path, frames_of: Callable[[], Iterator[RawFrame]],
              max_frames: int | None) -> Callable[[], Iterator[RawFrame]]:
    """``frames_of`` cut at ``max_frames`` and refused (:func:`check_source_budget`) as soon as
    the frames decoded pass the budget, for sources whose header did not tell."""
    def frames() -> Iterator[RawFrame]:
        count = pixels = 0
        it = frames_of()
        try:
            for name, frame, origin in it:
                if max_frames is not None and count >= max_frames:
                    return
                count += 1
                pixels += int(frame.shape[0]) * int(frame.shape[1])
                check_source_budget(source, count, pixels)
                yield name, frame, origin
        finally:
            close = getattr(it, "close", None)  # a generator: let it close its file now
            if close is not None:
                close()
    return frames


def _make_source(source: Path, grid: SheetGrid | None,
                 max_frames: int | None = None) -> tuple[Callable[[], Iterator[RawFrame]], str]:
    """A re-iterable frame source (frames are streamed twice: bounding boxes, then warping),
    of at most ``max_frames`` frames.

    Raises:
        SourceTooLarge: more than :data:`MAX_FRAMES` frames or :data:`MAX_SOURCE_PIXELS`
            decoded pixels: refused from the header before anything is decoded where the
            header tells (image sizes, a sheet's cells, a video's size and duration), else as
            soon as the frames decoded pass the limit.
    """
    if not source.exists():
        raise InputError(f"{source}: no such file or folder")

    def first(n: int) -> int:  # the frames that will be read
        return n if max_frames is None else min(n, int(max_frames))

    if source.is_dir():
        if grid is not None:
            raise InputError(f"{source}: a sprite-sheet grid needs one image file, got a folder")
        files, pixels = _scan_folder(source)
        n = first(len(files))
        files = files[:n]
        check_source_budget(source, n, sum(pixels[:n]))
        return _budgeted(source, lambda: _iter_folder(files), max_frames), "folder"
    suffix = source.suffix.lower()
    if grid is not None:
        try:
            with open_image(source) as im:
                W, H = im.size
        except ImageTooLarge:
            raise
        except (InputError, *UNREADABLE_IMAGE) as exc:
            raise InputError(f"{source}: not a readable image ({exc.__class__.__name__})") from None
        rows, cols, cw, ch = grid.cells(W, H, str(source))
        n = first(rows * cols)
        check_source_budget(source, n, n * cw * ch, f" (a {rows} x {cols} grid of {cw} x {ch} cells)")
        return _budgeted(source, lambda: _iter_sheet(source, grid), max_frames), "sprite sheet"
    if suffix in VIDEO_SUFFIXES:
        head = _video_header(source)
        if head is not None:
            n, W, H = head
            check_image_size(f"{source}: frame", W, H)
            n = first(n)
            check_source_budget(source, n, n * W * H, f" of {W} x {H}")
        return _budgeted(source, lambda: _iter_video(source), max_frames), "video"
    try:
        with open_image(source) as im:
            im.verify()
    except ImageTooLarge:
        raise
    except (InputError, *UNREADABLE_IMAGE):
        raise InputError(f"{source}: not a readable image or video (known video types: "
                         f"{', '.join(VIDEO_SUFFIXES)})") from None
    return (lambda: _iter_folder([source])), "image"
