"""Drawing one part of the creature at ``SUPERSAMPLE`` x as an RGBA sprite (flat fills, outlines,
interior detail), area-downsampled for smooth edges.
"""

from __future__ import annotations


import cv2
import numpy as np

from neuralpuppet.data.synth.design import (ANKLE_L, ARM_W, BOOT, CHEEK, EAR_INNER, EAR_L, ELBOW_L, FOREARM_W, GLOVE,
                                            HEAD_AX, HEAD_C, HIP_L, LEG_W, OUTLINE, SHOULDER_L, SUPERSAMPLE, TAIL,
                                            TAIL_W, TORSO_AX, TORSO_C, WRIST_L, _mirror)
from neuralpuppet.errors import InputError
from neuralpuppet.utils.images import unpremultiply



# ---------------------------------------------------------------------------------------------
# drawing one part at 4x
# ---------------------------------------------------------------------------------------------
class _Layer:
    """One part being drawn at ``SUPERSAMPLE`` x: straight colour and coverage in [0, 1]."""

    SHIFT = 4

    def __init__(self, size: int):
        self.M = size * SUPERSAMPLE
        self.rgb = np.zeros((self.M, self.M, 3), np.float32)
        self.alpha = np.zeros((self.M, self.M), np.float32)

    # unit coordinates -> cv2 fixed-point index coordinates
    def _pt(self, p) -> tuple[int, int]:
        f = 1 << self.SHIFT
        return (int(round((p[0] * self.M - 0.5) * f)), int(round((p[1] * self.M - 0.5) * f)))

    def _len(self, v: float) -> int:
        return max(1, int(round(v * self.M)))

    def _new(self) -> np.ndarray:
        return np.zeros((self.M, self.M), np.uint8)

    def ellipse(self, c, axes, angle=0.0) -> np.ndarray:
        m = self._new()
        f = 1 << self.SHIFT
        ax = (int(round(axes[0] * self.M * f)), int(round(axes[1] * self.M * f)))
        cv2.ellipse(m, self._pt(c), ax, angle, 0, 360, 255, -1, cv2.LINE_AA, self.SHIFT)
        return m.astype(np.float32) / 255.0

    def arc(self, c, axes, start, end, width, angle=0.0) -> np.ndarray:
        m = self._new()
        f = 1 << self.SHIFT
        ax = (int(round(axes[0] * self.M * f)), int(round(axes[1] * self.M * f)))
        cv2.ellipse(m, self._pt(c), ax, angle, start, end, 255, self._len(width), cv2.LINE_AA, self.SHIFT)
        return m.astype(np.float32) / 255.0

    def capsule(self, points, width) -> np.ndarray:
        m = self._new()
        pts = [self._pt(p) for p in points]
        for a, b in zip(pts[:-1], pts[1:]):
            cv2.line(m, a, b, 255, self._len(width), cv2.LINE_AA, self.SHIFT)
        return m.astype(np.float32) / 255.0

    def polygon(self, points) -> np.ndarray:
        m = self._new()
        pts = np.array([self._pt(p) for p in points], np.int32)
        cv2.fillPoly(m, [pts], 255, cv2.LINE_AA, self.SHIFT)
        return m.astype(np.float32) / 255.0

    def ring(self, mask: np.ndarray, width: float) -> np.ndarray:
        """The inner band of ``mask`` of the given width (an outline that grows inwards)."""
        r = max(1, int(round(width * self.M)))
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        return np.clip(mask - cv2.erode(mask, k), 0.0, 1.0)

    def add(self, mask: np.ndarray, color) -> None:
        """Add a shape to the part's silhouette, painted ``color``."""
        m = mask[..., None]
        self.rgb = self.rgb * (1.0 - m) + np.asarray(color, np.float32) / 255.0 * m
        self.alpha = np.maximum(self.alpha, mask)

    def paint(self, mask: np.ndarray, color) -> None:
        """Paint inside the current silhouette only (details)."""
        m = (mask * self.alpha)[..., None]
        self.rgb = self.rgb * (1.0 - m) + np.asarray(color, np.float32) / 255.0 * m

    def sprite(self, size: int) -> np.ndarray:
        """(S, S, 4) uint8 straight RGBA, area-downsampled."""
        premult = np.concatenate([self.rgb * self.alpha[..., None], self.alpha[..., None]], axis=2)
        small = cv2.resize(premult, (size, size), interpolation=cv2.INTER_AREA)
        return unpremultiply(small)


def _mix(c1, c2, t):
    return tuple(float(a) * (1 - t) + float(b) * t for a, b in zip(c1, c2))


def _draw_part(name: str, size: int, palette, outline_w: float, face: str = "open") -> np.ndarray:
    """The (S, S, 4) uint8 RGBA sprite of one part at rest."""
    body, accent, trousers = palette
    light = _mix(body, (255, 255, 255), 0.55)
    dark = _mix(body, (0, 0, 0), 0.25)
    L = _Layer(size)
    side = 1.0
    if name.endswith("_r") or "_r_" in name:
        side = -1.0

    def X(p):  # mirror image-left geometry for the right side
        return p if side > 0 else _mirror(p)

    detail_w = 0.6 * outline_w
    if name == "torso":
        L.add(L.ellipse(TORSO_C, TORSO_AX), body)
        for k in range(3):  # side stripes
            y = TORSO_C[1] - 0.07 + 0.065 * k
            L.paint(L.capsule([(0.32, y - 0.02), (0.68, y + 0.02)], 0.022), dark)
        belly = L.ellipse((TORSO_C[0], TORSO_C[1] + 0.03), (0.085, 0.105))
        L.paint(belly, light)
        L.paint(L.ring(belly, detail_w), OUTLINE)
        for k in range(3):
            b = L.ellipse((TORSO_C[0], TORSO_C[1] - 0.035 + 0.045 * k), (0.016, 0.016))
            L.paint(b, accent)
            L.paint(L.ring(b, detail_w), OUTLINE)
    elif name == "head":
        neck = L.capsule([(HEAD_C[0], HEAD_C[1] + 0.05), (HEAD_C[0], 0.47)], 0.085)
        L.add(neck, dark)
        L.paint(L.ring(neck, outline_w), OUTLINE)
        head = L.ellipse(HEAD_C, HEAD_AX)
        L.add(head, body)
        L.paint(L.ellipse((HEAD_C[0], HEAD_C[1] + 0.045), (0.09, 0.06)), light)  # muzzle
        for sx in (-1, 1):
            L.paint(L.ellipse((0.5 + sx * 0.095, 0.345), (0.025, 0.016)), CHEEK)
            e = (0.5 + sx * 0.055, 0.30)
            if face == "shut":
                L.paint(L.arc(e, (0.026, 0.014), 0, 180, 1.2 * detail_w), OUTLINE)
            else:
                r = 0.03 if face == "surprised" else 0.026
                white = L.ellipse(e, (r * 0.85, r))
                L.paint(white, (255, 255, 255))
                L.paint(L.ring(white, detail_w), OUTLINE)
                pr = 0.011 if face == "surprised" else 0.014
                L.paint(L.ellipse((e[0] + sx * 0.004, e[1] + 0.004), (pr, pr * 1.15)), OUTLINE)
                L.paint(L.ellipse((e[0] + sx * 0.004 - 0.005, e[1] - 0.004), (0.0045, 0.0045)), (255, 255, 255))
        if face == "surprised":
            mouth = L.ellipse((0.5, 0.37), (0.02, 0.022))
            L.paint(mouth, (120, 30, 40))
            L.paint(L.ring(mouth, detail_w), OUTLINE)
        else:
            L.paint(L.arc((0.5, 0.355), (0.03, 0.018), 20, 160, detail_w), OUTLINE)
        L.paint(L.ring(head, outline_w), OUTLINE)  # chin line over the neck
    elif name.startswith("ear"):
        L.add(L.polygon([X(p) for p in EAR_L]), body)
        inner = [_mix(p, (0.40, 0.19), 0.35) for p in EAR_L]
        L.paint(L.polygon([X(p) for p in inner]), EAR_INNER)
    elif name.endswith("upper"):
        L.add(L.capsule([X(SHOULDER_L), X(ELBOW_L)], ARM_W), body)
        mid = _mix(SHOULDER_L, ELBOW_L, 0.62)
        L.paint(L.capsule([X((mid[0] - 0.04, mid[1] - 0.03)), X((mid[0] + 0.04, mid[1] + 0.03))], 0.018), accent)
    elif name.endswith("lower"):
        L.add(L.capsule([X(ELBOW_L), X(WRIST_L)], FOREARM_W), body)
        cuff = _mix(ELBOW_L, WRIST_L, 0.78)
        L.paint(L.capsule([X((cuff[0] - 0.04, cuff[1] + 0.015)), X((cuff[0] + 0.04, cuff[1] - 0.015))], 0.02), accent)
        hand = L.ellipse(X((WRIST_L[0] - 0.005, WRIST_L[1] + 0.02)), (0.04, 0.04))
        L.add(hand, GLOVE)
        L.paint(L.ring(hand, detail_w), OUTLINE)
    elif name.startswith("leg"):
        L.add(L.capsule([X(HIP_L), X(ANKLE_L)], LEG_W), trousers)
        knee = _mix(HIP_L, ANKLE_L, 0.6)
        L.paint(L.capsule([X((knee[0] - 0.05, knee[1])), X((knee[0] + 0.05, knee[1]))], 0.016), _mix(trousers, (255, 255, 255), 0.35))
        foot = L.ellipse(X((ANKLE_L[0] - 0.02, ANKLE_L[1] + 0.035)), (0.062, 0.034))
        L.add(foot, BOOT)
        L.paint(L.ring(foot, detail_w), OUTLINE)
    elif name == "tail":
        L.add(L.capsule(TAIL, TAIL_W), body)
        for t in (0.35, 0.6, 0.85):
            seg = min(int(t * (len(TAIL) - 1)), len(TAIL) - 2)
            u = t * (len(TAIL) - 1) - seg
            p = _mix(TAIL[seg], TAIL[seg + 1], u)
            d = np.subtract(TAIL[seg + 1], TAIL[seg])
            n = np.array([-d[1], d[0]]) / np.linalg.norm(d) * 0.04
            L.paint(L.capsule([tuple(p - n), tuple(p + n)], 0.016), accent)
    else:  # pragma: no cover - SKELETON and this function are edited together
        raise InputError(f"synth: no drawing for part {name!r}")
    L.paint(L.ring(L.alpha, outline_w), OUTLINE)
    return L.sprite(size)
