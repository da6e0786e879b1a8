"""Files a user can use: PNG sequences with alpha, GIF, MP4, sprite sheets (+ JSON), contact sheets.

Frames come in as numpy ``(T, H, W, 4)`` uint8 RGBA with straight (not premultiplied) alpha,
or ``(T, H, W, 3)`` RGB; :func:`straight_rgba` turns the renderer's premultiplied output
into that.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from neuralpuppet.errors import InputError
from neuralpuppet.utils.images import over_background
from neuralpuppet.utils.io import atomic_path, write_image, write_json

LOOPS = ("repeat", "pingpong", "none")


def straight_rgba(rgba: torch.Tensor) -> np.ndarray:
    """Premultiplied (B, 4, H, W) float in [0, 1] (``renderer(..., background=None).rgba``) -> (B, H, W, 4) uint8 straight alpha."""
    a = rgba[:, 3:].clamp(0, 1)
    rgb = torch.where(a > 0, rgba[:, :3] / a.clamp(min=1e-6), torch.zeros_like(rgba[:, :3])).clamp(0, 1)
    out = torch.cat([rgb, a], 1).detach().permute(0, 2, 3, 1).cpu().numpy()
    return (out * 255 + 0.5).astype(np.uint8)


def flatten(frames: np.ndarray, background=(255, 255, 255)) -> np.ndarray:
    """(T, H, W, 4) straight RGBA -> (T, H, W, 3) RGB over ``background`` (RGB passes through)."""
    f = _check(frames)
    if f.shape[-1] == 3:
        return f
    return over_background(f, background)


def _check(frames) -> np.ndarray:
    f = np.asarray(frames)
    if f.dtype != np.uint8 or f.ndim != 4 or f.shape[-1] not in (3, 4) or len(f) == 0:
        raise InputError(f"frames must be (T, H, W, 3|4) uint8 with T >= 1, got {f.shape} {f.dtype}")
    return f


def loop_order(n: int, loop: str) -> list[int]:
    """Frame indices played for a loop mode: "repeat"/"none" 0..n-1, "pingpong" 0..n-1..1."""
    if loop not in LOOPS:
        raise InputError(f"loop must be one of {', '.join(LOOPS)}, got {loop!r}")
    order = list(range(n))
    if loop == "pingpong" and n > 2:
        order += list(range(n - 2, 0, -1))
    return order


def write_png_sequence(folder, frames: np.ndarray, prefix: str = "frame_") -> list[Path]:
    """Write ``folder/frame_0000.png`` ... (RGBA keeps its alpha channel). Returns the paths."""
    f = _check(frames)
    folder = Path(folder)
    return [write_image(folder / f"{prefix}{i:04d}.png", im) for i, im in enumerate(f)]


def write_gif(path, frames: np.ndarray, fps: float = 12.0, loop: str = "repeat", background=(255, 255, 255)) -> Path:
    """Animated GIF. GIF has 1-bit transparency only, so RGBA is flattened over ``background``.

    ``loop``: "repeat" plays forward forever, "pingpong" forward then backward forever,
    "none" plays once.
    """
    import imageio.v3 as iio

    f = flatten(frames, background)[loop_order(len(frames), loop)]
    if not fps > 0:
        raise InputError(f"fps must be positive, got {fps}")
    kw = {"duration": int(round(1000.0 / fps))}
    if loop != "none":
        kw["loop"] = 0
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, f, extension=".gif", **kw)
    return Path(path)


def ffmpeg_available() -> bool:
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
        return True
    except Exception:  # noqa: BLE001 (missing package or binary: both mean no MP4)
        return False


def write_mp4(path, frames: np.ndarray, fps: float = 12.0, loop: str = "repeat", repeats: int = 1,
              background=(255, 255, 255)) -> Path:
    """H.264 MP4 (libx264, yuv420p, which most players need). No alpha: flattened over ``background``.

    yuv420p needs even sizes, so odd frames are padded by one pixel of background. A video
    does not loop by itself: "pingpong" writes forward and backward, and ``repeats`` copies.

    Raises:
        InputError: ffmpeg (the imageio-ffmpeg package) is not available.
    """
    if not ffmpeg_available():
        raise InputError("MP4 needs ffmpeg: pip install imageio-ffmpeg (or choose --format png,gif,sheet)")
    import imageio.v2 as iio2

    f = flatten(frames, background)[loop_order(len(frames), loop) * max(1, int(repeats))]
    T, H, W, _ = f.shape
    ph, pw = H % 2, W % 2
    if ph or pw:
        f = np.pad(f, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="constant")
        f[:, H:, :] = np.asarray(background, np.uint8)
        f[:, :, W:] = np.asarray(background, np.uint8)
    with atomic_path(path) as tmp:
        w = iio2.get_writer(str(tmp), format="FFMPEG", mode="I", fps=float(fps), codec="libx264",
                            pixelformat="yuv420p", macro_block_size=2, output_params=["-movflags", "+faststart"])
        try:
            for im in f:
                w.append_data(im)
        finally:
            w.close()
    return Path(path)


def write_sprite_sheet(path, frames: np.ndarray, columns: int | None = None, fps: float = 12.0,
                       loop: str = "repeat") -> tuple[Path, Path]:
    """A grid of frames (row-major, RGBA kept) and a JSON beside it (same name, ``.json``).

    The JSON is TexturePacker's "JSON Array" layout, which Phaser, PixiJS, Godot importers
    and Aseprite-style tools read: ``frames[i].frame = {x, y, w, h}``, ``duration`` in ms,
    and ``meta`` with the image name and size; plus ``meta.cell``, ``columns``, ``rows``,
    ``count``, ``fps`` and ``loop`` for simple grid loaders.

    Returns:
        (png path, json path).
    """
    f = _check(frames)
    T, H, W, C = f.shape
    cols = int(columns) if columns else int(math.ceil(math.sqrt(T)))
    cols = max(1, min(cols, T))
    rows = int(math.ceil(T / cols))
    sheet = np.zeros((rows * H, cols * W, C), np.uint8)
    entries = []
    ms = int(round(1000.0 / fps)) if fps > 0 else 0
    for i, im in enumerate(f):
        r, c = divmod(i, cols)
        sheet[r * H:(r + 1) * H, c * W:(c + 1) * W] = im
        entries.append({"filename": f"frame_{i:04d}", "frame": {"x": c * W, "y": r * H, "w": W, "h": H},
                        "rotated": False, "trimmed": False,
                        "spriteSourceSize": {"x": 0, "y": 0, "w": W, "h": H}, "sourceSize": {"w": W, "h": H},
                        "duration": ms})
    path = Path(path)
    write_image(path, sheet)
    meta = {"app": "neuralpuppet", "image": path.name, "format": "RGBA8888" if C == 4 else "RGB888",
            "size": {"w": cols * W, "h": rows * H}, "scale": "1", "cell": {"w": W, "h": H},
            "columns": cols, "rows": rows, "count": T, "fps": fps, "loop": loop,
            "frameTags": [{"name": "animation", "from": 0, "to": T - 1,
                           "direction": "pingpong" if loop == "pingpong" else "forward"}]}
    js = write_json(path.with_suffix(".json"), {"frames": entries, "meta": meta})
    return path, js
