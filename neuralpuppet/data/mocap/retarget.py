"""A BVH clip retargeted onto a 2D character, as AnimatedDrawings' retargeter does.

Per frame of the clip (frame range of the motion config):

1. world positions of every BVH joint (forward kinematics by ``pybvh``), rotated so that up
   is +Y (a ``+z`` clip is turned by the cyclic permutation (x, y, z) -> (y, z, x));
2. the skeleton's forward direction: the mean of the unit vectors of the
   ``forward_perp_joint_vectors`` pairs (left -> right), crossed with up (``up x mean``);
3. the joints relative to the root, turned about Y so that forward is +X; then +Z is the
   skeleton's right and a viewer at +X sees its right on the image's left, as a drawing of a
   figure facing us shows it;
4. each projection group's plane: ``frontal`` (normal +X, image axes (-z, y)), ``sagittal``
   (normal +Z, image axes (x, y)), or ``pca``: the plane of the two principal components of
   the group's joints over all frames of the range, snapped to frontal or sagittal by the
   third component's cosine with +X and +Z;
5. for each mapped character joint, the direction of the projected BVH bone
   proximal -> distal on the distal joint's plane; the character bone ending at that joint
   turns to it (its length stays the character's);
6. depth of a joint: its distance along its plane's normal (larger = nearer the viewer); a
   body-part group's depth is the mean over its ``bvh_depth_drivers``; groups are drawn from
   the smallest depth to the largest;
7. the root's motion: per frame the root's displacement, on the offset group's plane (the
   skeleton's own forward axis for sagittal, its lateral axis for frontal; up for y), summed
   from the first frame and scaled by character / BVH length of the ``char_bvh_root_offset``
   chains.

Differences from AnimatedDrawings' code (which is not used here): the lateral axis of a
frontal root offset is the forward axis turned by the same rotation as the joints (its code
reflects it, which differs once the skeleton turns), and the clip's frames are sampled at
30 fps by the nearest BVH frame (its own player does the same per displayed frame).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuralpuppet.data.mocap.config import MotionConfig, RetargetConfig
from neuralpuppet.errors import InputError

#: output frame rate: the clip is sampled at this rate (nearest BVH frame)
FPS = 30.0


@dataclass(frozen=True, eq=False)
class Clip:
    """A BVH clip's joint world positions. F frames (the whole file), J joints.

    Attributes:
        path: the BVH file.
        joint_names: (J,) the BVH's joints (end sites left out), root first.
        positions: (F, J, 3) float64 world positions in the file's units and axes.
        frame_time: seconds per frame.
    """

    path: str
    joint_names: tuple[str, ...]
    positions: np.ndarray
    frame_time: float

    @property
    def name(self) -> str:
        return Path(self.path).stem

    def index(self, name: str) -> int:
        return self.joint_names.index(name)


def read_bvh(path: str | Path) -> Clip:
    """Read a BVH file with ``pybvh`` (MIT) and run its forward kinematics.

    Raises:
        InputError: missing or malformed file (one line: the file and what is wrong).
    """
    import pybvh

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: BVH file not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            bvh = pybvh.read_bvh_file(p, world_up="+y")  # the axis is ours to apply (motion config)
            pos = np.asarray(bvh.node_positions(), np.float64)  # (F, N, 3) joints and end sites
    except (ValueError, IndexError, KeyError, TypeError, UnicodeDecodeError, AttributeError) as exc:
        msg = " ".join(str(exc).split()) or exc.__class__.__name__
        raise InputError(f"{p}: not a valid BVH file ({msg})") from None
    keep = [i for i, n in enumerate(bvh.nodes) if not n.is_end_site()]
    names = tuple(bvh.nodes[i].name for i in keep)
    if pos.ndim != 3 or pos.shape[0] < 1 or not keep:
        raise InputError(f"{p}: not a valid BVH file (no motion frames)")
    pos = pos[:, keep]
    if not np.isfinite(pos).all():
        raise InputError(f"{p}: not a valid BVH file (non-finite joint positions)")
    return Clip(str(p), names, pos, float(bvh.frame_time))


@dataclass(frozen=True, eq=False)
class Retargeted:
    """What a clip gives a character, per output frame. N frames, M mapped joints, G groups.

    Attributes:
        bvh_frames: (N,) int64 BVH frame index (in the file) of each output frame.
        times: (N,) float64 seconds from the start of the range.
        mapped: (M,) character joints driven by the clip.
        directions: (N, M, 2) float64 unit directions in image axes (x right, y down) of the
            bones ending at ``mapped``; NaN where the projected BVH bone has no length.
        group_depth: (N, G) float64 mean depth of each body-part group (larger = in front).
        root_offset: (N, 2) float64 the root's motion in image axes, BVH units, unscaled.
        bvh_chain_length: the summed length of the root-offset BVH chains (BVH units).
        planes: projection group name -> "frontal" or "sagittal" (pca resolved).
    """

    bvh_frames: np.ndarray
    times: np.ndarray
    mapped: tuple[str, ...]
    directions: np.ndarray
    group_depth: np.ndarray
    root_offset: np.ndarray
    bvh_chain_length: float
    planes: dict


def frame_range(clip: Clip, motion: MotionConfig) -> tuple[int, int]:
    """(start, end) BVH frames of the motion config's range, end exclusive.

    Raises:
        InputError: the range lies outside the file or is empty.
    """
    F = len(clip.positions)
    start = motion.start
    end = F if motion.end is None else motion.end
    where = motion.path or "the motion config"
    if start < 0 or end > F or start >= end:
        raise InputError(f"{where}: frame range [{start}, {end}) lies outside {Path(clip.path).name}, which has "
                         f"{F} frames (start_frame_idx >= 0, start < end_frame_idx <= {F})")
    return start, end


def check_names(clip: Clip, retarget: RetargetConfig, motion: MotionConfig) -> None:
    """Every BVH joint the configs name is in the clip.

    Raises:
        InputError: naming the joint, the config field and the clip.
    """
    have = set(clip.joint_names)
    named = retarget.bvh_joints() + [(j, "forward_perp_joint_vectors") for pair in motion.forward_pairs for j in pair]
    for name, field in named:
        if name not in have:
            src = motion.path if field == "forward_perp_joint_vectors" else retarget.path
            raise InputError(f"{src}: {field} names BVH joint {name!r}, which {Path(clip.path).name} lacks "
                             f"(its joints: {', '.join(clip.joint_names[:8])}, ...)")
    grouped = {j for g in retarget.projection_groups for j in g.joints}
    for name, field in ([(v[1], f"char_joint_bvh_joints_mapping[{k}]") for k, v in retarget.mapping.items()]
                        + [(j, "char_bodypart_groups.bvh_depth_drivers") for g in retarget.depth_groups
                           for j in g.drivers]):
        if name not in grouped:
            raise InputError(f"{retarget.path}: {field} uses BVH joint {name!r}, which is in no "
                             "bvh_projection_bodypart_groups entry (its plane is unknown)")


def sample_frames(n_range: int, frame_time: float, frames: int | None) -> np.ndarray:
    """Indices into the range of the output frames: every 1/30 s (nearest BVH frame), or
    ``frames`` of them evenly over the range."""
    duration = (n_range - 1) * frame_time
    if frames is None:
        t = np.arange(int(np.floor(duration * FPS + 1e-9)) + 1) / FPS
    else:
        if frames < 1:
            raise InputError(f"--frames must be at least 1, got {frames}")
        t = np.linspace(0.0, duration, frames)
    return np.clip(np.rint(t / frame_time).astype(np.int64), 0, n_range - 1)


def _up_y(p: np.ndarray, up: str) -> np.ndarray:
    return p[..., [1, 2, 0]] if up == "+z" else p


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def retarget(clip: Clip, motion: MotionConfig, config: RetargetConfig, mapped: tuple[str, ...],
             frames: int | None = None) -> Retargeted:
    """Directions, depths and root motion of ``clip`` for the character joints ``mapped``
    (the config's mapping less those its runtime checks dropped).

    Raises:
        InputError: a joint the configs name is missing, a bad frame range.
    """
    check_names(clip, config, motion)
    start, end = frame_range(clip, motion)
    ft = motion.frame_time or clip.frame_time
    P = _up_y(clip.positions[start:end], motion.up)  # (F, J, 3), up +Y
    idx = {n: i for i, n in enumerate(clip.joint_names)}

    # forward: up x mean(unit(right - left)), per frame
    m = np.mean([_unit(P[:, idx[b]] - P[:, idx[a]]) for a, b in motion.forward_pairs], axis=0)  # (F, 3)
    fwd = _unit(np.stack([m[:, 2], np.zeros(len(m)), -m[:, 0]], -1))  # (F, 3)
    ang = np.arctan2(fwd[:, 2], fwd[:, 0])  # (F,)

    def face_x(v):  # turn (F, J, 3) about Y so that each frame's forward is +X
        x, y, z = v[..., 0], v[..., 1], v[..., 2]
        cc = np.cos(ang).reshape((-1,) + (1,) * (v.ndim - 2))
        ss = np.sin(ang).reshape((-1,) + (1,) * (v.ndim - 2))
        return np.stack([cc * x + ss * z, y, -ss * x + cc * z], -1)

    root = P[:, 0]  # the BVH root (first joint)
    Q = face_x(P - root[:, None])  # (F, J, 3)

    planes = {}
    for g in config.projection_groups:
        if g.method != "pca":
            planes[g.name] = g.method
            continue
        pts = Q[:, [idx[j] for j in g.joints]].reshape(-1, 3)
        pts = pts - pts.mean(0)
        _, vecs = np.linalg.eigh(pts.T @ pts)  # ascending eigenvalues
        pc3 = vecs[:, 0]
        planes[g.name] = "frontal" if abs(pc3[0]) > abs(pc3[2]) else "sagittal"
    joint_plane = {}
    for g in config.projection_groups:
        for j in g.joints:
            joint_plane.setdefault(j, planes[g.name])  # AnimatedDrawings: the last group wins; names are unique in practice

    keep = sample_frames(end - start, ft, frames)  # (N,) into the range
    Qn = Q[keep]
    dirs = np.full((len(keep), len(mapped), 2), np.nan)
    for k, name in enumerate(mapped):
        a, b = config.mapping[name]
        bone = Qn[:, idx[b]] - Qn[:, idx[a]]  # (N, 3)
        xy = np.stack([-bone[:, 2], bone[:, 1]], -1) if joint_plane[b] == "frontal" else bone[:, [0, 1]]
        xy = xy * np.array([1.0, -1.0])  # image axes: y down
        n = np.linalg.norm(xy, axis=-1, keepdims=True)
        dirs[:, k] = np.where(n > 1e-9, xy / np.maximum(n, 1e-12), np.nan)

    depth = np.zeros((len(keep), len(config.depth_groups)))
    for gi, g in enumerate(config.depth_groups):
        d = [Qn[:, idx[j], 0] if joint_plane[j] == "frontal" else Qn[:, idx[j], 2] for j in g.drivers]
        depth[:, gi] = np.mean(d, axis=0)

    # root motion on the offset group's plane, summed from the first frame of the range
    delta = np.zeros_like(root)
    delta[1:] = root[1:] - root[:-1]
    dr = face_x(delta[:, None])[:, 0]  # (F, 3) in each frame's facing axes
    horiz = dr[:, 0] if planes[config.offset_group] == "sagittal" else -dr[:, 2]
    off = np.cumsum(np.stack([horiz, -dr[:, 1]], -1), axis=0)  # (F, 2) image axes
    chain = 0.0
    for ch in config.offset_bvh_chains:
        for a, b in zip(ch[:-1], ch[1:]):
            chain += float(np.linalg.norm(P[0, idx[b]] - P[0, idx[a]]))
    return Retargeted(bvh_frames=keep + start, times=keep * ft, mapped=tuple(mapped), directions=dirs,
                      group_depth=depth, root_offset=off[keep], bvh_chain_length=chain, planes=planes)
