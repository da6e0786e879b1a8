"""What every engine export holds: the puppet as part meshes on bones, and an animation of it.

An :class:`EngineScene` is the format-neutral middle of ``neuralpuppet export``: the writers of
glTF 2.0 (:mod:`.gltf`), Spine 4.2 (:mod:`.spine`) and Godot 4 (:mod:`.godot`) each turn one
into files, and each reader in the tests compares what it reads back with it.

Coordinates are the **pixels of the run's original frames**, x right, y down (the frames the
user trained on, before they were fitted into the square canvas; docs/CONVENTIONS.md), so
the character lands where, and as large as, it is in the user's own footage. Each writer flips
y where its format is y-up. The canvas of the run is the square ``canvas_origin`` +
``[0, canvas_extent]^2`` in those pixels: the camera (or the scene's frame) shows exactly it.

Parts (paper section 3.1) are the puppet's layers, back to front. Each part's vertices are
listed with its outer boundary loop first (the *hull*, which Spine needs first; the others
ignore the order), and its triangles index that list. Bones are the kinematic tree of the
joints the run keeps (released joints are not bones): a skeleton root at the origin, one bone
per part, a root part's bone at its rest centroid, a hung part's bone at its hinge (the joint
vertex of that part), parented to the bone of the part it hangs from.

The animation is one key per pose: ``keys`` (K, V, 2) in the same pixels, at ``times``
seconds, each with the parts' draw order at that key (``draw_order`` (K, P), back to front).
The learned deformation is per vertex (the decoder's free offsets are not rigid per part), so
the writers keep the vertices exactly and leave the bones in their rest pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neuralpuppet.errors import InputError

INTERPOLATIONS = ("step", "linear")


@dataclass(frozen=True)
class Bone:
    """One bone: ``position`` (2,) float64 rest position in export pixels (y down), ``parent``
    index into :attr:`EngineScene.bones` (None for the skeleton root), ``part`` the part it
    carries (None for the skeleton root)."""

    name: str
    parent: int | None
    position: np.ndarray
    part: int | None


@dataclass(frozen=True)
class PartMesh:
    """One part (layer) as its own mesh.

    Attributes:
        name: the part's name (unique in the puppet).
        vertex_index: (n,) int64 indices of this part's vertices into the puppet's (V,)
            vertices, hull first.
        hull: h, the number of leading vertices that make the part's outer boundary loop, in
            order along it.
        triangles: (m, 3) int64 local indices into ``vertex_index``, counter-clockwise in
            image coordinates (y down) as the puppet's faces.
        uvs: (n, 2) float64 atlas coordinates in [0, 1], u right, v down.
        bone: index into :attr:`EngineScene.bones` of the bone that carries the part.
    """

    name: str
    vertex_index: np.ndarray
    hull: int
    triangles: np.ndarray
    uvs: np.ndarray
    bone: int


@dataclass(frozen=True)
class EngineScene:
    """A puppet and one animation of it, ready for an engine writer (see the module doc).

    Attributes:
        name: the character's name (file and node names derive from it).
        parts: the parts back to front (rest draw order).
        bones: the skeleton root first, then one bone per part, parents before children.
        atlas: (Ha, Wa, 4) uint8 RGBA texture atlas, straight alpha.
        rest: (V, 2) float64 rest vertices in export pixels.
        keys: (K, V, 2) float64 vertices of each key in export pixels.
        times: (K,) float64 seconds of each key, increasing from 0.
        draw_order: (K, P) int64 part indices back to front at each key.
        interpolation: "step" (fitted frames: each key held) or "linear" (in-betweens).
        key_names: (K,) a label per key (the frame's file name, or "inbetween_0003").
        canvas_origin: (2,) top-left corner of the run's canvas in export pixels.
        canvas_extent: the canvas side in export pixels.
        fps: frames per second of the keys.
    """

    name: str
    parts: tuple[PartMesh, ...]
    bones: tuple[Bone, ...]
    atlas: np.ndarray
    rest: np.ndarray
    keys: np.ndarray
    times: np.ndarray
    draw_order: np.ndarray
    interpolation: str
    key_names: tuple[str, ...]
    canvas_origin: np.ndarray
    canvas_extent: float
    fps: float
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        K, V, P = len(self.keys), len(self.rest), len(self.parts)
        if self.keys.ndim != 3 or self.keys.shape[1:] != (V, 2) or K < 1:
            raise InputError(f"an animation needs (K >= 1, {V}, 2) key vertices, got {self.keys.shape}")
        if not np.isfinite(self.keys).all():
            raise InputError("the animation's key vertices hold NaN or infinity")
        if self.times.shape != (K,) or (K > 1 and not (np.diff(self.times) > 0).all()):
            raise InputError(f"key times must be ({K},) and increasing, got {self.times}")
        if self.draw_order.shape != (K, P) or any(sorted(o) != list(range(P)) for o in self.draw_order.tolist()):
            raise InputError(f"draw_order must be ({K}, {P}) permutations of the parts")
        if self.interpolation not in INTERPOLATIONS:
            raise InputError(f"interpolation must be one of {', '.join(INTERPOLATIONS)}, got {self.interpolation!r}")
        if len(self.key_names) != K:
            raise InputError(f"need {K} key names, got {len(self.key_names)}")

    @property
    def num_keys(self) -> int:
        return len(self.keys)

    @property
    def order_changes(self) -> bool:
        """True when the draw order differs between keys or from the rest order."""
        return bool((self.draw_order != np.arange(len(self.parts))).any())

    def part_vertices(self, k: int, key: int | None = None) -> np.ndarray:
        """(n, 2) part ``k``'s vertices in export pixels at ``key`` (None: the rest pose)."""
        v = self.rest if key is None else self.keys[key]
        return v[self.parts[k].vertex_index]

    def layer(self, k: int, key: int | None = None) -> int:
        """Part ``k``'s place in the draw order at ``key`` (0 at the back; None: rest)."""
        if key is None:
            return k
        return int(np.nonzero(self.draw_order[key] == k)[0][0])


# ---------------------------------------------------------------------------------------------
# building a scene
# ---------------------------------------------------------------------------------------------
def boundary_loops(triangles: np.ndarray) -> list[list[int]]:
    """The boundary loops of a triangle mesh, each as its vertices in order.

    A boundary edge is a directed edge (a, b) of a counter-clockwise triangle whose reverse
    (b, a) belongs to no triangle; following them walks each loop with the mesh on one side.
    A vertex where two loops touch is visited once per loop.

    Args:
        triangles: (m, 3) int vertex indices, consistently oriented.

    Returns:
        the loops, longest (most vertices) first.
    """
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    directed = set(map(tuple, np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]).tolist()))
    out_edges: dict[int, list[int]] = {}
    for a, b in sorted(directed):
        if (b, a) not in directed:
            out_edges.setdefault(a, []).append(b)
    loops = []
    while out_edges:
        start = min(out_edges)
        loop, a = [], start
        while True:
            loop.append(a)
            nxt = out_edges[a].pop(0)
            if not out_edges[a]:
                del out_edges[a]
            a = nxt
            if a == start or a not in out_edges:
                break
        loops.append(loop)
    return sorted(loops, key=len, reverse=True)


def part_meshes(puppet, bone_of_part: list[int]) -> tuple[PartMesh, ...]:
    """Split the puppet's packed mesh into its parts, hull first (see :class:`PartMesh`)."""
    face_part = puppet.face_part
    parts = []
    for k, name in enumerate(puppet.part_names):
        faces = np.asarray(puppet.faces[face_part == k], np.int64)  # (m, 3) global indices
        own = np.nonzero(puppet.vertex_part == k)[0]
        loops = boundary_loops(faces)
        hull = loops[0] if loops else []
        rest = [int(v) for v in own if v not in set(hull)]
        index = np.asarray(hull + rest, np.int64)
        local = np.full(puppet.num_vertices, -1, np.int64)
        local[index] = np.arange(len(index))
        parts.append(PartMesh(name=name, vertex_index=index, hull=len(hull), triangles=local[faces],
                              uvs=np.asarray(puppet.uvs[index], np.float64), bone=bone_of_part[k]))
    return tuple(parts)


def skeleton(puppet, tree, rest: np.ndarray) -> tuple[tuple[Bone, ...], list[int]]:
    """Bones from a kinematic tree (:func:`~neuralpuppet.puppet.skeleton.kinematic_tree`).

    Args:
        tree: its ``order`` (parts, parents first), ``parent`` (part -> part or None) and
            ``pivot`` (hung part -> its joint vertex).
        rest: (V, 2) rest vertices in export pixels.

    Returns:
        the bones (skeleton root first) and the bone index of each part.
    """
    bones = [Bone("root", None, np.zeros(2), None)]
    bone_of_part = [0] * len(puppet.part_names)
    for k in tree.order:
        parent = tree.parent.get(k)
        if parent is None:
            pos = rest[puppet.vertex_part == k].mean(0)
            parent_bone = 0
        else:
            pos = rest[tree.pivot[k]]
            parent_bone = bone_of_part[parent]
        bone_of_part[k] = len(bones)
        bones.append(Bone(puppet.part_names[k], parent_bone, np.asarray(pos, np.float64), k))
    missing = sorted(set(range(len(puppet.part_names))) - set(tree.order))
    for k in missing:  # a part the tree left out (none in practice): hung from the root
        bone_of_part[k] = len(bones)
        bones.append(Bone(puppet.part_names[k], 0, rest[puppet.vertex_part == k].mean(0), k))
    return tuple(bones), bone_of_part


def scene_from_model(model, keys: np.ndarray, *, fps: float, interpolation: str, key_names,
                     name: str = "puppet", draw_order: np.ndarray | None = None) -> EngineScene:
    """An :class:`EngineScene` of a trained deformation model and poses of it.

    Args:
        model: a :class:`~neuralpuppet.deform.stage.DeformationModel`.
        keys: (K, V, 2) vertices in normalised canvas coordinates (what the network, the fit,
            the in-between and the posing page produce).
        fps: key rate; key k is at k / fps seconds.
        interpolation: "step" or "linear".
        key_names: one label per key.
        draw_order: (K, P) parts back to front per key (default the puppet's order at every key).
    """
    keys = np.asarray(keys, np.float64)
    if keys.ndim != 3 or keys.shape[1:] != (model.puppet.num_vertices, 2):
        raise InputError(f"poses must be (K, {model.puppet.num_vertices}, 2) for this puppet, got {keys.shape}")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be a positive number, got {fps}")
    S = float(model.canvas_size)
    to_px = lambda v: model.transform.to_original(v.reshape(-1, 2) * S).reshape(v.shape)  # noqa: E731
    rest = to_px(model.network.decoder.rest.detach().cpu().double().numpy())  # (V, 2)
    K, P = len(keys), len(model.puppet.part_names)
    bones, bone_of_part = skeleton(model.puppet, model.kinematic_tree(), rest)
    order = np.tile(np.arange(P), (K, 1)) if draw_order is None else np.asarray(draw_order, np.int64)
    origin = model.transform.to_original(np.zeros((1, 2)))[0]
    return EngineScene(
        name=name, parts=part_meshes(model.puppet, bone_of_part), bones=bones,
        atlas=np.ascontiguousarray(model.puppet.atlas), rest=rest, keys=to_px(keys),
        times=np.arange(K, dtype=np.float64) / float(fps), draw_order=order, interpolation=interpolation,
        key_names=tuple(str(n) for n in key_names), canvas_origin=origin,
        canvas_extent=S / float(model.transform.scale), fps=float(fps),
    )


# ---------------------------------------------------------------------------------------------
# the writers' files
# ---------------------------------------------------------------------------------------------
def export_stem(name: str) -> str:
    """``name`` as the stem of an export's files (a plain file name), or InputError."""
    if not isinstance(name, str) or not name.strip() or name in (".", "..") or any(c in name for c in "/\\\0"):
        raise InputError(f"export name {name!r}: must be a plain file name (no folders)")
    return name


def export_folder(folder) -> Path:
    """The folder a writer writes into, created if needed, or InputError (a file there, no access)."""
    out = Path(folder)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create the output folder ({exc.strerror or exc})") from None
    return out


def _numbered(name: str, i: int) -> str:
    return f"{name}_{i + 1}"


def unique_name(name: str, taken: set[str], suffix=_numbered) -> str:
    """``name``, or the first of ``suffix(name, 1)``, ``suffix(name, 2)``, ... not in ``taken``;
    the name chosen is added to ``taken``. The default suffix gives ``name_2``, ``name_3``..."""
    cand, i = name, 0
    while cand in taken:
        i += 1
        cand = suffix(name, i)
    taken.add(cand)
    return cand


def unique_names(names, suffix=_numbered) -> list[str]:
    """``names`` with each later repeat renamed by :func:`unique_name`."""
    taken: set[str] = set()
    return [unique_name(n, taken, suffix) for n in names]
