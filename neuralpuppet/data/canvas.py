"""The training canvas: the one transform that fits every frame of a character into the square
canvas (:class:`CanvasTransform`, :func:`fit_transform`), and the per-frame normalisation under
it (alpha or an estimated mask, the warp of premultiplied colour, the composite over the
background). Coordinates follow docs/CONVENTIONS.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from neuralpuppet.data.readers import ALPHA_THRESHOLD
from neuralpuppet.errors import InputError
from neuralpuppet.utils.images import cv2_affine, premultiply, unpremultiply

#: when a frame has no alpha: max channel difference to the background counted as foreground
ESTIMATE_THRESHOLD = 32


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

    def inverse_matrix(self) -> np.ndarray:
        """(2, 3) float64 affine matrix of :meth:`to_original` (continuous pixel coordinates)."""
        s, (ox, oy) = self.scale, self.offset
        return np.array([[1.0 / s, 0.0, -ox / s], [0.0, 1.0 / s, -oy / s]])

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
        return unpremultiply(premult)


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


def _warp_premultiplied(rgba: np.ndarray, transform: CanvasTransform) -> np.ndarray:
    """(H, W, 4) uint8 RGBA -> (S, S, 4) float32 premultiplied RGBA in [0, 1] on the canvas."""
    img = premultiply(rgba)
    scale, offset = transform.scale, transform.offset
    # halve exactly (area filter) while shrinking by more than 2x: no aliasing
    while scale < 0.5 and min(img.shape[:2]) >= 2:
        H, W = img.shape[:2]
        img = np.pad(img, ((0, H % 2), (0, W % 2), (0, 0)))
        img = cv2.resize(img, ((W + 1) // 2, (H + 1) // 2), interpolation=cv2.INTER_AREA)
        scale *= 2.0
    S = transform.canvas_size
    M = cv2_affine(np.array([[scale, 0.0, offset[0]], [0.0, scale, offset[1]]]))
    out = cv2.warpAffine(img, M, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(S, S, 4)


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
