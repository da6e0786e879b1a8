"""The correspondence protocol (paper section 4.3, Table 2) on any ground truth.

The ground truth arrives as point tracks on the evaluated frames (:class:`TrackSet`, canvas
pixels): named points, their positions and visibility per frame, and, where known, their
positions in the template (the reference frame the puppet was built from). Two figures:

* **reference -> frame**: each template point visible in a test frame is carried from the
  reference into that frame (ours: its barycentric coordinates on the rest mesh, moved with
  the fitted mesh; flow: the flow from the reference to the frame);
* **between test pairs** (the paper's Table 2): a point visible in both frames A and B is
  located on A (ours: the top-most triangle of A's fitted mesh) and carried to B.

A carried point is correct when it lies within ``alpha * L`` of the truth. The paper takes
``L = max(W, H)`` of the image; here the headline L is the side of the character's box (the
longer side of the union bounding box of its masks over all frames of the run, at the canvas),
which is stricter when the character is small in its frames; :func:`pck_lengths` gives both.
PCK is computed per frame (per pair) and averaged over frames (pairs), as the paper averages
per pair; the pooled fraction over all points is given beside it. Points a method cannot carry
(NaN) count as wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from neuralpuppet.errors import InputError

ALPHAS = (0.1, 0.05, 0.025)


def alpha_key(alpha: float) -> str:
    """``0.05 -> "pck@0.05"``."""
    return f"pck@{alpha:g}"


@dataclass(frozen=True)
class TrackSet:
    """Ground-truth points on the n evaluated frames, in canvas pixels. P points.

    Attributes:
        names: (P,) point names.
        xy: (n, P, 2) float64 positions, NaN where unknown.
        visible: (n, P) bool.
        template: (P, 2) positions in the reference frame (NaN where unknown), or None.
        parts: (P,) puppet part index of each point, -1 where unknown.
        label: what the points are (for the report).
    """

    names: tuple[str, ...]
    xy: np.ndarray
    visible: np.ndarray
    template: np.ndarray | None
    parts: np.ndarray
    label: str = ""

    def __post_init__(self) -> None:
        n, P = self.visible.shape
        if self.xy.shape != (n, P, 2) or len(self.parts) != P or len(self.names) != P or (self.template is not None and self.template.shape != (P, 2)):
            raise InputError(f"track set: inconsistent shapes xy {self.xy.shape}, visible {self.visible.shape}, "
                             f"parts {np.shape(self.parts)}")

    @property
    def has_template(self) -> bool:
        return self.template is not None and bool(np.isfinite(self.template).all(-1).any())


@dataclass(frozen=True)
class FramePoints:
    """Template points visible in one evaluated frame: indices (M,) into the tracks, their
    template positions (M, 2), parts (M,) and true positions in the frame (M, 2)."""

    frame: int
    index: np.ndarray
    template: np.ndarray
    parts: np.ndarray
    truth: np.ndarray


@dataclass(frozen=True)
class PairPoints:
    """Points visible in both frames of a pair: indices (M,), positions in A (M, 2), true
    positions in B (M, 2)."""

    a: int
    b: int
    index: np.ndarray
    points_a: np.ndarray
    truth_b: np.ndarray


def reference_sets(tracks: TrackSet) -> list[FramePoints]:
    """Per evaluated frame, the template points visible in it (empty without a template)."""
    if not tracks.has_template:
        return []
    known = np.isfinite(tracks.template).all(-1)
    out = []
    for n in range(len(tracks.visible)):
        idx = np.nonzero(tracks.visible[n] & known & np.isfinite(tracks.xy[n]).all(-1))[0]
        out.append(FramePoints(n, idx, tracks.template[idx], tracks.parts[idx], tracks.xy[n, idx]))
    return out


def pair_sets(tracks: TrackSet, pairs: list[tuple[int, int]]) -> list[PairPoints]:
    """Per (a, b) pair of evaluated frames, the points visible in both."""
    out = []
    for a, b in pairs:
        idx = np.nonzero(tracks.visible[a] & tracks.visible[b])[0]
        out.append(PairPoints(a, b, idx, tracks.xy[a, idx], tracks.xy[b, idx]))
    return out


def select_pairs(n: int, limit: int | None = None, seed: int = 0) -> list[tuple[int, int]]:
    """Ordered pairs (a, b), a != b, of n frames; at most ``limit`` of them, drawn without
    replacement with ``seed``."""
    pairs = [(a, b) for a in range(n) for b in range(n) if a != b]
    if limit is not None and len(pairs) > limit:
        rng = np.random.default_rng(seed)
        pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), limit, replace=False))]
    return pairs


def score(errors: list[np.ndarray], L: float, alphas=ALPHAS) -> dict:
    """PCK of per-group errors (one array per frame or pair, NaN = not carried).

    Returns:
        ``{"pck@a": mean over groups of the group's PCK, "pooled_pck@a": over all points,
        "mean_error_px", "mean_error_pct" (of L), "points", "groups", "uncarried"}``;
        groups without points are skipped.
    """
    groups = [np.asarray(e, float) for e in errors if len(e)]
    out: dict = {"L": float(L), "groups": len(groups)}
    if not groups:
        for a in alphas:
            out[alpha_key(a)] = out[f"pooled_{alpha_key(a)}"] = None
        out.update(points=0, mean_error_px=None, mean_error_pct=None, uncarried=0)
        return out
    allerr = np.concatenate(groups)
    for a in alphas:
        ok = [np.mean(np.nan_to_num(e, nan=np.inf) <= a * L) for e in groups]
        out[alpha_key(a)] = float(np.mean(ok))
        out[f"pooled_{alpha_key(a)}"] = float(np.mean(np.nan_to_num(allerr, nan=np.inf) <= a * L))
    fin = np.isfinite(allerr)
    out["points"] = int(allerr.size)
    out["uncarried"] = int((~fin).sum())
    out["mean_error_px"] = float(allerr[fin].mean()) if fin.any() else None
    out["mean_error_pct"] = None if out["mean_error_px"] is None else 100.0 * out["mean_error_px"] / L
    return out


def reference_pck(sets: list[FramePoints], carry: Callable[[FramePoints], np.ndarray], L: float,
                  alphas=ALPHAS) -> dict:
    """Reference -> frame scores of a method.

    Args:
        carry: ``carry(frame_points) -> (M, 2)`` predicted positions in the frame (NaN = none).

    Returns:
        :func:`score`'s figures, and ``per_frame``: for each frame with points, its index among
        the evaluated frames and its own PCK at each alpha.
    """
    errors = [np.linalg.norm(carry(s) - s.truth, axis=-1) if len(s.index) else np.zeros(0) for s in sets]
    out = score(errors, L, alphas)
    out["per_frame"] = [{"frame": int(s.frame), **{alpha_key(a): float(np.mean(np.nan_to_num(e, nan=np.inf) <= a * L))
                                                   for a in alphas}}
                        for s, e in zip(sets, errors) if len(e)]
    return out


def pair_pck(pairs: list[PairPoints], carry: Callable[[int, int, np.ndarray], np.ndarray], L: float,
             alphas=ALPHAS) -> dict:
    """Between-pairs scores of a method.

    Args:
        carry: ``carry(a, b, points_a (M, 2)) -> (M, 2)`` predicted positions in B (NaN = none).
    """
    return score([np.linalg.norm(carry(p.a, p.b, p.points_a) - p.truth_b, axis=-1) if len(p.index) else np.zeros(0)
                  for p in pairs], L, alphas)


def character_box_side(masks: np.ndarray, threshold: int = 128) -> float:
    """The longer side of the union bounding box of the character over all frames, pixels.

    Args:
        masks: (N, S, S) uint8 foreground masks on the canvas.
    """
    m = np.asarray(masks) >= threshold
    on = m.any(0)
    if not on.any():
        raise InputError("the frames' masks are empty: no character to measure")
    rows, cols = np.nonzero(on.any(1))[0], np.nonzero(on.any(0))[0]
    return float(max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1))


def pck_lengths(masks: np.ndarray, transform, source_size) -> dict:
    """Both PCK lengths in canvas pixels: ``character`` (the headline, see the module
    docstring) and ``frame`` (the paper's max(W, H) of the original frames)."""
    return {"character": character_box_side(masks),
            "frame": float(max(source_size) * transform.scale) if source_size else float(masks.shape[-1])}
