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

import numpy as np

from neuralpuppet.data.synth.backgrounds import _backgrounds, _photo  # noqa: F401 (_photo: tests)
from neuralpuppet.data.synth.design import (ANKLE_L, ARM_W, EAR_L, ELBOW_L, FOREARM_W, HEAD_AX, HEAD_C, HIP_L,
                                            LEG_W, PART_NAMES, SHOULDER_L, SKELETON, SUPERSAMPLE, TAIL, TAIL_W,
                                            TORSO_AX, TORSO_C, WRIST_L, _HINGE_KEYPOINTS, _IDX, _KEYPOINTS,
                                            _PALETTES, _mirror)
from neuralpuppet.data.synth.draw import _draw_part, _Layer
from neuralpuppet.data.synth.pose import _compose_affines, _pose_effects, _poses
from neuralpuppet.data.synth.render import _render_one, render_parts  # noqa: F401 (render_parts: API)
from neuralpuppet.errors import InputError
from neuralpuppet.utils.images import premultiply, unpremultiply
from neuralpuppet.utils.io import atomic_dir, read_image, read_json, write_image, write_json

if TYPE_CHECKING:
    from neuralpuppet.data.frames import FrameSet
    from neuralpuppet.puppet.build import BuildSettings
    from neuralpuppet.puppet.model import Puppet

EFFECTS = ("shading", "outline", "redraw", "squash")
BACKGROUNDS = ("plain", "clutter", "photo")
GT_FORMAT = "neuralpuppet.synth_ground_truth"
GT_VERSION = 1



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
            pm_cache[key] = premultiply(sprite(name, osc, face))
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
    ref_acc, _ = _render_one([premultiply(s) for s in rest], np.tile(np.eye(2, 3), (K, 1, 1)), S)
    reference = unpremultiply(ref_acc)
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
        frames=frames, alpha=alpha, character=unpremultiply(char), labels=labels, affines=affines, keypoint_names=tuple(kp_names),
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
    with atomic_dir(out_dir, force=force, kind="character") as tmp:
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
