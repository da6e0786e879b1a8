"""Children's drawings moved by motion capture, with exact ground truth (issue 35).

An AnimatedDrawings character folder (``char_cfg.yaml``, ``texture.png``, ``mask.png``) and
one or more BVH clips, each with its retarget config (and motion config), become a character
folder in gbot's layout::

    frames/rest_000.png       the drawing as drawn (the reference frame), then
    frames/<clip>_<nnn>.png   the clip's frames, RGBA over transparency, at 30 fps
    masks/<same name>.png     uint8 label maps of the visible parts (0 background)
    texture.png               the drawing with the mask as alpha (what ``uv`` indexes)
    ground_truth.json         per part its mesh (``uv``: rest vertices in texture pixels,
                              ``triangles``), per frame every part's vertices in frame
                              pixels, the draw order, the joints

``masks/rest_000.png`` is the label map a user would paint (parts from the skeleton: torso,
head, upper and lower arms and legs). The vertices are the generator's own, so a point moved
by its barycentric coordinates in a triangle is exactly where the frame shows it
(:class:`~neuralpuppet.data.truth.MeshRig` reads the file).

Pipeline (each step a module): :mod:`.config` (the YAML files), :mod:`.retarget` (BVH ->
2D directions, depths, root motion), :mod:`.rig` (the posed skeleton and the parts),
:mod:`.mesh` (triangulation and linear-blend skinning), :mod:`.render` (frames and label maps).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neuralpuppet.data.mocap.config import (Character, find_motion_config, load_character, load_motion_config,
                                            load_retarget_config)
from neuralpuppet.data.mocap.mesh import SkinnedMesh, build_mesh, main_piece, skin
from neuralpuppet.data.mocap.render import Canvas, fit_canvas, render_frames, texture_atlas
from neuralpuppet.data.mocap.retarget import FPS, read_bvh, retarget
from neuralpuppet.data.mocap.rig import Parts, body_parts, check_character_names, driven_joints, pose_skeleton
from neuralpuppet.errors import InputError

GENERATOR = "neuralpuppet synth --drawing"
REST = "rest_000.png"


@dataclass(frozen=True)
class ClipSpec:
    """One clip to move the drawing by: the BVH, its retarget config, and its motion config
    (None: ``config/motion/<bvh stem>.yaml`` above the BVH, as AnimatedDrawings' examples
    lay them out), and how many frames to take from it (None: the settings')."""

    bvh: str
    retarget: str
    motion: str | None = None
    frames: int | None = None  # overrides MocapSettings.frames for this clip


@dataclass(frozen=True)
class MocapSettings:
    """Settings of :func:`synthesize_mocap`.

    Attributes:
        frames: output frames per clip, evenly over its range; None: every 1/30 s.
        max_size: the longest side of the frames in pixels (the drawing is shrunk, never
            enlarged, so the whole motion fits).
        edge_px: target mesh edge in texture pixels (None: about 3000 triangles).
    """

    frames: int | None = None
    max_size: int = 512
    edge_px: float | None = None

    def __post_init__(self) -> None:
        if self.frames is not None and self.frames < 1:
            raise InputError(f"--frames must be at least 1, got {self.frames}")
        if not 16 <= self.max_size <= 4096:
            raise InputError(f"--max-size must be between 16 and 4096 pixels, got {self.max_size}")


@dataclass(frozen=True, eq=False)
class MocapCharacter:
    """A drawing moved by clips. N frames (the rest frame first), V vertices, J joints, K parts.

    Attributes:
        character: the drawing.
        parts: its body parts.
        mesh: its skinned mesh (rest positions in texture pixels).
        canvas: the framing shared by every frame.
        frame_names: (N,) ``rest_000.png``, ``<clip>_<nnn>.png``...
        animations: (N,) "rest" or the clip's name.
        times: (N,) seconds from the start of the clip's range (0 for the rest frame).
        bvh_frames: (N,) the BVH frame shown (-1 for the rest frame).
        vertices: (N, V, 2) float64 frame pixels.
        joints: (N, J, 2) float64 frame pixels.
        layers: (N, K) int64 draw layer of each part (higher = in front).
        rgba: (N, H, W, 4) uint8; labels: (N, H, W) uint8.
        clips: per clip what was used (files, frames, planes, scale).
    """

    character: Character
    parts: Parts
    mesh: SkinnedMesh
    canvas: Canvas
    frame_names: tuple[str, ...]
    animations: tuple[str, ...]
    times: np.ndarray
    bvh_frames: np.ndarray
    vertices: np.ndarray
    joints: np.ndarray
    layers: np.ndarray
    rgba: np.ndarray = field(repr=False)
    labels: np.ndarray = field(repr=False)
    clips: tuple = ()

    def draw_order(self, n: int) -> list[str]:
        """Part names of frame n back to front."""
        return [self.parts.names[k] for k in np.argsort(self.layers[n], kind="stable")]


#: share of a limb's first bone (an upper arm, a thigh) left out at the joint it hangs from when
#: measuring which bone a vertex is nearest: the drawn shoulder or hip around that joint stays
#: with the body instead of rising with the limb
LIMB_ROOT_TRIM = 0.3


def limb_root_trim(char: Character, parts: Parts) -> np.ndarray:
    """(J,) :data:`LIMB_ROOT_TRIM` for the bones whose depth group differs from their parent
    bone's (the first bone of each limb), 0 elsewhere."""
    trim = np.zeros(len(char.joint_names))
    for j, p in enumerate(char.parents):
        if p >= 0 and char.parents[p] >= 0 and \
                parts.part_group[parts.bone_part[j]] != parts.part_group[parts.bone_part[p]]:
            trim[j] = LIMB_ROOT_TRIM
    return trim


def chain_length(points: dict, chains) -> float:
    """Summed length of consecutive joints along each chain."""
    return float(sum(np.linalg.norm(np.asarray(points[b]) - np.asarray(points[a]))
                     for ch in chains for a, b in zip(ch[:-1], ch[1:])))


def synthesize_mocap(drawing: str | Path, clips: list[ClipSpec], settings: MocapSettings | None = None) -> MocapCharacter:
    """Move a drawing by clips and render every frame (see the module docstring).

    Raises:
        InputError: any bad input, in one line (a joint outside the mask, a joint a config names
            that the BVH or the skeleton lacks, a malformed file, a frame range outside the clip).
    """
    settings = settings or MocapSettings()
    if not clips:
        raise InputError("give at least one --bvh clip")
    char = load_character(drawing)
    parts = None
    posed, names, anims, times, bvh_frames, group_orders, info = [], [], [], [], [], [], []
    for spec in clips:
        rcfg = load_retarget_config(spec.retarget)
        motion_path = spec.motion or find_motion_config(spec.bvh)
        if motion_path is None:
            raise InputError(f"{spec.bvh}: no motion config config/motion/{Path(spec.bvh).stem}.yaml found above it; "
                             "give one with --motion")
        mcfg = load_motion_config(motion_path)
        check_character_names(char, rcfg)
        driven = driven_joints(char, rcfg)
        p = body_parts(char, rcfg, driven)
        if parts is None:
            parts, n_groups = p, len(rcfg.depth_groups)
        elif (p.names != parts.names or not np.array_equal(p.bone_part, parts.bone_part)
              or not np.array_equal(p.part_group, parts.part_group) or len(rcfg.depth_groups) != n_groups):
            raise InputError(f"{spec.retarget}: splits {char.folder.name} into other parts or depth groups ({', '.join(p.names)}) than "
                             f"the first clip's retarget config ({', '.join(parts.names)}); give clips that agree")
        clip = read_bvh(spec.bvh)
        count = spec.frames if spec.frames is not None else settings.frames
        if count is not None and count < 1:
            raise InputError(f"--frames must be at least 1, got {count}")
        rt = retarget(clip, mcfg, rcfg, driven, count)
        rest_pts = {n: char.rest[i] for i, n in enumerate(char.joint_names)}
        c_len = chain_length(rest_pts, rcfg.offset_char_chains)
        scale = c_len / rt.bvh_chain_length if rt.bvh_chain_length > 1e-9 else 0.0
        pose = pose_skeleton(char, driven, rt.directions, rt.root_offset * scale)
        name = clip.name
        while name in anims or name == "rest":
            name += "_"
        posed.append(pose)
        names += [f"{name}_{i:03d}.png" for i in range(len(rt.times))]
        anims += [name] * len(rt.times)
        times.append(rt.times)
        bvh_frames.append(rt.bvh_frames)
        group_orders.append(np.argsort(np.argsort(rt.group_depth, axis=1, kind="stable"), axis=1))
        info.append({"animation": name, "bvh": str(spec.bvh), "retarget": str(spec.retarget), "motion": str(motion_path),
                     "motion_config": mcfg.to_dict(), "bvh_frames": [int(rt.bvh_frames[0]), int(rt.bvh_frames[-1])],
                     "frames": len(rt.times), "fps": FPS if count is None else None,
                     "planes": rt.planes, "driven_joints": list(driven), "root_scale_px_per_bvh_unit": scale})
    piece = main_piece(char.mask, char.rest, char.joint_names, str(char.folder / "char_cfg.yaml"))
    mesh = build_mesh(piece, char.rest, char.parents, parts.bone_part, settings.edge_px, trim=limb_root_trim(char, parts))
    rest_pose = np.eye(2, 3)[None, None].repeat(len(char.joint_names), 1)  # (1, J, 2, 3) identity maps
    bones = np.concatenate([rest_pose] + [p.bones for p in posed])  # (N, J, 2, 3)
    joints = np.concatenate([char.rest[None]] + [p.joints for p in posed])  # (N, J, 2)
    verts = skin(mesh, bones)  # (N, V, 2) texture pixels
    canvas = fit_canvas(np.concatenate([verts.reshape(-1, 2), joints.reshape(-1, 2)]), settings.max_size)
    orders = np.concatenate([np.arange(n_groups)[None]] + group_orders)  # (N, G) rank of each group, back to front
    layers = np.stack([parts.layers(o) for o in orders])  # (N, K)
    vpx = canvas.to_frame(verts)
    uv = mesh.vertices / np.array(char.size, float)
    rgba, labels = render_frames(vpx, mesh.faces, uv, mesh.face_part, layers, texture_atlas(char.texture, canvas.scale),
                                 canvas.size)
    return MocapCharacter(char, parts, mesh, canvas, (REST, *names), ("rest", *anims),
                          np.concatenate([[0.0], *times]), np.concatenate([[-1], *bvh_frames]).astype(np.int64),
                          vpx, canvas.to_frame(joints), layers, rgba, labels, tuple(info))


def _r(a: np.ndarray, nd: int = 3) -> list:
    return np.round(np.asarray(a, float), nd).tolist()


def ground_truth(mc: MocapCharacter) -> dict:
    """The ground_truth.json document (gbot's mesh-rig layout, read by :func:`neuralpuppet.data.truth.load_truth`)."""
    ch, parts, mesh = mc.character, mc.parts, mc.mesh
    local = []
    for k in range(len(parts.names)):
        fk = mesh.faces[mesh.face_part == k]
        used = np.unique(fk)
        local.append((used, np.searchsorted(used, fk)))
    doc = {
        "format": "neuralpuppet.mocap_ground_truth", "version": 1, "generator": GENERATOR,
        "size": list(mc.canvas.size), "scale": mc.canvas.scale, "origin": list(mc.canvas.origin),
        "fps": FPS if all(c["fps"] for c in mc.clips) else None,  # None: --frames spaced them over the clips
        "coordinates": "frame pixels, x right, y down, top-left image corner at (0, 0); frame = (texture - origin) * scale",
        "texture": "texture.png",
        "deformation": "linear-blend skinning of the mask's triangle mesh by the posed skeleton's bone maps",
        "skeleton": {"joints": list(ch.joint_names), "parents": ch.parents.tolist(), "rest": _r(ch.rest)},
        "parts": [{"name": n, "label": k + 1, "uv": _r(mesh.vertices[local[k][0]]), "triangles": local[k][1].tolist(),
                   "bones": [ch.joint_names[j] for j in np.nonzero(parts.bone_part == k)[0]]}
                  for k, n in enumerate(parts.names)],
        "clips": list(mc.clips),
        "frames": [],
    }
    for n, name in enumerate(mc.frame_names):
        doc["frames"].append({
            "file": name, "mask": f"masks/{name}", "animation": mc.animations[n], "time": round(float(mc.times[n]), 6),
            "bvh_frame": int(mc.bvh_frames[n]), "draw_order": mc.draw_order(n),
            "vertices": {p: _r(mc.vertices[n, local[k][0]]) for k, p in enumerate(parts.names)},
            "joints": {j: _r(mc.joints[n, i]) for i, j in enumerate(ch.joint_names)},
        })
    return doc


def write_mocap(mc: MocapCharacter, out_dir: str | Path, force: bool = False) -> Path:
    """Write the character folder (atomically: complete or not at all)."""
    import json
    from concurrent.futures import ThreadPoolExecutor

    from PIL import Image

    from neuralpuppet.utils.io import atomic_dir, atomic_path, write_image

    out_dir = Path(out_dir)
    with atomic_dir(out_dir, force=force, kind="character") as tmp:
        write_image(tmp / "texture.png", mc.character.texture)
        (tmp / "frames").mkdir()
        (tmp / "masks").mkdir()

        def one(n: int) -> None:  # PNG encoding releases the GIL
            Image.fromarray(mc.rgba[n]).save(tmp / "frames" / mc.frame_names[n], compress_level=3)
            Image.fromarray(mc.labels[n]).save(tmp / "masks" / mc.frame_names[n], compress_level=3)

        with ThreadPoolExecutor(max_workers=4) as pool:
            list(pool.map(one, range(len(mc.frame_names))))
        with atomic_path(tmp / "ground_truth.json") as f:  # compact: ~100 numbers a vertex row otherwise
            f.write_text(json.dumps(ground_truth(mc), separators=(",", ":")) + "\n")
    return out_dir
