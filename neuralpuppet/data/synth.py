"""Procedural cartoon characters whose true deformation is known.

A character is a small creature made of layered parts on a skeleton with hinge joints (torso,
head with two ears, two arms of two segments, two legs, a tail), drawn with flat fills, dark
outlines and some interior detail (belly, buttons, stripes, eyes, gloves, boots) so the texture
gives a deformation network something to lock on to. Each part is drawn once as an RGBA
sprite in the reference (rest) pose, supersampled 4x and area-downsampled for smooth edges.

A frame is a pose: every part's sprite warped by its own 2x3 affine matrix ``A[n, k]``
(reference pixels -> frame n pixels, continuous coordinates, docs/CONVENTIONS.md), composited
back to front. Child parts rotate about hinge points placed at the centroid of the overlap of
parent and child masks (where the puppet builder puts its joints). So a template point ``p``
of part k lands in frame n at ``A[n, k] @ [p, 1]`` exactly, and correspondences between any
two frames are known. Parts are rigid per frame, up to the optional global scale and the
``squash`` effect (a non-uniform scale of the head, still affine).

Poses: a walk cycle, a wave (both cyclic), and random poses within joint limits, plus an
optional global translation / rotation / small scale of the whole character.

Effects that a warp of one texture cannot express (``SynthConfig.effects``):

- ``shading``: per-frame lighting (a directional gradient, brightness and a warm/cool tint);
- ``outline``: per-frame outline width (the outline grows inwards, masks are unchanged);
- ``redraw``: the face is redrawn per frame (eyes open, shut, or surprised with an open mouth);
- ``squash``: a slight horizontal squash of the head (an out-of-plane turn), in ``A``.

Backgrounds: ``plain`` (frames are RGBA, transparent outside the character), ``clutter``
(random shapes, lines and blobs) or ``photo`` (smooth multi-octave noise on a sky / ground
gradient with film grain), both with a slow camera pan; those frames are RGB.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import atomic_dir, read_image, read_json, write_image, write_json

if TYPE_CHECKING:
    from neuralpuppet.data.frames import FrameSet
    from neuralpuppet.puppet.build import BuildSettings
    from neuralpuppet.puppet.model import Puppet

EFFECTS = ("shading", "outline", "redraw", "squash")
BACKGROUNDS = ("plain", "clutter", "photo")
GT_FORMAT = "neuralpuppet.synth_ground_truth"
GT_VERSION = 1
SUPERSAMPLE = 4

# (name, parent), back to front. "_l" / "_r" mean the image's left / right.
SKELETON: tuple[tuple[str, str | None], ...] = (
    ("tail", "torso"),
    ("arm_l_upper", "torso"),
    ("arm_l_lower", "arm_l_upper"),
    ("leg_l", "torso"),
    ("leg_r", "torso"),
    ("torso", None),
    ("ear_l", "head"),
    ("ear_r", "head"),
    ("head", "torso"),
    ("arm_r_upper", "torso"),
    ("arm_r_lower", "arm_r_upper"),
)
PART_NAMES = tuple(n for n, _ in SKELETON)
_IDX = {n: i for i, n in enumerate(PART_NAMES)}

# joint limits in degrees, relative to the rest pose; positive turns clockwise on screen (y down)
JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "tail": (-35, 35),
    "arm_l_upper": (-40, 135),
    "arm_l_lower": (-30, 110),
    "arm_r_upper": (-135, 40),
    "arm_r_lower": (-110, 30),
    "leg_l": (-35, 35),
    "leg_r": (-35, 35),
    "head": (-25, 25),
    "ear_l": (-20, 20),
    "ear_r": (-20, 20),
}

# ---- rest geometry, in units of the canvas side (x right, y down) ---------------------------
TORSO_C, TORSO_AX = (0.5, 0.575), (0.14, 0.165)
HEAD_C, HEAD_AX = (0.5, 0.31), (0.15, 0.13)
SHOULDER_L, ELBOW_L, WRIST_L = (0.405, 0.48), (0.30, 0.60), (0.255, 0.71)
HIP_L, ANKLE_L = (0.445, 0.68), (0.435, 0.84)
TAIL = ((0.60, 0.60), (0.65, 0.70), (0.68, 0.80), (0.78, 0.85), (0.86, 0.80))  # between leg and arm
EAR_L = ((0.375, 0.245), (0.35, 0.095), (0.47, 0.19))
ARM_W, FOREARM_W, LEG_W, TAIL_W = 0.065, 0.058, 0.08, 0.05


def _mirror(p):
    return (1.0 - p[0], p[1])


# keypoints: name -> (part, rest position in canvas units); hinges are added from the overlaps
_KEYPOINTS: tuple[tuple[str, str, tuple[float, float]], ...] = (
    ("head_top", "head", (HEAD_C[0], HEAD_C[1] - HEAD_AX[1])),
    ("eye_l", "head", (0.445, 0.30)),
    ("eye_r", "head", (0.555, 0.30)),
    ("ear_l_tip", "ear_l", EAR_L[1]),
    ("ear_r_tip", "ear_r", _mirror(EAR_L[1])),
    ("belly", "torso", (TORSO_C[0], TORSO_C[1] + 0.03)),
    ("hand_l", "arm_l_lower", (WRIST_L[0] - 0.005, WRIST_L[1] + 0.02)),
    ("hand_r", "arm_r_lower", _mirror((WRIST_L[0] - 0.005, WRIST_L[1] + 0.02))),
    ("foot_l", "leg_l", (ANKLE_L[0] - 0.02, ANKLE_L[1] + 0.035)),
    ("foot_r", "leg_r", _mirror((ANKLE_L[0] - 0.02, ANKLE_L[1] + 0.035))),
    ("tail_tip", "tail", TAIL[-1]),
)
# hinge keypoints (on the child part): child part -> keypoint name
_HINGE_KEYPOINTS = {"head": "neck", "arm_l_upper": "shoulder_l", "arm_r_upper": "shoulder_r",
                    "arm_l_lower": "elbow_l", "arm_r_lower": "elbow_r", "leg_l": "hip_l",
                    "leg_r": "hip_r", "tail": "tail_base"}

_PALETTES = (  # body, accent, trousers
    ((242, 140, 40), (60, 150, 200), (70, 90, 160)),
    ((70, 170, 160), (240, 110, 90), (90, 70, 130)),
    ((150, 100, 200), (250, 200, 60), (60, 120, 90)),
    ((120, 190, 80), (230, 90, 120), (150, 80, 50)),
    ((220, 80, 80), (70, 160, 220), (60, 60, 90)),
    ((80, 130, 220), (250, 160, 50), (180, 60, 70)),
)
OUTLINE = (32, 26, 40)
GLOVE = (250, 205, 60)
BOOT = (90, 55, 40)
CHEEK = (245, 130, 140)
EAR_INNER = (245, 160, 170)


@dataclass(frozen=True)
class SynthConfig:
    """Settings of a procedural character.

    Attributes:
        frames: number of posed frames N.
        size: side S of the square frames in pixels.
        seed: everything (colours, poses, effects, background) follows from it.
        effects: subset of :data:`EFFECTS`.
        background: one of :data:`BACKGROUNDS`.
        global_motion: translate, rotate (+-6 degrees) and scale (0.94..1.05) the whole
            character per frame.
        cyclic_fraction: share of the frames in cyclic motions (first a walk cycle, then a
            wave); the rest are random poses within the joint limits.
        period: frames per cycle of the cyclic motions.
        random_phases: draw each cyclic frame's phase at random instead of stepping it by
            1 / period, so that no two frames repeat a pose (regular phases repeat every
            ``period`` frames, and a random 70/30 split then tests on copies of training
            frames: the benchmarks use random phases).
        effects_follow_pose: the effects are set by the pose instead of drawn at random, as
            an animator's shading and redraws follow the motion: the light turns with the
            front arm and brightens with the left leg, the outline thickens as the back arm
            rises, the face shuts or opens as the head tilts, the head squashes with its tilt.
            Random effects cannot be told from a rendering of the pose alone, which is all the
            refinement network sees; these can.
    """

    frames: int = 64
    size: int = 128
    seed: int = 0
    effects: frozenset = frozenset()
    background: str = "plain"
    global_motion: bool = True
    cyclic_fraction: float = 0.6
    period: int = 12
    effects_follow_pose: bool = False
    random_phases: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "effects", frozenset(self.effects))
        if int(self.frames) < 1:
            raise InputError(f"synth: --frames must be >= 1, got {self.frames}")
        if int(self.size) < 16:
            raise InputError(f"synth: --size must be >= 16 pixels, got {self.size}")
        unknown = sorted(set(self.effects) - set(EFFECTS))
        if unknown:
            raise InputError(f"synth: unknown effect(s) {', '.join(unknown)} (choose from {', '.join(EFFECTS)})")
        if self.background not in BACKGROUNDS:
            raise InputError(f"synth: unknown background {self.background!r} (choose from {', '.join(BACKGROUNDS)})")
        if not 0.0 <= self.cyclic_fraction <= 1.0:
            raise InputError(f"synth: cyclic_fraction must lie in [0, 1], got {self.cyclic_fraction}")
        if int(self.period) < 2:
            raise InputError(f"synth: period must be >= 2 frames, got {self.period}")

    def to_dict(self) -> dict:
        return {"frames": int(self.frames), "size": int(self.size), "seed": int(self.seed),
                "effects": sorted(self.effects), "background": self.background,
                "global_motion": bool(self.global_motion), "cyclic_fraction": float(self.cyclic_fraction),
                "period": int(self.period), "effects_follow_pose": bool(self.effects_follow_pose),
                "random_phases": bool(self.random_phases)}


@dataclass(frozen=True, eq=False)
class SynthCharacter:
    """A generated character, in memory. K parts, N frames, P keypoints, S pixels.

    Attributes:
        config: the settings it was made with.
        part_names: (K,) back to front (draw order).
        parents: (K,) index of each part's parent, -1 for the root (torso).
        hinges: (K, 2) float64 rest position of each part's hinge (root: its centre), pixels.
        reference: (S, S, 4) uint8 RGBA rest pose, transparent background.
        sprites: (K, S, S, 4) uint8 straight RGBA of each part alone at rest.
        part_masks: (K, S, S) bool amodal part masks at rest (sprite alpha >= 128).
        frames: (N, S, S, 3) uint8 frames composited over their background.
        alpha: (N, S, S) uint8 coverage of the character in each frame.
        character: (N, S, S, 4) uint8 straight RGBA of the character alone (no background).
        labels: (N, S, S) uint8 visible part label maps: i + 1 for part i, 0 background.
        affines: (N, K, 2, 3) float64; reference pixels of part k -> frame n pixels.
        keypoint_names: (P,); keypoint_parts: (P,) int64 part of each keypoint.
        keypoints_rest: (P, 2) float64 in reference pixels.
        keypoints: (N, P, 2) float64 in frame pixels.
        keypoint_visible: (N, P) bool, the keypoint's own part is the visible one there.
        motions: (N,) "walk", "wave" or "random".
        frame_info: (N,) per-frame settings (global motion, effects), JSON-serialisable.
    """

    config: SynthConfig
    part_names: tuple[str, ...]
    parents: tuple[int, ...]
    hinges: np.ndarray
    reference: np.ndarray
    sprites: np.ndarray
    part_masks: np.ndarray
    frames: np.ndarray
    alpha: np.ndarray
    character: np.ndarray
    labels: np.ndarray
    affines: np.ndarray
    keypoint_names: tuple[str, ...]
    keypoint_parts: np.ndarray
    keypoints_rest: np.ndarray
    keypoints: np.ndarray
    keypoint_visible: np.ndarray
    motions: tuple[str, ...]
    frame_info: tuple[dict, ...] = field(default_factory=tuple)

    def build_puppet(self, settings: BuildSettings | None = None) -> Puppet:
        """The character's puppet (paper 3.1), built from its own rest part masks and draw order.

        Args:
            settings: :class:`~neuralpuppet.puppet.build.BuildSettings` (default settings if None).

        Returns:
            :class:`~neuralpuppet.puppet.model.Puppet`; its vertices are in reference pixels.
        """
        from neuralpuppet.puppet.build import build_puppet_from_masks

        return build_puppet_from_masks(self.reference, list(zip(self.part_names, self.part_masks)), settings)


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
        return _unpremultiply(small)


def _unpremultiply(premult: np.ndarray) -> np.ndarray:
    """(..., 4) float32 premultiplied RGBA in [0, 1] -> (..., 4) uint8 straight RGBA."""
    out = np.empty(premult.shape, np.float32)
    a = premult[..., 3:4]
    np.multiply(premult[..., :3], 255.0 / np.maximum(a, 1e-6), out=out[..., :3])  # ~0 where a ~ 0
    np.multiply(a, 255.0, out=out[..., 3:4])
    np.clip(out, 0, 255, out=out)
    return np.rint(out, out=out).astype(np.uint8)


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


# ---------------------------------------------------------------------------------------------
# poses
# ---------------------------------------------------------------------------------------------
def _rot(deg: float, about) -> np.ndarray:
    t = np.deg2rad(deg)
    c, s = np.cos(t), np.sin(t)
    x, y = about
    return np.array([[c, -s, x - c * x + s * y], [s, c, y - s * x - c * y], [0, 0, 1.0]])


def _scale(sx: float, sy: float, about) -> np.ndarray:
    x, y = about
    return np.array([[sx, 0, x - sx * x], [0, sy, y - sy * y], [0, 0, 1.0]])


def _translate(dx: float, dy: float) -> np.ndarray:
    return np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]])


def _pose_effects(cfg: SynthConfig, poses, outline_scale, faces, squash, light):
    """Effect settings as functions of the pose (see ``SynthConfig.effects_follow_pose``)."""
    ang = {k: np.array([p[k] for p in poses], np.float64) for k in ("arm_r_upper", "arm_l_upper", "leg_l", "head", "tail")}
    outline_scale, faces, squash, light = outline_scale.copy(), list(faces), squash.copy(), light.copy()
    if "outline" in cfg.effects:
        outline_scale = np.where(ang["arm_l_upper"] < 20, 0.5, np.where(ang["arm_l_upper"] < 70, 1.0, 1.6))
    if "redraw" in cfg.effects:
        faces = ["shut" if h < -8 else "surprised" if h > 10 else "open" for h in ang["head"]]
    if "squash" in cfg.effects:
        squash = 1.0 - 0.2 * np.clip(np.abs(ang["head"]) / 25.0, 0.0, 1.0)
    light[:, 0] = np.pi / 2 + np.deg2rad(2.0 * ang["arm_r_upper"])  # direction
    light[:, 1] = 0.25  # strength
    light[:, 2] = 0.97 + 0.1 * np.sin(np.deg2rad(3.0 * ang["leg_l"]))  # brightness
    light[:, 3] = 0.05 * np.sin(np.deg2rad(3.0 * ang["tail"]))  # warm / cool tint
    return outline_scale, faces, squash, light


def _poses(cfg: SynthConfig, rng: np.random.Generator) -> tuple[list[dict[str, float]], list[str]]:
    """Per frame: joint angles (degrees) per part, and the motion's name."""
    N = int(cfg.frames)
    n_cyc = int(round(cfg.cyclic_fraction * N))
    n_walk = int(round(n_cyc * 2 / 3)) if n_cyc > 1 else n_cyc
    poses, motions = [], []
    P = float(cfg.period)
    # random phases come from their own generator, so the rest of the character is unchanged
    phase = (np.random.default_rng([int(cfg.seed), 7]).uniform(0, P, N) if cfg.random_phases
             else np.arange(N, dtype=np.float64))
    for n in range(N):
        a = {k: 0.0 for k in JOINT_LIMITS}
        if n < n_walk:
            ph = 2 * np.pi * phase[n] / P
            s = np.sin(ph)
            a.update(leg_l=28 * s, leg_r=-28 * s, arm_l_upper=-30 * s, arm_r_upper=-30 * s,
                     arm_l_lower=25 + 15 * s, arm_r_lower=-25 + 15 * s, head=4 * np.sin(2 * ph),
                     tail=25 * np.sin(ph + 1.0), ear_l=8 * np.sin(2 * ph), ear_r=-8 * np.sin(2 * ph))
            motions.append("walk")
        elif n < n_cyc:
            ph = 2 * np.pi * (phase[n] - (0 if cfg.random_phases else n_walk)) / P
            a.update(arm_r_upper=-120 + 8 * np.sin(ph), arm_r_lower=-45 + 40 * np.sin(2 * ph),
                     arm_l_upper=10, arm_l_lower=20, head=-8 + 6 * np.sin(ph), tail=15 * np.sin(ph),
                     ear_l=10 * np.sin(2 * ph), ear_r=10 * np.sin(2 * ph))
            motions.append("wave")
        else:
            for k, (lo, hi) in JOINT_LIMITS.items():
                a[k] = float(rng.uniform(lo, hi))
            motions.append("random")
        poses.append(a)
    return poses, motions


def _compose_affines(hinges: np.ndarray, poses, globals_, squash, size: int) -> np.ndarray:
    """(N, K, 2, 3) affine matrices from joint angles, hierarchically."""
    N, K = len(poses), len(PART_NAMES)
    out = np.zeros((N, K, 2, 3))
    parent = [(_IDX[p] if p else -1) for _, p in SKELETON]
    order = _topological_order(parent)
    for n in range(N):
        full = [None] * K
        for k in order:
            name = PART_NAMES[k]
            if parent[k] < 0:
                dx, dy, rot, sc = globals_[n]
                c = hinges[k]
                m = _translate(dx, dy) @ _rot(rot, c) @ _scale(sc, sc, c)
            else:
                m = full[parent[k]] @ _rot(poses[n][name], hinges[k])
                if name == "head" and squash[n] != 1.0:
                    m = m @ _scale(squash[n], 1.0, np.asarray(HEAD_C) * size)
            full[k] = m
        out[n] = np.stack([f[:2] for f in full])
    return out


def _topological_order(parent: list[int]) -> list[int]:
    order, seen = [], set()

    def visit(k):
        if k in seen:
            return
        if parent[k] >= 0:
            visit(parent[k])
        seen.add(k)
        order.append(k)

    for k in range(len(parent)):
        visit(k)
    return order


# ---------------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------------
def _premult(sprite: np.ndarray) -> np.ndarray:
    f = sprite.astype(np.float32) / 255.0
    f[..., :3] *= f[..., 3:4]
    return f


def _index_matrix(A: np.ndarray) -> np.ndarray:
    """A 2x3 map of continuous pixel coordinates, as the cv2 map of pixel indices."""
    M = A.astype(np.float64).copy()
    M[:, 2] = A[:, :2] @ np.array([0.5, 0.5]) + A[:, 2] - 0.5
    return M


def _render_one(premult_sprites, A: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Warp K premultiplied sprites by A (K, 2, 3), back to front.

    Returns:
        (S, S, 4) float32 premultiplied RGBA, (S, S) uint8 visible labels (k + 1, 0 empty).
    """
    S = int(size)
    acc = np.zeros((S, S, 4), np.float32)
    labels = np.zeros((S, S), np.uint8)
    for k, spr in enumerate(premult_sprites):
        w = cv2.warpAffine(spr, _index_matrix(A[k]), (S, S), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        a = w[..., 3:4]
        acc *= 1.0 - a
        acc += w
        labels[a[..., 0] >= 0.5] = k + 1
    return acc, labels


def render_parts(sprites: np.ndarray, affines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Warp part sprites by per-frame affines and composite them back to front.

    Args:
        sprites: (K, S, S, 4) uint8 straight RGBA, one per part, in reference pixels.
        affines: (N, K, 2, 3) or (K, 2, 3) float; reference pixels -> frame pixels.

    Returns:
        rgba: (N, S, S, 4) uint8 straight RGBA frames (transparent background).
        labels: (N, S, S) uint8 visible part labels (k + 1, 0 background).
    """
    sprites = np.asarray(sprites)
    A = np.asarray(affines, dtype=np.float64)
    if A.ndim == 3:
        A = A[None]
    if sprites.ndim != 4 or sprites.shape[3] != 4 or sprites.dtype != np.uint8:
        raise InputError(f"render_parts: sprites must be (K, S, S, 4) uint8, got {sprites.shape} {sprites.dtype}")
    if A.shape[1:] != (len(sprites), 2, 3):
        raise InputError(f"render_parts: affines must be (N, {len(sprites)}, 2, 3), got {A.shape}")
    S = sprites.shape[1]
    pm = [_premult(s) for s in sprites]
    rgba = np.empty((len(A), S, S, 4), np.uint8)
    labels = np.empty((len(A), S, S), np.uint8)
    for n in range(len(A)):
        acc, labels[n] = _render_one(pm, A[n], S)
        rgba[n] = _unpremultiply(acc)
    return rgba, labels


# ---------------------------------------------------------------------------------------------
# backgrounds
# ---------------------------------------------------------------------------------------------
def _pan(N: int, rng: np.random.Generator, amount: int) -> np.ndarray:
    """(N, 2) int offsets of a slow random camera pan within [0, 2 * amount]."""
    if N == 1 or amount == 0:
        return np.full((N, 2), amount, np.int64)
    steps = rng.normal(0, 1, size=(N, 2)).cumsum(axis=0)
    steps -= steps.mean(axis=0)
    steps /= max(np.abs(steps).max(), 1e-9)
    return np.clip(np.rint(amount + amount * steps), 0, 2 * amount).astype(np.int64)


def _clutter(size: int, rng: np.random.Generator) -> np.ndarray:
    M = size * 2
    base = rng.uniform(150, 230, size=3)
    img = np.empty((M, M, 3), np.uint8)
    img[:] = base.astype(np.uint8)
    for _ in range(int(rng.integers(25, 40))):
        col = tuple(int(v) for v in rng.uniform(40, 250, size=3))
        kind = rng.integers(0, 4)
        c = tuple(int(v) for v in rng.uniform(0, M, size=2))
        r = int(rng.uniform(0.03, 0.2) * M)
        if kind == 0:
            cv2.circle(img, c, r, col, -1, cv2.LINE_AA)
        elif kind == 1:
            d = tuple(int(v) for v in (c[0] + rng.uniform(-1, 1) * r * 2, c[1] + rng.uniform(-1, 1) * r * 2))
            cv2.rectangle(img, c, d, col, -1, cv2.LINE_AA)
        elif kind == 2:
            d = tuple(int(v) for v in rng.uniform(0, M, size=2))
            cv2.line(img, c, d, col, int(rng.integers(1, max(2, M // 40))), cv2.LINE_AA)
        else:
            pts = (np.asarray(c) + rng.uniform(-r, r, size=(int(rng.integers(3, 6)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def _photo(size: int, rng: np.random.Generator) -> np.ndarray:
    S = size
    noise = np.zeros((S, S), np.float32)
    amp = 1.0
    for octave in (3, 6, 12, 24, 48):
        if octave > S:
            break
        g = rng.normal(0, 1, size=(octave, octave)).astype(np.float32)
        noise += amp * cv2.resize(g, (S, S), interpolation=cv2.INTER_CUBIC)
        amp *= 0.55
    noise /= max(np.abs(noise).max(), 1e-6)
    y = np.linspace(0, 1, S, dtype=np.float32)[:, None, None]
    sky = rng.uniform([120, 160, 200], [180, 210, 250]).astype(np.float32)
    ground = rng.uniform([70, 90, 40], [140, 150, 100]).astype(np.float32)
    horizon = rng.uniform(0.45, 0.65)
    t = 1.0 / (1.0 + np.exp(-(y - horizon) / 0.04))
    img = sky * (1 - t) + ground * t
    img = img + noise[..., None] * np.array([28, 26, 22], np.float32)
    r = np.hypot(*np.meshgrid(np.linspace(-1, 1, S), np.linspace(-1, 1, S)))
    img *= (1.0 - 0.25 * np.clip(r - 0.4, 0, None))[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def _backgrounds(cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray | None:
    """(N, S, S, 3) float32 backgrounds in [0, 1], or None for plain."""
    if cfg.background == "plain":
        return None
    S, N = int(cfg.size), int(cfg.frames)
    amount = max(1, S // 16)
    big = (_clutter if cfg.background == "clutter" else _photo)(S + 2 * amount, rng)
    offs = _pan(N, rng, amount)
    out = np.empty((N, S, S, 3), np.float32)
    for n, (ox, oy) in enumerate(offs):
        out[n] = big[oy:oy + S, ox:ox + S].astype(np.float32) / 255.0
    if cfg.background == "photo":
        out += rng.normal(0, 0.012, size=out.shape).astype(np.float32)  # film grain
        np.clip(out, 0, 1, out=out)
    return out


# ---------------------------------------------------------------------------------------------
# the generator
# ---------------------------------------------------------------------------------------------
def _hinges(sprites_hi: dict[str, np.ndarray], size: int) -> np.ndarray:
    """(K, 2) hinge of each part: centroid of the overlap of its mask and its parent's."""
    K = len(PART_NAMES)
    h = np.zeros((K, 2))
    for k, (name, par) in enumerate(SKELETON):
        m = sprites_hi[name]
        if par is None:
            ys, xs = np.nonzero(m)
        else:
            ys, xs = np.nonzero(m & sprites_hi[par])
            if len(xs) == 0:  # pragma: no cover - geometry is fixed and tested
                raise InputError(f"synth: parts {name} and {par} do not overlap at size {size}")
        h[k] = ((xs.mean() + 0.5) / SUPERSAMPLE, (ys.mean() + 0.5) / SUPERSAMPLE)
    return h


def _silhouettes_hi(size: int) -> dict[str, np.ndarray]:
    """Binary part masks at 4x (for the hinges), drawn without detail."""
    out = {}
    for name in PART_NAMES:
        L = _Layer(size)
        side = -1.0 if (name.endswith("_r") or "_r_" in name) else 1.0

        def X(p):
            return p if side > 0 else _mirror(p)

        if name == "torso":
            m = L.ellipse(TORSO_C, TORSO_AX)
        elif name == "head":
            m = np.maximum(L.capsule([(HEAD_C[0], HEAD_C[1] + 0.05), (HEAD_C[0], 0.47)], 0.085), L.ellipse(HEAD_C, HEAD_AX))
        elif name.startswith("ear"):
            m = L.polygon([X(p) for p in EAR_L])
        elif name.endswith("upper"):
            m = L.capsule([X(SHOULDER_L), X(ELBOW_L)], ARM_W)
        elif name.endswith("lower"):
            m = np.maximum(L.capsule([X(ELBOW_L), X(WRIST_L)], FOREARM_W),
                           L.ellipse(X((WRIST_L[0] - 0.005, WRIST_L[1] + 0.02)), (0.04, 0.04)))
        elif name.startswith("leg"):
            m = np.maximum(L.capsule([X(HIP_L), X(ANKLE_L)], LEG_W),
                           L.ellipse(X((ANKLE_L[0] - 0.02, ANKLE_L[1] + 0.035)), (0.062, 0.034)))
        else:
            m = L.capsule(TAIL, TAIL_W)
        out[name] = m >= 0.5
    return out


def synthesize(config: SynthConfig | None = None) -> SynthCharacter:
    """Generate a character and its posed frames with full ground truth (see the module doc)."""
    cfg = config or SynthConfig()
    S, N, K = int(cfg.size), int(cfg.frames), len(PART_NAMES)
    # independent streams, so the poses do not change when effects or backgrounds are switched
    r_look, r_pose, r_fx, r_bg = (np.random.default_rng(s) for s in np.random.SeedSequence(int(cfg.seed)).spawn(4))
    palette = _PALETTES[int(r_look.integers(len(_PALETTES)))]
    base_w = max(1.6 / (SUPERSAMPLE * S), 0.011)  # outline width, canvas units (>= ~0.4 px)

    # per-frame effect settings
    outline_scale = np.ones(N)
    faces = ["open"] * N
    squash = np.ones(N)
    if "outline" in cfg.effects:
        outline_scale = r_fx.choice(np.array([0.5, 1.0, 1.6]), size=N)
    if "redraw" in cfg.effects:
        faces = [str(f) for f in r_fx.choice(["open", "shut", "surprised"], size=N, p=[0.55, 0.3, 0.15])]
    if "squash" in cfg.effects:
        squash = np.where(r_fx.random(N) < 0.7, r_fx.uniform(0.78, 0.95, size=N), 1.0)
    light = np.stack([r_fx.uniform(0, 2 * np.pi, N), r_fx.uniform(0.1, 0.3, N),
                      r_fx.uniform(0.88, 1.08, N), r_fx.uniform(-0.06, 0.06, N)], axis=1)

    # sprites: one per (part, outline width, face) actually used
    cache: dict[tuple, np.ndarray] = {}

    def sprite(name, osc, face):
        key = (name, float(osc), face if name == "head" else "open")
        if key not in cache:
            cache[key] = _draw_part(name, S, palette, base_w * osc, key[2])
        return cache[key]

    rest = np.stack([sprite(n, 1.0, "open") for n in PART_NAMES])  # (K, S, S, 4)
    hinges = _hinges(_silhouettes_hi(S), S)
    hinges[_IDX["torso"]] = np.asarray(TORSO_C) * S

    poses, motions = _poses(cfg, r_pose)
    if cfg.effects_follow_pose:
        outline_scale, faces, squash, light = _pose_effects(cfg, poses, outline_scale, faces, squash, light)
    if cfg.global_motion:
        g = np.stack([r_pose.uniform(-0.06, 0.06, N) * S, r_pose.uniform(-0.04, 0.04, N) * S,
                      r_pose.uniform(-6, 6, N), r_pose.uniform(0.94, 1.05, N)], axis=1)
        walk = np.array([m == "walk" for m in motions])
        if walk.any():  # walking: drift sideways and bob
            t = np.arange(N)[walk]
            g[walk, 0] = (t / max(1, walk.sum() - 1) - 0.5) * 0.1 * S
            g[walk, 1] = -np.abs(np.sin(2 * np.pi * t / cfg.period)) * 0.02 * S
            g[walk, 2] = 0.0
            g[walk, 3] = 1.0
    else:
        g = np.tile([0.0, 0.0, 0.0, 1.0], (N, 1))
    affines = _compose_affines(hinges, poses, g, squash, S)  # (N, K, 2, 3)

    # render
    pm_cache: dict[tuple, np.ndarray] = {}

    def pm(name, osc, face):
        key = (name, float(osc), face if name == "head" else "open")
        if key not in pm_cache:
            pm_cache[key] = _premult(sprite(name, osc, face))
        return pm_cache[key]

    char = np.empty((N, S, S, 4), np.float32)
    labels = np.empty((N, S, S), np.uint8)
    for n in range(N):
        sprites_n = [pm(name, outline_scale[n], faces[n]) for name in PART_NAMES]
        char[n], labels[n] = _render_one(sprites_n, affines[n], S)
    if "shading" in cfg.effects:
        yy, xx = np.mgrid[0:S, 0:S].astype(np.float32) + 0.5
        centre = affines[:, _IDX["torso"]] @ np.append(hinges[_IDX["torso"]], 1.0)  # (N, 2)
        d = ((xx[None] - centre[:, 0, None, None]) * np.cos(light[:, 0])[:, None, None]
             + (yy[None] - centre[:, 1, None, None]) * np.sin(light[:, 0])[:, None, None]) / (0.35 * S)
        f = np.clip(1.0 + light[:, 1, None, None] * d, 0.7, 1.3) * light[:, 2, None, None]
        tint = 1.0 + light[:, 3, None] * np.array([1.0, 0.0, -1.0])  # (N, 3) warm / cool
        rgb = char[..., :3] * f[..., None].astype(np.float32) * tint[:, None, None, :].astype(np.float32)
        char[..., :3] = np.minimum(rgb, char[..., 3:4])  # premultiplied colour cannot exceed alpha
    bgs = _backgrounds(cfg, r_bg)
    a = char[..., 3:4]
    comp = char[..., :3] + (1.0 - a) * (1.0 if bgs is None else bgs)
    frames = np.clip(np.rint(comp * 255.0), 0, 255).astype(np.uint8)
    alpha = np.clip(np.rint(a[..., 0] * 255.0), 0, 255).astype(np.uint8)

    # reference and ground truth
    ref_acc, _ = _render_one([_premult(s) for s in rest], np.tile(np.eye(2, 3), (K, 1, 1)), S)
    reference = _unpremultiply(ref_acc)
    kp_names, kp_parts, kp_rest = [], [], []
    for name, part, p in _KEYPOINTS:
        kp_names.append(name)
        kp_parts.append(_IDX[part])
        kp_rest.append(np.asarray(p) * S)
    for part, name in _HINGE_KEYPOINTS.items():
        kp_names.append(name)
        kp_parts.append(_IDX[part])
        kp_rest.append(hinges[_IDX[part]])
    kp_parts = np.asarray(kp_parts, np.int64)
    kp_rest = np.asarray(kp_rest, np.float64)
    A = affines[:, kp_parts]  # (N, P, 2, 3)
    keypoints = np.einsum("npij,pj->npi", A[..., :2], kp_rest) + A[..., 2]
    cols = np.clip(np.floor(keypoints[..., 0]).astype(int), 0, S - 1)
    rows = np.clip(np.floor(keypoints[..., 1]).astype(int), 0, S - 1)
    inside = (keypoints >= 0).all(-1) & (keypoints < S).all(-1)
    visible = inside & (labels[np.arange(N)[:, None], rows, cols] == kp_parts[None] + 1)

    info = tuple(
        {"motion": motions[n], "global": {"dx": float(g[n, 0]), "dy": float(g[n, 1]), "rotation": float(g[n, 2]),
                                          "scale": float(g[n, 3])},
         "angles": {k: float(v) for k, v in poses[n].items()},
         "outline_scale": float(outline_scale[n]), "face": faces[n], "head_squash": float(squash[n]),
         "light": ({"angle": float(light[n, 0]), "strength": float(light[n, 1]), "brightness": float(light[n, 2]),
                    "tint": float(light[n, 3])} if "shading" in cfg.effects else None)}
        for n in range(N))
    return SynthCharacter(
        config=cfg, part_names=PART_NAMES, parents=tuple((_IDX[p] if p else -1) for _, p in SKELETON),
        hinges=hinges, reference=reference, sprites=rest, part_masks=rest[..., 3] >= 128,
        frames=frames, alpha=alpha, character=_unpremultiply(char), labels=labels, affines=affines, keypoint_names=tuple(kp_names),
        keypoint_parts=kp_parts, keypoints_rest=kp_rest, keypoints=keypoints, keypoint_visible=visible,
        motions=tuple(motions), frame_info=info)


# ---------------------------------------------------------------------------------------------
# on disk
# ---------------------------------------------------------------------------------------------
def write_character(char: SynthCharacter, out_dir, force: bool = False) -> Path:
    """Write a character folder (atomically: it appears complete or not at all).

    Layout::

        reference.png        RGBA rest pose
        parts/00_tail.png    amodal part masks (0/255), numeric prefix = draw order, back to front
        order.txt            part names back to front, one a line
        frames/frame_0000.png  RGBA (plain background) or RGB frames
        masks/frame_0000.png   visible label maps: i + 1 = i-th part in draw order, 0 background
        ground_truth.json    parts, parents, hinges, per-frame per-part affines, keypoints

    ``neuralpuppet puppet build --image reference.png --parts parts/`` takes the first two.
    """
    out_dir = Path(out_dir)
    N = len(char.frames)
    rgba = char.config.background == "plain"
    with atomic_dir(out_dir, force=force) as tmp:
        write_image(tmp / "reference.png", char.reference)
        for k, name in enumerate(char.part_names):
            write_image(tmp / "parts" / f"{k:02d}_{name}.png", char.part_masks[k].astype(np.uint8) * 255)
        (tmp / "order.txt").write_text("\n".join(char.part_names) + "\n")
        frames = char.character if rgba else char.frames
        files = []
        for n in range(N):
            fname = f"frame_{n:04d}.png"
            write_image(tmp / "frames" / fname, frames[n])
            write_image(tmp / "masks" / fname, char.labels[n])
            files.append(f"frames/{fname}")
        S = int(char.config.size)
        doc = {
            "format": GT_FORMAT,
            "version": GT_VERSION,
            "generator": "neuralpuppet synth",
            "config": char.config.to_dict(),
            "image_size": [S, S],
            "parts": list(char.part_names),
            "parents": list(char.parents),
            "hinges": char.hinges.tolist(),
            "keypoint_names": list(char.keypoint_names),
            "keypoint_parts": char.keypoint_parts.tolist(),
            "keypoints_rest": char.keypoints_rest.tolist(),
            "frames": [
                {"file": files[n], "mask": files[n].replace("frames/", "masks/"),
                 "affines": char.affines[n].tolist(), "keypoints": char.keypoints[n].tolist(),
                 "keypoint_visible": char.keypoint_visible[n].astype(int).tolist(), **char.frame_info[n]}
                for n in range(N)
            ],
        }
        write_json(tmp / "ground_truth.json", doc)
    return out_dir


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Ground truth of a character folder written by :func:`write_character`.

    Attributes:
        folder: the character folder.
        part_names: (K,) back to front; parents: (K,) (-1 root); hinges: (K, 2) rest pixels.
        image_size: (W, H).
        affines: (N, K, 2, 3) float64, reference pixels of part k -> frame n pixels.
        keypoint_names, keypoint_parts (P,), keypoints_rest (P, 2), keypoints (N, P, 2),
        keypoint_visible (N, P) bool.
        frame_files, mask_files: (N,) paths relative to ``folder``.
        frame_info: (N,) per-frame dicts (motion, global motion, effects).
    """

    folder: Path
    part_names: tuple[str, ...]
    parents: tuple[int, ...]
    hinges: np.ndarray
    image_size: tuple[int, int]
    affines: np.ndarray
    keypoint_names: tuple[str, ...]
    keypoint_parts: np.ndarray
    keypoints_rest: np.ndarray
    keypoints: np.ndarray
    keypoint_visible: np.ndarray
    frame_files: tuple[str, ...]
    mask_files: tuple[str, ...]
    frame_info: tuple[dict, ...]
    config: dict

    def __len__(self) -> int:
        return len(self.affines)

    def map_points(self, frame_index: int, points_ref_px: np.ndarray, part_index: np.ndarray) -> np.ndarray:
        """Where template points land in a frame.

        Args:
            frame_index: n.
            points_ref_px: (M, 2) rest positions in reference pixels.
            part_index: (M,) int part of each point (or one int for all).

        Returns:
            (M, 2) float64 positions in frame n pixels: ``A[n, part] @ [p, 1]``.
        """
        n = int(frame_index)
        if not -len(self) <= n < len(self):
            raise InputError(f"frame index {frame_index} out of range (the character has {len(self)} frames)")
        p = np.asarray(points_ref_px, dtype=np.float64).reshape(-1, 2)
        k = np.broadcast_to(np.asarray(part_index, dtype=np.int64), (len(p),))
        if len(k) and (k.min() < 0 or k.max() >= len(self.part_names)):
            raise InputError(f"part index out of range [0, {len(self.part_names)})")
        A = self.affines[n, k]  # (M, 2, 3)
        return np.einsum("mij,mj->mi", A[..., :2], p) + A[..., 2]

    def map_between(self, i: int, j: int, points_i: np.ndarray, part_index: np.ndarray) -> np.ndarray:
        """Corresponding points: (M, 2) points of frame i on the given parts -> frame j pixels."""
        p = np.asarray(points_i, dtype=np.float64).reshape(-1, 2)
        k = np.broadcast_to(np.asarray(part_index, dtype=np.int64), (len(p),))
        A = self.affines[int(i), k]  # (M, 2, 3)
        rest = np.einsum("mij,mj->mi", np.linalg.inv(A[..., :2]), p - A[..., 2])
        return self.map_points(j, rest, k)

    def frame(self, n: int) -> np.ndarray:
        """(S, S, 4) or (S, S, 3) uint8 frame n as stored."""
        return read_image(self.folder / self.frame_files[n], "raw")

    def labels(self, n: int) -> np.ndarray:
        """(S, S) uint8 visible label map of frame n."""
        return read_image(self.folder / self.mask_files[n], "raw")


def load_ground_truth(folder) -> GroundTruth:
    """Read ``folder/ground_truth.json``.

    Raises:
        InputError: missing, corrupt, or of another format or version.
    """
    folder = Path(folder)
    path = folder / "ground_truth.json"
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != GT_FORMAT:
        raise InputError(f"{path}: not a neuralpuppet synth ground-truth file")
    if doc.get("version") != GT_VERSION:
        raise InputError(f"{path}: ground-truth version {doc.get('version')} is not supported (expected {GT_VERSION})")
    try:
        K = len(doc["parts"])
        frames = doc["frames"]
        P = len(doc["keypoint_names"])
        info_keys = ("motion", "global", "angles", "outline_scale", "face", "head_squash", "light")
        return GroundTruth(
            folder=folder,
            part_names=tuple(doc["parts"]),
            parents=tuple(int(p) for p in doc["parents"]),
            hinges=np.asarray(doc["hinges"], np.float64).reshape(K, 2),
            image_size=(int(doc["image_size"][0]), int(doc["image_size"][1])),
            affines=np.asarray([f["affines"] for f in frames], np.float64).reshape(len(frames), K, 2, 3),
            keypoint_names=tuple(doc["keypoint_names"]),
            keypoint_parts=np.asarray(doc["keypoint_parts"], np.int64),
            keypoints_rest=np.asarray(doc["keypoints_rest"], np.float64).reshape(P, 2),
            keypoints=np.asarray([f["keypoints"] for f in frames], np.float64).reshape(len(frames), P, 2),
            keypoint_visible=np.asarray([f["keypoint_visible"] for f in frames], bool).reshape(len(frames), P),
            frame_files=tuple(f["file"] for f in frames),
            mask_files=tuple(f["mask"] for f in frames),
            frame_info=tuple({k: f.get(k) for k in info_keys} for f in frames),
            config=dict(doc.get("config", {})),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: incomplete ground truth ({exc.__class__.__name__}: {exc})") from None


def parse_effects(text: str | None) -> frozenset:
    """``"shading,outline"`` -> frozenset; empty or None -> no effects; ``"all"`` -> all."""
    if not text:
        return frozenset()
    items = [t.strip() for t in text.split(",") if t.strip()]
    if items == ["all"]:
        return frozenset(EFFECTS)
    unknown = [t for t in items if t not in EFFECTS]
    if unknown:
        raise InputError(f"--effects: unknown effect(s) {', '.join(unknown)} (choose from {', '.join(EFFECTS)}, or all)")
    return frozenset(items)


__all__ = ["EFFECTS", "BACKGROUNDS", "SynthConfig", "SynthCharacter", "GroundTruth", "synthesize",
           "render_parts", "write_character", "load_ground_truth", "parse_effects"]


def synth_frameset(char: SynthCharacter) -> FrameSet:
    """The character's frames as a :class:`~neuralpuppet.data.frames.FrameSet` on their own canvas.

    The frames are already square, so the canvas transform is the identity and the ground
    truth (``char.affines``) is directly in canvas pixels.
    """
    from neuralpuppet.data.frames import CanvasTransform, FrameSet

    N, S = len(char.frames), char.config.size
    return FrameSet(
        images=np.ascontiguousarray(char.frames[..., :3]),
        masks=np.ascontiguousarray(char.alpha.astype(np.uint8)),
        names=tuple(f"frame_{i:04d}.png" for i in range(N)),
        transform=CanvasTransform(scale=1.0, offset=(0.0, 0.0), canvas_size=S),
        source_sizes=((S, S),) * N,
        origins=((0, 0),) * N,
        mask_sources=("alpha",) * N,
        background=(255, 255, 255),
    )
