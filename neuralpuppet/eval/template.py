"""How well the fitted template matches frames whose true deformation is known.

Ground truth comes as per-frame, per-part affine maps (procedural characters, gbot-style
rigs): a template point p of part k lands in frame n at ``A[n, k] @ [p, 1]``.
"""

from __future__ import annotations

import numpy as np

from neuralpuppet.eval.metrics import mask_iou, pck, vertex_errors
from neuralpuppet.geometry.locate import correspond, locate_points


def gt_vertices(rest_px: np.ndarray, vertex_part: np.ndarray, affines: np.ndarray, transform=None) -> np.ndarray:
    """True positions of the puppet's vertices in every frame.

    Args:
        rest_px: (V, 2) rest vertices in reference pixels.
        vertex_part: (V,) part index of each vertex (same part order as ``affines``).
        affines: (N, K, 2, 3) reference -> frame pixel maps.
        transform: optional canvas transform (frame pixels -> canvas pixels).

    Returns:
        (N, V, 2) float64, canvas pixels when ``transform`` is given, else frame pixels.
    """
    A = affines[:, vertex_part]  # (N, V, 2, 3)
    out = np.einsum("nvij,vj->nvi", A[..., :2], rest_px) + A[..., 2]
    if transform is not None:
        out = transform.to_canvas(out.reshape(-1, 2)).reshape(out.shape)
    return out


def visible_points(vertices: np.ndarray, faces: np.ndarray, face_layer: np.ndarray, vertex_part: np.ndarray) -> np.ndarray:
    """(V,) bool: the vertex's own part is the top-most one at its position (not occluded)."""
    face, _ = locate_points(vertices, faces, face_layer, vertices)
    face_part = vertex_part[faces[:, 0]]
    return (face >= 0) & (face_part[np.maximum(face, 0)] == vertex_part)


def evaluate_template_fit(pred: np.ndarray, truth: np.ndarray, faces: np.ndarray, vertex_part: np.ndarray,
                          size: int, pred_masks: np.ndarray | None = None, true_masks: np.ndarray | None = None,
                          pair_limit: int = 400, seed: int = 0) -> dict:
    """Template-point error, PCK, coverage IoU and pairwise PCK through the template.

    Args:
        pred: (N, V, 2) fitted vertices, canvas pixels.
        truth: (N, V, 2) true vertices, canvas pixels.
        faces: (F, 3); vertex_part: (V,) (draw order = part index).
        size: canvas side L (PCK threshold alpha * L).
        pred_masks, true_masks: (N, S, S) coverage of the fit and the true foreground.
        pair_limit: at most this many (A, B) frame pairs for the pairwise PCK.

    Returns:
        dict with ``vertex_error_px``, ``vertex_error_pct`` (of L), ``pck_01``, ``pck_005``,
        ``pck_0025`` (per template point, per frame), ``iou``, and ``pair_pck_01/005/0025``
        (points visible in A carried to B through the fitted meshes, as in the paper's
        Table 2).
    """
    err = vertex_errors(pred, truth)  # (N, V)
    out = {
        "frames": int(len(pred)),
        "vertex_error_px": float(err.mean()),
        "vertex_error_pct": float(100.0 * err.mean() / size),
        "pck_01": pck(err, size, 0.1),
        "pck_005": pck(err, size, 0.05),
        "pck_0025": pck(err, size, 0.025),
    }
    if pred_masks is not None and true_masks is not None:
        out["iou"] = float(np.mean([mask_iou(a, b) for a, b in zip(pred_masks, true_masks)]))
    face_layer = vertex_part[faces[:, 0]]
    N = len(pred)
    pairs = [(a, b) for a in range(N) for b in range(N) if a != b]
    if len(pairs) > pair_limit:
        rng = np.random.default_rng(seed)
        pairs = [pairs[i] for i in rng.choice(len(pairs), pair_limit, replace=False)]
    pair_err = []
    vis = [visible_points(truth[n], faces, face_layer, vertex_part) for n in range(N)]
    for a, b in pairs:
        pts = truth[a][vis[a]]
        carried = correspond(pred[a], pred[b], faces, face_layer, pts)
        pair_err.append(vertex_errors(carried, truth[b][vis[a]]))
    if pair_err:
        pe = np.concatenate(pair_err)
        out.update({"pairs": len(pairs), "pair_pck_01": pck(pe, size, 0.1), "pair_pck_005": pck(pe, size, 0.05),
                    "pair_pck_0025": pck(pe, size, 0.025)})
    return out
