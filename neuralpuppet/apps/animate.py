"""A trained puppet driven by motion capture (issue 35, section 3).

A BVH clip is retargeted onto the AnimatedDrawings character the puppet was built from (the
retargeting of :mod:`neuralpuppet.data.mocap`, which ``neuralpuppet synth --drawing`` moved
the drawing with), giving per clip frame the 2D position of every skeleton joint. Each joint
is a control point of the user-constrained deformation (paper section 4.2, Eq. 7-8): fixed to
the puppet's rest mesh at the joint's rest position (barycentric coordinates in the top-most
part under it), its target the retargeted joint. Each frame is one solve over the latent z
(:func:`~neuralpuppet.apps.constrain.constrained_deformation`), warm-started from the previous
frame's z so the animation stays smooth; the first frame starts from E(reference frame).

Coordinates. The joints come in the drawing's texture pixels; the synth recorded the framing
of its frames (``ground_truth.json``: frame = (texture - origin) * scale), and the run records
how frames map onto its canvas (:class:`~neuralpuppet.data.canvas.CanvasTransform`), so a
joint lands on the canvas exactly where the rest frame the puppet was built from shows it.

The baseline is what AnimatedDrawings does: a plain ARAP deformation
(:mod:`neuralpuppet.deform.arap_handles`) of the drawing's mesh (the synth's triangulation of
the mask, one piece) with the same joints as handles, hit exactly, with no learned prior.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from neuralpuppet.errors import InputError

if TYPE_CHECKING:
    from neuralpuppet.deform.stage import DeformationModel

#: joints whose rest positions lie closer than this (texture pixels) to an earlier joint are
#: one handle (AnimatedDrawings' skeletons put root and hip on one point)
SAME_POINT_PX = 0.5
#: how far outside the puppet a joint may lie, in canvas pixels, and still be held by the
#: nearest triangle (a hand drawn to the edge of the mask)
NEAR_PX = 1.5


@dataclass(frozen=True, eq=False)
class MocapClip:
    """A clip retargeted onto a drawing. T frames, J joints (after merging joints on one point).

    Attributes:
        name: the clip's name (the BVH file's stem).
        joint_names: (J,) the joints used as targets.
        rest_texture: (J, 2) float64 rest positions, texture pixels.
        joints_texture: (T, J, 2) float64 retargeted positions, texture pixels.
        times: (T,) seconds from the start of the clip's range.
        fps: frames per second of ``times``.
        character: the :class:`~neuralpuppet.data.mocap.config.Character`.
        parts: its :class:`~neuralpuppet.data.mocap.rig.Parts`; depth_groups: G.
    """

    name: str
    joint_names: tuple[str, ...]
    rest_texture: np.ndarray
    joints_texture: np.ndarray
    times: np.ndarray
    fps: float
    character: object
    parts: object
    depth_groups: int


def retarget_clip(drawing, bvh, retarget_cfg, motion_cfg=None, frames: int | None = None) -> MocapClip:
    """Retarget a BVH clip onto a drawing's skeleton, as ``synth --drawing`` does (its functions).

    Raises:
        InputError: a missing or malformed file, names the configs and the skeleton disagree on.
    """
    from neuralpuppet.data.mocap import chain_length
    from neuralpuppet.data.mocap.config import (find_motion_config, load_character, load_motion_config,
                                                load_retarget_config)
    from neuralpuppet.data.mocap.retarget import FPS, read_bvh, retarget
    from neuralpuppet.data.mocap.rig import body_parts, check_character_names, driven_joints, pose_skeleton

    if frames is not None and frames < 2:
        raise InputError(f"--frames must be at least 2, got {frames}")
    char = load_character(drawing)
    rcfg = load_retarget_config(retarget_cfg)
    motion_path = motion_cfg or find_motion_config(bvh)
    if motion_path is None:
        raise InputError(f"{bvh}: no motion config config/motion/{Path(bvh).stem}.yaml found above it; give one with --motion")
    mcfg = load_motion_config(motion_path)
    check_character_names(char, rcfg)
    driven = driven_joints(char, rcfg)
    parts = body_parts(char, rcfg, driven)
    clip = read_bvh(bvh)
    rt = retarget(clip, mcfg, rcfg, driven, frames)
    rest_pts = {n: char.rest[i] for i, n in enumerate(char.joint_names)}
    c_len = chain_length(rest_pts, rcfg.offset_char_chains)
    scale = c_len / rt.bvh_chain_length if rt.bvh_chain_length > 1e-9 else 0.0
    pose = pose_skeleton(char, driven, rt.directions, rt.root_offset * scale)
    keep = []
    for j in range(len(char.joint_names)):
        if all(np.hypot(*(char.rest[j] - char.rest[k])) >= SAME_POINT_PX for k in keep):
            keep.append(j)
    times = np.asarray(rt.times, float)
    span = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    fps = (len(times) - 1) / span if span > 1e-9 else FPS
    return MocapClip(clip.name, tuple(char.joint_names[j] for j in keep), char.rest[keep].copy(),
                     pose.joints[:, keep].copy(), times, fps, char, parts, len(rcfg.depth_groups))


@dataclass(frozen=True)
class SynthFraming:
    """How ``synth --drawing`` framed the drawing: frame pixel = (texture pixel - origin) * scale."""

    origin: tuple[float, float]
    scale: float
    size: tuple[int, int]
    joint_names: tuple[str, ...]
    rest_texture: np.ndarray  # (J, 2) the skeleton the synth used, texture pixels
    frames_dir: Path

    def to_frame(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, float) - np.asarray(self.origin)) * self.scale


def read_framing(ground_truth) -> SynthFraming:
    """The framing recorded in a ``synth --drawing`` character's ``ground_truth.json``."""
    path = Path(ground_truth)
    if not path.is_file():
        raise InputError(f"{path}: not found (the ground_truth.json `neuralpuppet synth --drawing` wrote)")
    try:
        doc = json.loads(path.read_text())
        if doc.get("format") != "neuralpuppet.mocap_ground_truth":
            raise InputError(f"{path}: not the ground truth of `neuralpuppet synth --drawing` (format "
                             f"{doc.get('format')!r})")
        sk = doc["skeleton"]
        return SynthFraming(tuple(float(v) for v in doc["origin"]), float(doc["scale"]),
                            tuple(int(v) for v in doc["size"]), tuple(sk["joints"]),
                            np.asarray(sk["rest"], float).reshape(-1, 2), path.parent / "frames")
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise InputError(f"{path}: malformed ground truth ({type(e).__name__}: {e})") from None


def find_ground_truth(run_dir) -> Path:
    """The ground_truth.json beside the frames the run was trained on (its manifest's source)."""
    from neuralpuppet.data.split import read_manifest

    src = Path(read_manifest(run_dir).source)
    for cand in (src.parent / "ground_truth.json", src / "ground_truth.json"):
        if cand.is_file():
            return cand
    raise InputError(f"{run_dir}: its frames ({src}) have no ground_truth.json beside them; give the one "
                     "`neuralpuppet synth --drawing` wrote with --ground-truth")


def check_same_drawing(clip: MocapClip, framing: SynthFraming, drawing) -> None:
    """The drawing's skeleton must be the one the synth framed (the puppet's drawing)."""
    rest = dict(zip(framing.joint_names, framing.rest_texture))
    for n, p in zip(clip.joint_names, clip.rest_texture):
        if n not in rest or np.hypot(*(np.asarray(rest[n]) - p)) > 1e-3 + 1e-6 * abs(p).max():
            raise InputError(f"{drawing}: its skeleton (joint {n!r}) is not the one the run's frames were made from; "
                             "give the --drawing the puppet was built from")


def to_canvas(model: DeformationModel, framing: SynthFraming, texture_px: np.ndarray) -> np.ndarray:
    """(..., 2) texture pixels -> the run's canvas pixels."""
    p = framing.to_frame(texture_px)
    return model.transform.to_canvas(p.reshape(-1, 2)).reshape(p.shape)


def joint_controls(model: DeformationModel, rest_canvas_px: np.ndarray, names) -> tuple:
    """Fix each joint to the puppet's rest mesh (:class:`~neuralpuppet.apps.constrain.Controls`).

    The top-most part under the joint holds it; a joint up to :data:`NEAR_PX` outside the puppet
    is held by the nearest triangle.

    Raises:
        InputError: a joint further outside (the run's puppet is of another drawing).
    """
    from neuralpuppet.apps.constrain import Controls
    from neuralpuppet.geometry.locate import locate_nearest, locate_points

    S = model.canvas_size
    v = model.rest_pose(1)[0].cpu().numpy().astype(np.float64) * S
    faces = np.asarray(model.puppet.faces, np.int64)
    face, bary = locate_points(v, faces, model.puppet.face_part, rest_canvas_px)
    miss = np.nonzero(face < 0)[0]
    if len(miss):
        nf, nb, _ = locate_nearest(v, faces, rest_canvas_px[miss])
        for k, i in enumerate(miss):
            d = np.inf
            if nf[k] >= 0:  # distance to the triangle, nearly: its point at the clipped coordinates
                b = np.clip(nb[k], 0, None)
                d = float(np.hypot(*((b / b.sum())[:, None] * v[faces[nf[k]]]).sum(0) - rest_canvas_px[i]))
            if not d <= NEAR_PX:
                x, y = rest_canvas_px[i]
                raise InputError(f"joint {names[i]!r} at canvas ({x:.1f}, {y:.1f}) px is "
                                 f"{'far' if not np.isfinite(d) else f'{d:.1f} px'} outside the run's puppet: "
                                 "was it built from this drawing's rest_000.png?")
            face[i], bary[i] = nf[k], nb[k]
    dev = model.device
    return Controls(torch.as_tensor(face, dtype=torch.long, device=dev), torch.as_tensor(bary, dtype=torch.float32, device=dev))


@dataclass(frozen=True)
class Animation:
    """A posed sequence. T frames, V vertices, N targets.

    Attributes:
        vertices: (T, V, 2) float32 normalised canvas coordinates.
        z: (T, Z) float32 latents (None for the ARAP baseline).
        distance_px: (T, N) float32 distance of each control point to its target, canvas pixels.
        seconds: (T,) seconds of each frame's solve.
        iterations: (T,) solver iterations.
    """

    vertices: torch.Tensor
    z: torch.Tensor | None
    distance_px: np.ndarray
    seconds: np.ndarray
    iterations: np.ndarray


def pose_sequence(model: DeformationModel, z0: torch.Tensor, controls, targets: torch.Tensor, steps: int = 20,
                  warm_start: bool = True, progress=None, **solver) -> Animation:
    """Pose the puppet at every frame by the constrained deformation (Eq. 8 over z).

    Args:
        z0: (1, Z) the first frame's start (E(reference frame)).
        targets: (T, N, 2) float32 normalised canvas coordinates.
        warm_start: start each frame from the previous frame's z (else from ``z0``).
        progress: called as progress(done, total) now and then.
        solver: passed to :func:`~neuralpuppet.apps.constrain.constrained_deformation`.
    """
    from neuralpuppet.apps.constrain import constrained_deformation

    T = len(targets)
    z = z0
    verts, zs, dist, secs, its = [], [], [], [], []
    for t in range(T):
        r = constrained_deformation(model, z if warm_start else z0, controls, targets[t], steps=steps, **solver)
        z = r.z
        verts.append(r.vertices[0])
        zs.append(r.z[0])
        dist.append(r.distance_px.cpu().numpy())
        secs.append(r.seconds)
        its.append(r.iterations)
        if progress is not None:
            progress(t + 1, T)
    return Animation(torch.stack(verts), torch.stack(zs), np.stack(dist), np.asarray(secs), np.asarray(its))


@dataclass(frozen=True, eq=False)
class DrawingMesh:
    """The drawing's mesh as the synth triangulates it, for the ARAP baseline.

    Attributes:
        vertices: (V, 2) float64 rest positions, texture pixels; faces (F, 3); face_part (F,).
        uv: (V, 2) float64 in [0, 1]; layers: (K,) int64 draw layer of each part (the rest order).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    uv: np.ndarray
    layers: np.ndarray


def drawing_mesh(clip: MocapClip) -> DrawingMesh:
    """The synth's triangulation of the drawing's mask (one piece, about 3000 triangles)."""
    from neuralpuppet.data.mocap import limb_root_trim
    from neuralpuppet.data.mocap.mesh import build_mesh, main_piece

    char, parts = clip.character, clip.parts
    piece = main_piece(char.mask, char.rest, char.joint_names, str(char.folder / "char_cfg.yaml"))
    mesh = build_mesh(piece, char.rest, char.parents, parts.bone_part, None, trim=limb_root_trim(char, parts))
    uv = mesh.vertices / np.array(char.size, float)
    return DrawingMesh(mesh.vertices, mesh.faces, mesh.face_part, uv, parts.layers(np.arange(clip.depth_groups)))


def arap_sequence(mesh: DrawingMesh, rest_points: np.ndarray, targets: np.ndarray, warm_start: bool = True,
                  iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """The baseline: plain ARAP of the drawing's mesh with the joints as handles, each frame.

    Args:
        rest_points: (N, 2) handle rest positions; targets: (T, N, 2); the mesh's units (texture px).
        warm_start: start each frame's local-global iteration from the previous frame's result.

    Returns:
        (T, V, 2) float64 vertices and (T,) seconds per frame (the first includes the factoring).
    """
    from neuralpuppet.deform.arap_handles import arap_deform, arap_handles
    from neuralpuppet.geometry.locate import locate_nearest

    t0 = time.perf_counter()
    face, bary, _ = locate_nearest(mesh.vertices, mesh.faces, rest_points)
    system = arap_handles(mesh.vertices, mesh.faces, face, bary)
    out, secs, x = [], [], None
    for t in range(len(targets)):
        x, _ = arap_deform(system, targets[t], init=x if warm_start else None, iterations=iterations)
        out.append(x)
        now = time.perf_counter()
        secs.append(now - t0)
        t0 = now
    return np.stack(out), np.asarray(secs)


def jitter(vertices: np.ndarray) -> float:
    """Mean |second difference| of (T, V, 2) vertex positions over frames: ||v_{t+1} - 2 v_t + v_{t-1}||
    averaged over the vertices and t (the units of ``vertices``); 0 for fewer than 3 frames."""
    v = np.asarray(vertices, float)
    if len(v) < 3:
        return 0.0
    return float(np.linalg.norm(v[2:] - 2 * v[1:-1] + v[:-2], axis=-1).mean())


def render_drawing(mesh: DrawingMesh, vertices_px: np.ndarray, texture: np.ndarray, size: int, scale: float) -> np.ndarray:
    """Render the drawing's mesh at (T, V, 2) vertices (pixels of a ``size`` square), the texture
    filtered to ``scale`` output pixels per texture pixel: (T, size, size, 4) uint8 straight alpha."""
    from neuralpuppet.data.mocap.render import render_frames, texture_atlas

    T = len(vertices_px)
    layers = np.repeat(mesh.layers[None], T, 0)
    rgba, _ = render_frames(vertices_px, mesh.faces, mesh.uv, mesh.face_part, layers,
                            texture_atlas(texture, min(1.0, scale)), (size, size))
    return rgba


def puppet_stats(model: DeformationModel, framing: SynthFraming, clip: MocapClip, ours: Animation) -> dict:
    """The figures of a posed sequence: joints to targets (frame and canvas px), jitter (frame px),
    seconds and iterations per frame; and the targets' own jitter (the motion's share of it)."""
    S, T = model.canvas_size, len(ours.vertices)
    px_per_canvas = 1.0 / model.transform.scale  # frame pixels per canvas pixel
    v_frame = model.transform.to_original(ours.vertices.cpu().numpy().reshape(-1, 2) * S).reshape(T, -1, 2)
    return {"ours": {"mean_distance_frame_px": float(ours.distance_px.mean() * px_per_canvas),
                     "mean_distance_canvas_px": float(ours.distance_px.mean()),
                     "jitter_frame_px": jitter(v_frame), "seconds_per_frame": float(ours.seconds.mean()),
                     "iterations_per_frame": float(ours.iterations.mean())},
            "targets": {"jitter_frame_px": jitter(framing.to_frame(clip.joints_texture))}}


def arap_baseline(clip: MocapClip, framing: SynthFraming) -> tuple[DrawingMesh, np.ndarray, dict]:
    """The ARAP baseline of a clip, solved in texture pixels on the drawing's mesh and measured
    in frame pixels: (mesh, (T, V, 2) texture-pixel vertices, figures)."""
    from neuralpuppet.geometry.locate import carry_points, locate_nearest

    mesh = drawing_mesh(clip)
    base, secs = arap_sequence(mesh, clip.rest_texture, clip.joints_texture)
    face, bary, _ = locate_nearest(mesh.vertices, mesh.faces, clip.rest_texture)
    hit = np.stack([framing.to_frame(carry_points(face, bary, mesh.faces, b)) for b in base])  # (T, N, 2)
    dist = np.linalg.norm(hit - framing.to_frame(clip.joints_texture), axis=-1)
    return mesh, base, {"mean_distance_frame_px": float(dist.mean()), "jitter_frame_px": jitter(framing.to_frame(base)),
                        "seconds_per_frame": float(secs.mean()), "vertices": int(len(mesh.vertices)),
                        "triangles": int(len(mesh.faces))}


def _dots(img: np.ndarray, points: np.ndarray, colour=(220, 30, 30), radius: int = 3) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray(img.copy())
    for x, y in points:
        if np.isfinite(x) and np.isfinite(y):
            cv2.circle(out, (int(round(x - 0.5)), int(round(y - 0.5))), radius, colour, -1, cv2.LINE_AA)
    return out


def compare_sheet(model: DeformationModel, framing: SynthFraming, clip: MocapClip, ours: Animation,
                  mesh: DrawingMesh | None = None, base: np.ndarray | None = None, frames: int = 4) -> np.ndarray:
    """A few frames evenly over the clip: a row of the puppet, below it a row of the ARAP
    baseline (when given), the targets as red dots; (H, W, 3) uint8."""
    from neuralpuppet.apps.export import flatten
    from neuralpuppet.apps.highres import render_high_res
    from neuralpuppet.apps.images import upscale_factor
    from neuralpuppet.utils.images import contact_sheet

    S, T = model.canvas_size, len(ours.vertices)
    k = upscale_factor(S, 192)
    shown = sorted(set(np.linspace(0, T - 1, min(frames, T)).round().astype(int).tolist()))
    tgt = to_canvas(model, framing, clip.joints_texture[shown]) * k  # (n, N, 2) output pixels
    px_per_canvas = 1.0 / model.transform.scale
    ours_img = flatten(render_high_res(model, ours.vertices[shown], S * k))
    tiles = [_dots(ours_img[c], tgt[c]) for c in range(len(shown))]
    labels = [f"ours, frame {t}: {float(ours.distance_px[t].mean() * px_per_canvas):.1f} px off" for t in shown]
    if base is not None:
        pix = to_canvas(model, framing, base[shown]) * k
        arap_img = flatten(render_drawing(mesh, pix, clip.character.texture, S * k,
                                          framing.scale * model.transform.scale * k))
        tiles += [_dots(arap_img[c], tgt[c]) for c in range(len(shown))]
        labels += [f"ARAP of the drawing, frame {t}" for t in shown]
    return contact_sheet(tiles, columns=len(shown), labels=labels)
