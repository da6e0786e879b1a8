"""The numbers of the paper's Tables 1 and 2, as pure functions.

Table 1 (reconstruction of test frames), per image at the evaluation size S x S, on RGB
values in 0..255 (the uint8 images as saved):

* ``l2``   = sqrt(sum over pixels and channels of (pred - truth)^2), the Euclidean distance
  between the two images seen as vectors of 3 S^2 numbers;
* ``mse``  = mean over pixels and channels of (pred - truth)^2  (= l2^2 / (3 S^2));
* ``psnr`` = 10 log10(255^2 / mse) dB (infinite for identical images, capped at 100 dB).

Each is averaged over the test frames. The paper does not state its unit or size; its
numbers (Table 1, about 700-1000) are not comparable with these in absolute terms.

Table 2 (correspondences between pairs of test frames): a point of frame A carried to
frame B is correct when it lies within ``alpha * L`` of the truth, ``L = max(W, H)`` of the
evaluation canvas (paper section 4.3); points a method cannot carry (NaN) count as wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from neuralpuppet.deform.metrics import pck, vertex_errors
from neuralpuppet.errors import InputError

ALPHAS = (0.1, 0.05, 0.025)
PSNR_CAP = 100.0


def alpha_key(alpha: float) -> str:
    """``0.05 -> "pck@0.05"``, the key used in results.json."""
    return f"pck@{alpha:g}"


def l2_metrics(pred: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """Per-image reconstruction errors.

    Args:
        pred, truth: (N, S, S, 3) uint8 (any equal (N, H, W, C) uint8 shape is accepted).

    Returns:
        ``{"l2": (N,), "mse": (N,), "psnr": (N,)}`` float64, as defined in the module
        docstring (0..255 units).

    Raises:
        InputError: shapes differ or the images are not uint8.
    """
    p, t = np.asarray(pred), np.asarray(truth)
    if p.shape != t.shape or p.ndim != 4:
        raise InputError(f"prediction {p.shape} and truth {t.shape} must both be (N, H, W, C)")
    if p.dtype != np.uint8 or t.dtype != np.uint8:
        raise InputError(f"images must be uint8 (0..255), got {p.dtype} and {t.dtype}")
    d = p.astype(np.float64) - t.astype(np.float64)
    sq = (d * d).reshape(len(d), -1)  # (N, 3 S^2)
    sse = sq.sum(1)
    mse = sq.mean(1)
    with np.errstate(divide="ignore"):
        psnr = np.where(mse > 0, 10.0 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-300)), np.inf)
    return {"l2": np.sqrt(sse), "mse": mse, "psnr": np.minimum(psnr, PSNR_CAP)}


def summarize_l2(per_image: dict[str, np.ndarray], reference_l2: float | None = None) -> dict:
    """Means of :func:`l2_metrics`, plus ``l2_ratio`` to the unwarped reference's mean L2."""
    out = {"l2": float(np.mean(per_image["l2"])), "mse": float(np.mean(per_image["mse"])),
           "psnr": float(np.mean(per_image["psnr"])), "l2_median": float(np.median(per_image["l2"]))}
    if reference_l2:
        out["l2_ratio"] = out["l2"] / reference_l2
    return out


def select_pairs(n: int, limit: int | None = None, seed: int = 0) -> list[tuple[int, int]]:
    """Ordered pairs (a, b), a != b, of n frames; at most ``limit`` of them, drawn without
    replacement with ``seed`` (the same rule as :func:`~neuralpuppet.eval.template.evaluate_template_fit`)."""
    pairs = [(a, b) for a in range(n) for b in range(n) if a != b]
    if limit is not None and len(pairs) > limit:
        rng = np.random.default_rng(seed)
        pairs = [pairs[i] for i in rng.choice(len(pairs), limit, replace=False)]
    return pairs


@dataclass(frozen=True)
class PairPoints:
    """Ground-truth correspondences of one frame pair, in canvas pixels.

    Attributes:
        a, b: frame indices (into the evaluated frames).
        points_a: (M, 2) points of A; truth_b: (M, 2) where they truly are in B.
    """

    a: int
    b: int
    points_a: np.ndarray
    truth_b: np.ndarray


def pair_pck(pairs: list[PairPoints], carry: Callable[[int, int, np.ndarray], np.ndarray], size: float,
             alphas=ALPHAS) -> dict:
    """PCK of a correspondence method over frame pairs.

    Args:
        pairs: the ground truth.
        carry: ``carry(a, b, points_a (M, 2)) -> (M, 2)`` predicted positions in B (NaN = none).
        size: L, the canvas side in pixels.

    Returns:
        ``{"pck@0.1": ..., "pck@0.05": ..., "pck@0.025": ..., "points": M_total,
        "mean_error_px": ...}``; PCK pooled over all points of all pairs.
    """
    errs = []
    for p in pairs:
        if len(p.points_a) == 0:
            continue
        errs.append(vertex_errors(carry(p.a, p.b, p.points_a), p.truth_b))
    e = np.concatenate(errs) if errs else np.zeros(0)
    out = {alpha_key(a): pck(e, size, a) for a in alphas}
    out["points"] = int(e.size)
    out["mean_error_px"] = float(np.nanmean(e)) if e.size and np.isfinite(e).any() else float("nan")
    out["uncarried"] = int(np.isnan(e).sum())
    return out


def _label_at(labels: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Label under continuous pixel positions (pixel centre at +0.5); 0 outside the image."""
    H, W = labels.shape
    c = np.floor(pts[:, 0]).astype(np.int64)
    r = np.floor(pts[:, 1]).astype(np.int64)
    ok = (c >= 0) & (c < W) & (r >= 0) & (r < H)
    out = np.zeros(len(pts), np.int64)
    out[ok] = labels[r[ok], c[ok]]
    return out


def keypoint_pairs(gt, frame_ids: np.ndarray, pairs: list[tuple[int, int]], transform=None) -> list[PairPoints]:
    """The ground truth's named keypoints, kept where visible in both frames of a pair.

    Args:
        gt: a :class:`~neuralpuppet.data.synth.GroundTruth`.
        frame_ids: (n,) ground-truth frame index of each evaluated frame.
        pairs: (a, b) indices into ``frame_ids``.
        transform: frame pixels -> canvas pixels (None: identity).
    """
    out = []
    to_c = (lambda p: p) if transform is None else transform.to_canvas
    for a, b in pairs:
        na, nb = int(frame_ids[a]), int(frame_ids[b])
        vis = gt.keypoint_visible[na] & gt.keypoint_visible[nb]
        out.append(PairPoints(a, b, to_c(gt.keypoints[na][vis]), to_c(gt.keypoints[nb][vis])))
    return out


def dense_pairs(gt, frame_ids: np.ndarray, pairs: list[tuple[int, int]], transform=None, size: int | None = None,
                step: float | None = None, labels: dict | None = None) -> list[PairPoints]:
    """Dense ground truth: the character's pixels in A on a regular grid, carried to B by the
    true per-part affine maps, kept where the same part is visible there in B.

    Args:
        gt: a :class:`~neuralpuppet.data.synth.GroundTruth` (its label maps give the visible part).
        frame_ids, pairs, transform: as in :func:`keypoint_pairs`.
        size: canvas side S (default: the ground truth's frame width).
        step: grid spacing in canvas pixels (default S / 32: 4 px at 128).
        labels: optional cache {frame id: (H, W) label map}.
    """
    S = int(size or gt.image_size[0])
    step = float(step or max(1.0, S / 32))
    g = np.arange(step / 2, S, step)
    gx, gy = np.meshgrid(g, g)
    grid_c = np.stack([gx.ravel(), gy.ravel()], -1)  # (G, 2) canvas px
    to_o = (lambda p: p) if transform is None else transform.to_original
    to_c = (lambda p: p) if transform is None else transform.to_canvas
    grid_o = to_o(grid_c)
    cache = labels if labels is not None else {}

    def lab(n):
        if n not in cache:
            cache[n] = gt.labels(n)
        return cache[n]

    out = []
    for a, b in pairs:
        na, nb = int(frame_ids[a]), int(frame_ids[b])
        part = _label_at(lab(na), grid_o) - 1
        on = part >= 0
        pa_o, part = grid_o[on], part[on]
        pb_o = gt.map_between(na, nb, pa_o, part) if len(pa_o) else np.zeros((0, 2))
        keep = _label_at(lab(nb), pb_o) - 1 == part
        out.append(PairPoints(a, b, to_c(pa_o[keep]), to_c(pb_o[keep])))
    return out


def worst_frames(per_image_l2: np.ndarray, k: int = 5) -> np.ndarray:
    """Indices of the k largest errors, worst first."""
    e = np.asarray(per_image_l2, float)
    return np.argsort(-e, kind="stable")[:k]


# The paper's figures, for context (six characters, their unit unstated).
PAPER_TABLE1 = {
    "note": "Average L2 distance to the test targets, Table 1 of the paper (unit and image size not stated).",
    "columns": ["Char1", "Char2", "Char3", "Char4", "Avg"],
    "Rendered": [819.8, 732.7, 764.1, 738.9, 776.1],
    "Generated": [710.0, 670.5, 691.7, 659.2, 695.3],
    "PWC-Net": [1030.4, 1016.1, 918.3, 734.6, 937.1],
    "DAE": [1038.3, 1007.2, 974.8, 795.1, 981.6],
}
PAPER_TABLE2 = {
    "note": "PCK (%) between test-frame pairs, Table 2 of the paper (averaged over six characters).",
    "Ours": [67.18, 46.39, 24.17],
    "UCN": [67.07, 43.84, 21.50],
    "PWC-Net": [62.92, 40.74, 18.47],
}
