"""Optical-flow baselines (paper section 4, in place of PWC-Net): warp and correspond with dense flow.

Flow convention (OpenCV's): ``flow = dense_flow(src, dst)`` is, for each pixel p of ``src``,
the displacement to where that content lies in ``dst``: ``src[p] ~ dst[p + flow[p]]``,
``flow[..., 0]`` along x (columns), ``flow[..., 1]`` along y (rows), in pixels.

Two uses, two directions:

* reconstruction (Table 1) warps *backward*: to rebuild frame T from the reference R, take
  ``flow = dense_flow(T, R)`` (for each pixel of T, where to look in R) and sample
  ``warp_to(R, flow)[p] = R[p + flow[p]]``. Every pixel of T gets a value, no holes.
* correspondence (Table 2) carries points *forward*: a point q of frame A goes to
  ``q + flow(q)`` in frame B with ``flow = dense_flow(A, B)``, the flow of the pair itself,
  bilinearly interpolated at q (the standard flow-correspondence baseline, as PWC-Net in the
  paper).
"""

from __future__ import annotations

import cv2
import numpy as np

from neuralpuppet.errors import InputError

METHODS = ("dis", "tvl1")
METHOD_LABELS = {"dis": "OpenCV DIS flow", "tvl1": "TV-L1 flow"}


def _check_image(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"{name} must be (H, W, 3) uint8, got {a.shape} {a.dtype}")
    return a


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)


def dense_flow(src: np.ndarray, dst: np.ndarray, method: str = "dis") -> np.ndarray:
    """Dense optical flow from ``src`` to ``dst`` (on the grey images).

    Args:
        src, dst: (H, W, 3) uint8 RGB images of the same size.
        method: ``"dis"`` (OpenCV DIS, medium preset, variational refinement on) or
            ``"tvl1"`` (dual TV-L1 of opencv-contrib).

    Returns:
        (H, W, 2) float32 flow in pixels, ``src[p] ~ dst[p + flow[p]]``.

    Raises:
        InputError: bad shapes or an unknown method.
    """
    src, dst = _check_image(src, "src"), _check_image(dst, "dst")
    if src.shape != dst.shape:
        raise InputError(f"src {src.shape} and dst {dst.shape} differ in size")
    if method not in METHODS:
        raise InputError(f"unknown flow method {method!r} (choose from {', '.join(METHODS)})")
    a, b = _grey(src), _grey(dst)
    if method == "dis":
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        flow = dis.calc(a, b, None)
    else:
        tvl1 = cv2.optflow.DualTVL1OpticalFlow_create()
        flow = tvl1.calc(a, b, None)
    return np.ascontiguousarray(flow, dtype=np.float32)


def warp_to(src: np.ndarray, flow: np.ndarray, border_value=(255, 255, 255)) -> np.ndarray:
    """Backward warp: ``out[p] = src[p + flow[p]]`` (bilinear; outside ``src`` is ``border_value``).

    Args:
        src: (H, W, C) uint8 image to sample.
        flow: (H, W, 2) float32, for each output pixel the offset (x, y) of where to sample.

    Returns:
        (H, W, C) uint8.
    """
    src = np.asarray(src)
    flow = np.asarray(flow, np.float32)
    H, W = flow.shape[:2]
    if flow.ndim != 3 or flow.shape[2] != 2 or src.shape[:2] != (H, W):
        raise InputError(f"flow must be (H, W, 2) matching src {src.shape[:2]}, got {flow.shape}")
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    bv = tuple(int(c) for c in border_value) if src.ndim == 3 else int(border_value[0])
    return cv2.remap(src, gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=bv)


def sample_flow(flow: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear flow at continuous pixel positions (pixel centre at +0.5), border clamped.

    Args:
        flow: (H, W, 2); points: (N, 2) (x, y) pixels.

    Returns:
        (N, 2) float64 flow at the points.
    """
    p = np.asarray(points, np.float64).reshape(-1, 2) - 0.5  # array index coordinates
    H, W = flow.shape[:2]
    x = np.clip(p[:, 0], 0, W - 1)
    y = np.clip(p[:, 1], 0, H - 1)
    x0 = np.clip(np.floor(x).astype(int), 0, max(W - 2, 0))
    y0 = np.clip(np.floor(y).astype(int), 0, max(H - 2, 0))
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    f = flow.astype(np.float64)
    return ((1 - fx) * (1 - fy) * f[y0, x0] + fx * (1 - fy) * f[y0, x1]
            + (1 - fx) * fy * f[y1, x0] + fx * fy * f[y1, x1])


def reconstruct_from_reference(reference: np.ndarray, frames: np.ndarray, method: str = "dis",
                               background=(255, 255, 255)) -> np.ndarray:
    """Warp the reference frame onto each frame (Table 1's flow baseline).

    Args:
        reference: (S, S, 3) uint8, on the frames' canvas.
        frames: (N, S, S, 3) uint8 targets.

    Returns:
        (N, S, S, 3) uint8: ``reference[p + flow(frame -> reference)[p]]`` for each frame.
    """
    return np.stack([warp_to(reference, dense_flow(f, reference, method), background) for f in frames])


def correspond_flow(frame_a: np.ndarray, frame_b: np.ndarray, points_a: np.ndarray, method: str = "dis",
                    flow: np.ndarray | None = None) -> np.ndarray:
    """Carry points of frame A to frame B with the flow A -> B: ``q + flow(q)``.

    Args:
        frame_a, frame_b: (S, S, 3) uint8.
        points_a: (N, 2) (x, y) canvas pixels in A.
        flow: the precomputed ``dense_flow(frame_a, frame_b, method)``, if any.

    Returns:
        (N, 2) float64 positions in B.
    """
    if flow is None:
        flow = dense_flow(frame_a, frame_b, method)
    p = np.asarray(points_a, np.float64).reshape(-1, 2)
    return p + sample_flow(flow, p)
