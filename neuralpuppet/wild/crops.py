"""Tracked crops of characters in the wild (paper section 4.4).

Real footage shows the character small, somewhere in a busy frame, moving around. Every frame
is cropped around a per-frame bounding box and resized to the square training canvas; the
crop's transform (a :class:`~neuralpuppet.data.frames.CanvasTransform`, one per frame) is
kept, so fitted vertices and renderings map back into the original frame.

Boxes are ``(x, y, w, h)`` in original pixel coordinates, continuous (docs/CONVENTIONS.md):
``(x, y)`` the top-left corner, a box around pixels c0..c1 has ``w = c1 + 1 - c0``. They come
from a file (:func:`read_boxes`) or from tracking a box drawn on the first frame with an
OpenCV tracker (:func:`track_boxes`).

By default every crop uses ONE scale, that of the largest box (``same_scale=True``), centred
on each frame's box: the character keeps its size in the canvas, which the area loss of
Eq. 11 assumes (a box that shrinks would otherwise enlarge the character).
"""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from neuralpuppet.data.frames import CanvasTransform
from neuralpuppet.errors import InputError
from neuralpuppet.utils.images import cv2_affine

TRACKERS = ("csrt", "mil", "kcf")
ON_LOST = ("stop", "last")


class TrackingLostError(InputError):
    """The tracker lost the character (the message names the frame)."""


class TrackingWarning(UserWarning):
    """Frames where a lost track was continued with the last good box (the message lists them)."""


# ---------------------------------------------------------------------------------------------
# boxes
# ---------------------------------------------------------------------------------------------
def parse_box(text: str, what: str = "--track") -> np.ndarray:
    """``"X,Y,W,H"`` -> (4,) float64 box. Raises InputError on anything else."""
    parts = [p for p in re.split(r"[,\s]+", str(text).strip()) if p]
    try:
        box = np.asarray([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        box = np.zeros(0)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise InputError(f"{what} {text!r}: expected four numbers X,Y,W,H (top-left corner, width, height in pixels)")
    if box[2] <= 0 or box[3] <= 0:
        raise InputError(f"{what} {text!r}: width and height must be positive")
    return box


def read_boxes(path: str | Path) -> np.ndarray:
    """Read per-frame boxes, (N, 4) float64 ``(x, y, w, h)``.

    Formats: JSON (a list of ``[x, y, w, h]``, or ``{"boxes": [...]}``), or text / CSV with
    one box per line, ``x,y,w,h`` or ``x y w h``; blank lines, ``#`` comments and a header
    line (one without numbers, e.g. ``x,y,w,h``) are skipped. Line ``i`` (after skipping) is
    frame ``i`` in the frames' order.

    Raises:
        InputError: missing or unreadable file, a line that is not four numbers (named by its
            line number), non-positive width or height, no boxes.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: boxes file not found")
    text = path.read_text(errors="replace")
    rows: list[tuple[str, list]] = []
    if path.suffix.lower() == ".json" or text.lstrip().startswith(("[", "{")):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc})") from None
        items = doc.get("boxes") if isinstance(doc, dict) else doc
        if not isinstance(items, list):
            raise InputError(f"{path}: expected a list of [x, y, w, h] boxes or {{\"boxes\": [...]}}")
        rows = [(f"box {i}", b) for i, b in enumerate(items)]
    else:
        for ln, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            fields = [f for f in re.split(r"[,;\s]+", line) if f]
            if not rows and not any(re.fullmatch(r"[-+0-9.eE]+", f) for f in fields):
                continue  # header
            rows.append((f"line {ln}", fields))
    boxes = np.empty((len(rows), 4), np.float64)
    for i, (where, b) in enumerate(rows):
        try:
            vals = [float(v) for v in b]
        except (TypeError, ValueError):
            vals = []
        if len(vals) != 4 or not np.all(np.isfinite(vals)):
            raise InputError(f"{path}, {where}: expected four numbers x, y, w, h, got {b!r}")
        if vals[2] <= 0 or vals[3] <= 0:
            raise InputError(f"{path}, {where}: width and height must be positive, got {b!r}")
        boxes[i] = vals
    if not len(boxes):
        raise InputError(f"{path}: no boxes in the file")
    return boxes


def check_boxes(boxes: np.ndarray, frame_sizes: Sequence[tuple[int, int]], names: Sequence[str] | None = None,
                source: str = "boxes") -> np.ndarray:
    """Check boxes against the frames: one box per frame, each at least partly inside its frame.

    A box that reaches over the frame's border is fine (the crop is padded with the
    background colour); one entirely outside is an error.

    Raises:
        InputError: the counts differ, or a box lies entirely outside its frame (the message
            names the frame and its size).
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise InputError(f"{source}: expected (N, 4) boxes x, y, w, h, got shape {boxes.shape}")
    if len(boxes) != len(frame_sizes):
        raise InputError(f"{source}: {len(boxes)} boxes for {len(frame_sizes)} frames: give exactly one box per "
                         f"frame, in the frames' order")
    for i, ((x, y, w, h), (W, H)) in enumerate(zip(boxes, frame_sizes)):
        if w <= 0 or h <= 0:
            raise InputError(f"{source}: box {i} has width {w:g} and height {h:g}; both must be positive")
        if x >= W or y >= H or x + w <= 0 or y + h <= 0:
            name = f" ({names[i]})" if names is not None else ""
            raise InputError(f"{source}: box {i} ({x:g}, {y:g}, {w:g}, {h:g}) lies outside frame {i}{name}, "
                             f"which is {W}x{H} pixels")
    return boxes


# ---------------------------------------------------------------------------------------------
# tracking
# ---------------------------------------------------------------------------------------------
def _make_tracker(name: str):
    makers = {
        "csrt": ("TrackerCSRT_create",),
        "mil": ("TrackerMIL_create",),
        "kcf": ("TrackerKCF_create",),
    }
    if name not in makers:
        raise InputError(f"tracker {name!r}: choose from {', '.join(TRACKERS)}")
    for attr in makers[name]:
        for mod in (cv2, getattr(cv2, "legacy", None)):
            if mod is not None and hasattr(mod, attr):
                return getattr(mod, attr)()
    raise InputError(f"tracker {name!r} is not in this OpenCV build (cv2 {cv2.__version__}); "
                     "install opencv-contrib-python or choose another tracker")


@dataclass(frozen=True)
class TrackResult:
    """boxes: (N, 4) float64 ``(x, y, w, h)``; lost: frames where the tracker failed and the last box was kept."""

    boxes: np.ndarray
    lost: tuple[int, ...] = ()


def track_boxes(frames: Sequence[np.ndarray], init_box, tracker: str = "csrt", on_lost: str = "stop",
                names: Sequence[str] | None = None) -> TrackResult:
    """Track a box drawn on the first frame through all frames.

    Args:
        frames: N frames, (H, W, 3) uint8 RGB.
        init_box: ``(x, y, w, h)`` on frame 0 (or the text ``"X,Y,W,H"``).
        tracker: ``"csrt"`` (default), ``"mil"`` or ``"kcf"`` (OpenCV trackers).
        on_lost: what to do when the tracker reports failure or its box leaves the frame:
            ``"stop"`` raises :class:`TrackingLostError` naming the frame; ``"last"`` keeps
            the last good box for that frame and goes on (the tracker keeps searching), and
            warns once at the end listing those frames (:class:`TrackingWarning`).

    Raises:
        InputError: a bad box (outside frame 0), an unknown tracker or ``on_lost``.
        TrackingLostError: the track was lost and ``on_lost`` is ``"stop"``.
    """
    if on_lost not in ON_LOST:
        raise InputError(f"on_lost {on_lost!r}: choose 'stop' or 'last'")
    if not len(frames):
        raise InputError("track_boxes: no frames")
    box0 = parse_box(init_box) if isinstance(init_box, str) else np.asarray(init_box, np.float64)
    if box0.shape != (4,):
        raise InputError(f"--track: expected X,Y,W,H, got {init_box!r}")
    H0, W0 = frames[0].shape[:2]
    check_boxes(box0[None], [(W0, H0)], source="--track")
    t = _make_tracker(tracker)
    bgr = [np.ascontiguousarray(f[..., 2::-1]) for f in frames]
    t.init(bgr[0], tuple(int(round(v)) for v in box0))
    boxes = np.empty((len(frames), 4), np.float64)
    boxes[0] = box0
    lost: list[int] = []
    last = box0
    for i in range(1, len(frames)):
        ok, b = t.update(bgr[i])
        H, W = frames[i].shape[:2]
        b = np.asarray(b, np.float64)
        inside = ok and b[2] > 0 and b[3] > 0 and b[0] < W and b[1] < H and b[0] + b[2] > 0 and b[1] + b[3] > 0
        if inside:
            last = b
        else:
            name = f" ({names[i]})" if names is not None else ""
            if on_lost == "stop":
                raise TrackingLostError(
                    f"--track: the tracker lost the character at frame {i}{name} (last box on frame {i - 1}: "
                    f"{', '.join(f'{v:.0f}' for v in last)}); give per-frame boxes with --boxes FILE, or "
                    f"--on-lost last to keep the last box through lost frames")
            lost.append(i)
        boxes[i] = last
    if lost:
        shown = ", ".join(str(i) for i in lost[:20]) + (" ..." if len(lost) > 20 else "")
        warnings.warn(f"--track: the tracker lost the character in {len(lost)} frame(s) ({shown}); the last good "
                      f"box was used there", TrackingWarning, stacklevel=2)
    return TrackResult(boxes, tuple(lost))


# ---------------------------------------------------------------------------------------------
# crops
# ---------------------------------------------------------------------------------------------
def crop_transforms(boxes: np.ndarray, canvas_size: int, margin: float = 0.05, same_scale: bool = True) -> list[CanvasTransform]:
    """One original -> canvas transform per box: the box centred in the canvas, its longer side
    (the longest over all boxes with ``same_scale``) spanning the canvas less ``margin`` per side."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if not 0 <= margin < 0.5:
        raise InputError(f"crop margin must lie in [0, 0.5), got {margin}")
    S = float(canvas_size)
    sides = boxes[:, 2:].max(axis=1)
    if same_scale:
        sides = np.full_like(sides, sides.max())
    out = []
    for (x, y, w, h), side in zip(boxes, sides):
        s = S * (1.0 - 2.0 * margin) / side
        cx, cy = x + w / 2.0, y + h / 2.0
        out.append(CanvasTransform(scale=float(s), offset=(float(S / 2 - s * cx), float(S / 2 - s * cy)),
                                   canvas_size=int(canvas_size)))
    return out


def crop_frame(frame: np.ndarray, transform: CanvasTransform, background=(0, 0, 0)) -> np.ndarray:
    """(H, W, 3|4) uint8 frame -> (S, S, 3) uint8 crop; outside the frame is ``background``."""
    rgba = transform.apply_image(frame).astype(np.float32) / 255.0  # straight alpha
    a = rgba[..., 3:]
    bg = np.asarray(background, np.float32) / 255.0
    out = rgba[..., :3] * a + bg * (1.0 - a)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


def composite_into(frame: np.ndarray, rgba: np.ndarray, transform: CanvasTransform) -> np.ndarray:
    """Paste a canvas image back into its original frame.

    Args:
        frame: (H, W, 3) uint8 original frame.
        rgba: (S, S, 4) float in [0, 1], PREMULTIPLIED colour and alpha on the canvas (e.g. the
            puppet rendered with ``background=None``), or (S, S, 3) opaque (the whole crop).
        transform: the frame's original -> canvas transform.

    Returns:
        (H, W, 3) uint8: the frame with the canvas image over it.
    """
    rgba = np.asarray(rgba, np.float32)
    if rgba.ndim == 3 and rgba.shape[2] == 3:
        rgba = np.concatenate([rgba, np.ones_like(rgba[..., :1])], axis=2)
    H, W = frame.shape[:2]
    warped = cv2.warpAffine(rgba, cv2_affine(transform.inverse_matrix()), (W, H), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
    base = frame[..., :3].astype(np.float32) / 255.0
    out = warped[..., :3] + base * (1.0 - warped[..., 3:])
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


def draw_points(frame: np.ndarray, points: np.ndarray, color=(255, 40, 40), radius: int = 1) -> np.ndarray:
    """Dots at (N, 2) continuous pixel positions over a copy of an (H, W, 3) uint8 frame."""
    out = np.ascontiguousarray(frame[..., :3]).copy()
    for x, y in np.asarray(points, np.float64):
        if np.isfinite(x) and np.isfinite(y):
            cv2.circle(out, (int(round(x - 0.5)), int(round(y - 0.5))), radius, color, -1, cv2.LINE_AA)
    return out


@dataclass(frozen=True)
class WildCrops:
    """The crops of a run in the wild.

    Attributes:
        names: (N,) original frame names (in the frames' order).
        source_sizes: (N,) ``(W, H)`` of the original frames.
        boxes: (N, 4) float64 ``(x, y, w, h)`` in original pixels.
        transforms: (N,) original -> canvas transforms.
        method: ``"boxes"`` (from a file) or ``"track"``.
        lost: frames where a lost track kept the last box.
        settings: how the crops were made (source, margin, tracker, ...), JSON-serialisable.
    """

    names: tuple[str, ...]
    source_sizes: tuple[tuple[int, int], ...]
    boxes: np.ndarray
    transforms: tuple[CanvasTransform, ...]
    method: str
    lost: tuple[int, ...] = ()
    settings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"names": list(self.names), "source_sizes": [list(s) for s in self.source_sizes],
                "boxes": np.asarray(self.boxes).round(4).tolist(),
                "transforms": [t.to_dict() for t in self.transforms], "method": self.method,
                "lost": list(self.lost), "settings": dict(self.settings)}

    @classmethod
    def from_dict(cls, d: dict) -> "WildCrops":
        try:
            return cls(names=tuple(d["names"]), source_sizes=tuple((int(w), int(h)) for w, h in d["source_sizes"]),
                       boxes=np.asarray(d["boxes"], np.float64),
                       transforms=tuple(CanvasTransform.from_dict(t) for t in d["transforms"]),
                       method=str(d["method"]), lost=tuple(int(i) for i in d.get("lost", [])),
                       settings=dict(d.get("settings", {})))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a crops record ({exc.__class__.__name__}: {exc})") from None


def interpolate_transforms(a: CanvasTransform, b: CanvasTransform, t: float) -> CanvasTransform:
    """The crop between two crops: box centre and box size interpolated linearly, t in [0, 1].

    The box of a transform is the original-frame square that fills the canvas: centre
    c = (S / 2 - offset) / scale, side S / scale.
    """
    if a.canvas_size != b.canvas_size:
        raise InputError(f"crops of different canvases ({a.canvas_size} and {b.canvas_size})")
    S = a.canvas_size
    middle = np.array([[S / 2, S / 2]])
    ca, cb = a.to_original(middle)[0], b.to_original(middle)[0]
    side = (1 - t) * S / a.scale + t * S / b.scale
    c = (1 - t) * ca + t * cb
    scale = S / side
    off = S / 2 - scale * c
    return CanvasTransform(float(scale), (float(off[0]), float(off[1])), S)


def remove_character(frame: np.ndarray, coverage: np.ndarray, transform: CanvasTransform,
                     grow_px: int = 3, radius: int = 5) -> np.ndarray:
    """A clean plate: the frame with the fitted character painted out.

    The coverage R(V, F, I^1) of the fit (canvas) is mapped into the frame, grown by
    ``grow_px`` original pixels (outlines and antialiasing) and filled by OpenCV's inpainting
    (Telea's fast marching method), so new poses can be composited without the old one showing.

    Args:
        frame: (H, W, 3) uint8.
        coverage: (S, S) float in [0, 1], the fit's rendered coverage on the canvas.
        transform: the frame's original -> canvas transform.

    Returns:
        (H, W, 3) uint8.
    """
    H, W = frame.shape[:2]
    cov = cv2.warpAffine(np.asarray(coverage, np.float32), cv2_affine(transform.inverse_matrix()), (W, H),
                         flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    hole = (cov > 0.05).astype(np.uint8)
    if grow_px > 0:
        k = 2 * int(grow_px) + 1
        hole = cv2.dilate(hole, np.ones((k, k), np.uint8))
    if not hole.any():
        return np.ascontiguousarray(frame[..., :3]).copy()
    return cv2.inpaint(np.ascontiguousarray(frame[..., :3]), hole, radius, cv2.INPAINT_TELEA)
