"""The numbers of the paper's Tables 1 and 2, as pure functions.

Table 1 (reconstruction of test frames), per image at the evaluation size S x S, on RGB
values in 0..255 (the uint8 images as saved):

* ``l2``   = sqrt(sum over pixels and channels of (pred - truth)^2), the Euclidean distance
  between the two images seen as vectors of 3 S^2 numbers;
* ``sse``  = the sum of squared differences on values in 0..1 (= l2^2 / 255^2), so that a
  ratio of two methods' mean SSE compares squared errors, which a ratio of norms does not;
* ``mse``  = mean over pixels and channels of (pred - truth)^2  (= l2^2 / (3 S^2));
* ``psnr`` = 10 log10(255^2 / mse) dB (infinite for identical images, capped at 100 dB).

Each is averaged over the test frames. The paper does not state its unit or size; its
numbers (Table 1, about 700-1000) are not comparable with these in absolute terms.

Table 2 (correspondences) is computed by :mod:`neuralpuppet.eval.correspondence`.
"""

from __future__ import annotations

import numpy as np

from neuralpuppet.errors import InputError

PSNR_CAP = 100.0


def l2_metrics(pred: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """Per-image reconstruction errors.

    Args:
        pred, truth: (N, S, S, 3) uint8 (any equal (N, H, W, C) uint8 shape is accepted).

    Returns:
        ``{"l2": (N,), "sse": (N,), "mse": (N,), "psnr": (N,)}`` float64, as defined in the
        module docstring.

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
    return {"l2": np.sqrt(sse), "sse": sse / 255.0 ** 2, "mse": mse, "psnr": np.minimum(psnr, PSNR_CAP)}


def summarize_l2(per_image: dict[str, np.ndarray], reference: dict | None = None) -> dict:
    """Means of :func:`l2_metrics`, plus ``l2_ratio`` and ``sse_ratio`` to the means of
    ``reference`` (the unwarped reference frame's :func:`summarize_l2`)."""
    out = {"l2": float(np.mean(per_image["l2"])), "sse": float(np.mean(per_image["sse"])),
           "mse": float(np.mean(per_image["mse"])), "psnr": float(np.mean(per_image["psnr"])),
           "l2_median": float(np.median(per_image["l2"]))}
    if reference:
        out["l2_ratio"] = out["l2"] / reference["l2"] if reference["l2"] else None
        out["sse_ratio"] = out["sse"] / reference["sse"] if reference["sse"] else None
    return out


def table1_rows(per_frame: dict[str, dict], labels: dict[str, str], reference_key: str = "reference") -> dict:
    """Table 1: method key -> summary row (means, ratios to ``reference_key``, label, per-frame L2),
    in the order of ``labels``."""
    ref = summarize_l2(per_frame[reference_key]) if reference_key in per_frame else None
    rows = {}
    for key, label in labels.items():
        if key in per_frame:
            row = summarize_l2(per_frame[key], ref)
            row["label"] = label
            row["per_frame_l2"] = [float(v) for v in per_frame[key]["l2"]]
            rows[key] = row
    return rows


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
