"""Build a layered deformable puppet from one segmented reference frame (paper section 3.1).

Pipeline (:func:`build_puppet`):

1. check the parts (size, empty, one piece; specks under ``min_speck_px`` dropped with a
   warning); a label-map part continues under the parts hung from it in front of it (amodal
   completion, :func:`complete_under_front`), then optionally grows a few pixels more under
   the parts in front;
2. hinge joints: for every pair of overlapping masks, one at the centroid of the overlap,
   then the edits of a joints file (add, move, remove by part names);
3. per part: mask -> simplified polygon with holes -> quality triangulation with the
   joints as vertices (every angle >= ``min_angle_deg``, edges about ``target_edge_px``);
4. optional midpoint subdivision (``subdivide`` times);
5. textures (layered file, or the reference with hidden areas inpainted from the part's
   own visible colours), packed into one atlas; UVs.

The result is one packed mesh whose connected components are the parts, back to front,
and joints that are pairs of vertices of different parts at identical rest positions.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import shapely
from scipy import ndimage
from shapely.ops import nearest_points

from neuralpuppet import __version__
from neuralpuppet.errors import InputError, PuppetError
from neuralpuppet.geometry.mesh import connected_components, mask_quality, midpoint_subdivide, min_angle_deg
from neuralpuppet.geometry.polygon import mask_pieces, mask_to_polygon, pixel_region, remove_specks
from neuralpuppet.geometry.triangulate import BACKENDS, TriMesh, triangulate_polygon
from neuralpuppet.puppet.atlas import pack_atlas, vertex_uvs
from neuralpuppet.puppet.inpaint import fill_hidden
from neuralpuppet.puppet.model import Puppet
from neuralpuppet.puppet.skeleton import hang_parts
from neuralpuppet.puppet.sources import PartSource, check_puppet_size, from_arrays
from neuralpuppet.utils.io import read_json


class PuppetWarning(UserWarning):
    """Something the user should know about a built puppet (a part without joint...)."""


JOINT_RULES = ("tree", "overlaps")


@dataclass(frozen=True)
class BuildSettings:
    """How a puppet is built. Saved in ``Puppet.meta["settings"]``.

    Attributes:
        target_edge_px: target triangle edge length in reference pixels; None (the default):
            ``canvas_edge_px`` pixels of the training canvas, so that the mesh density follows
            what the network sees and not the resolution the reference was drawn at.
        canvas_edge_px: the default edge length, in pixels of a ``canvas_size`` canvas that the
            character's box fills as the frames loader fits it (90 %: a 5 % margin each side).
            8 px at 128, with the outline simplified to half a canvas pixel, gives the 128 px
            demo character about 500 vertices and gbot's 471 px drawing about 760 (3058 when
            the same 8 px were reference pixels). Most vertices lie on the outlines, whose
            detail finer than half a canvas pixel the network cannot see; an edge is 1/14 of a
            canvas-filling character, so every limb is several triangles long and can bend.
            The outline tolerance ``simplify_px`` is then in canvas pixels too.
        canvas_size: the training canvas the density is chosen for (``train --size``).
        target_vertices: if set, ``target_edge_px`` is ignored and chosen so the whole
            puppet (after subdivision) has about this many vertices.
        min_angle_deg: smallest angle allowed in any triangle (at least 20, at most 30).
        subdivide: midpoint subdivision steps after triangulation (each x4 triangles).
        triangulator: "delaunay" (built in) or "triangle" (optional, non-commercial).
        simplify_px: Douglas-Peucker tolerance of the part outlines, in pixels.
        grow_under_px: grow each part this far under the parts in front of it (into their
            masks only), so that touching parts overlap and get a joint; None = 3 for label
            maps (which cannot hold overlaps) and 0 for every other input.
        complete_under: a label map shows only what is visible, so a body under a hand
            drawn over it has a hand-shaped bite; when the hand moves away the puppet shows
            the background there, and the fit keeps the hand over the bite (brawler's front
            fist: a rigged part that floats free of the body). With this, each label-map
            part continues under the parts hung from it (in the kinematic tree of the
            label map's overlaps) that are drawn in front of it, to its convex hull and at most
            ``complete_max_px`` canvas pixels from its visible outline
            (:func:`complete_under_front`); its texture there is inpainted from its own
            visible colours like any hidden area. None = on for label maps, off for
            layered inputs (which hold the hidden areas themselves).
        complete_max_px: the furthest the completion reaches under a front part, pixels of
            the training canvas (``canvas_size``).
        min_speck_px: pieces and holes smaller than this are dropped with a warning.
        min_overlap_px: two parts overlapping in fewer pixels get no automatic joint.
        joint_rule: "tree" (default): the joints form a kinematic tree: the part that
            overlaps the most others is the root (the torso), and every other part hinges to
            the overlapping part closest to the root (fewest hinges; ties: the larger
            overlap), so a limb hangs from the torso even where it also crosses another
            limb; the other overlaps are listed as suggested joints (``meta
            ["suggested_joints"]``), not made. "overlaps": every overlap is a hinge (the
            paper's rule).
        atlas_pad_px: edge-colour padding around each part in the atlas.
    """

    target_edge_px: float | None = None
    canvas_edge_px: float = 8.0
    canvas_size: int = 128
    target_vertices: int | None = None
    min_angle_deg: float = 25.0
    subdivide: int = 0
    triangulator: str = "delaunay"
    simplify_px: float = 0.5
    grow_under_px: int | None = None
    complete_under: bool | None = None
    complete_max_px: float = 16.0
    min_speck_px: int = 4
    min_overlap_px: int = 2
    atlas_pad_px: int = 4
    joint_rule: str = "tree"

    def validate(self) -> "BuildSettings":
        """Raise InputError naming the first bad setting; return self."""
        checks = [
            (self.target_edge_px is None or (self.target_edge_px > 0 and math.isfinite(self.target_edge_px)),
             f"--edge-length must be > 0 pixels, got {self.target_edge_px}"),
            (self.canvas_edge_px > 0 and math.isfinite(self.canvas_edge_px), f"--canvas-edge must be > 0 pixels, got {self.canvas_edge_px}"),
            (16 <= self.canvas_size <= 4096, f"--canvas-size must lie in [16, 4096], got {self.canvas_size}"),
            (self.joint_rule in JOINT_RULES, f"--joint-rule must be one of {', '.join(JOINT_RULES)}, got {self.joint_rule!r}"),
            (self.target_vertices is None or 3 <= self.target_vertices <= MAX_VERTICES,
             f"--target-vertices must lie in 3..{MAX_VERTICES}, got {self.target_vertices}"),
            (20 <= self.min_angle_deg <= 30, f"--min-angle must lie in [20, 30] degrees, got {self.min_angle_deg}"),
            (0 <= self.subdivide <= 4, f"--subdivide must lie in [0, 4], got {self.subdivide}"),
            (self.triangulator in BACKENDS, f"--triangulator must be one of {', '.join(BACKENDS)}, got {self.triangulator!r}"),
            (0 <= self.simplify_px <= 1, f"--simplify must lie in [0, 1] pixels, got {self.simplify_px}"),
            (self.grow_under_px is None or 0 <= self.grow_under_px <= 64, f"--grow-under must lie in [0, 64] pixels, got {self.grow_under_px}"),
            (0 < self.complete_max_px <= 128 and math.isfinite(self.complete_max_px),
             f"--complete-max must lie in (0, 128] canvas pixels, got {self.complete_max_px}"),
            (self.min_speck_px >= 0, f"min_speck_px must be >= 0, got {self.min_speck_px}"),
            (self.min_overlap_px >= 1, f"min_overlap_px must be >= 1, got {self.min_overlap_px}"),
            (0 <= self.atlas_pad_px <= 64, f"atlas_pad_px must lie in [0, 64], got {self.atlas_pad_px}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise InputError(msg)
        return self


# ---- joints files ----------------------------------------------------------------------------


@dataclass(frozen=True)
class JointEdit:
    parts: tuple[str, str]
    at: tuple[float, float] | None  # None = remove
    where: str


def read_joints_file(path: str | Path) -> tuple[bool, list[JointEdit]]:
    """Parse a joints file.

    Format (JSON; positions in reference pixels, pixel centres at +0.5)::

        {"auto": true,
         "joints": [{"parts": ["torso", "head"], "at": [64.0, 30.5]},
                    {"parts": ["torso", "tail"], "remove": true}]}

    ``at`` adds the joint or moves the automatic one; ``remove`` deletes it; ``"auto":
    false`` starts from no joints at all.

    Returns:
        (auto, edits).

    Raises:
        InputError: missing file, bad JSON or a malformed entry (named by its index).
    """
    doc = read_json(path)
    p = str(path)
    if isinstance(doc, list):
        doc = {"joints": doc}
    if not isinstance(doc, dict) or not isinstance(doc.get("joints", []), list):
        raise InputError(f"{p}: expected an object with a 'joints' list")
    unknown = set(doc) - {"auto", "joints", "version"}
    if unknown:
        raise InputError(f"{p}: unknown key {sorted(unknown)[0]!r} (expected 'auto' and 'joints')")
    auto = doc.get("auto", True)
    if not isinstance(auto, bool):
        raise InputError(f"{p}: 'auto' must be true or false")
    edits = []
    for i, e in enumerate(doc.get("joints", [])):
        where = f"{p}: joints[{i}]"
        if not isinstance(e, dict):
            raise InputError(f"{where}: expected an object {{'parts': [a, b], 'at': [x, y]}}")
        bad = set(e) - {"parts", "at", "remove"}
        if bad:
            raise InputError(f"{where}: unknown key {sorted(bad)[0]!r} (expected 'parts' with 'at' or 'remove')")
        parts = e.get("parts")
        if not (isinstance(parts, list) and len(parts) == 2 and all(isinstance(n, str) for n in parts) and parts[0] != parts[1]):
            raise InputError(f"{where}: 'parts' must be two different part names")
        if e.get("remove") is True:
            if "at" in e:
                raise InputError(f"{where}: give either 'at' or 'remove', not both")
            edits.append(JointEdit((parts[0], parts[1]), None, where))
            continue
        at = e.get("at")
        if not (isinstance(at, list) and len(at) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in at)):
            raise InputError(f"{where}: 'at' must be [x, y] in reference pixels (or use \"remove\": true)")
        edits.append(JointEdit((parts[0], parts[1]), (float(at[0]), float(at[1])), where))
    return auto, edits


# ---- the builder -----------------------------------------------------------------------------


def build_puppet_from_masks(
    reference_rgba: np.ndarray,
    parts: list[tuple[str, np.ndarray]],
    settings: BuildSettings | None = None,
    textures: list[np.ndarray | None] | None = None,
    joints: tuple[bool, list[JointEdit]] | None = None,
) -> Puppet:
    """Build a puppet from in-memory masks (no files): for tests and generated data.

    Args:
        reference_rgba: (H, W, 4) uint8 RGBA reference frame (RGB (H, W, 3) is accepted).
        parts: (name, (H, W) bool amodal mask), back to front.
        settings: build settings (defaults if None).
        textures: optional per-part (H, W, 4) uint8 full textures (None = inpaint).
        joints: optional (auto, edits) as returned by :func:`read_joints_file`.
    """
    ref = np.asarray(reference_rgba)
    if ref.ndim == 3 and ref.shape[2] == 3:
        ref = np.concatenate([ref, np.full(ref.shape[:2] + (1,), 255, dtype=ref.dtype)], axis=2)
    if ref.dtype != np.uint8 or ref.ndim != 3 or ref.shape[2] != 4:
        raise InputError(f"reference must be (H, W, 4) uint8, got {ref.shape} {ref.dtype}")
    return build_puppet(from_arrays(ref, parts, textures), settings, joints)


#: the most vertices a puppet may have: 20000 (a 128 px training canvas shows about 2000 at
#: its default density; meshing far more takes minutes and gigabytes and the network cannot use them)
MAX_VERTICES = 20000


def estimated_vertices(masks: list[np.ndarray], edge_px: float, subdivide: int = 0) -> int:
    """About how many vertices meshing ``masks`` with edges of ``edge_px`` gives, before meshing.

    A mesh of near-equilateral triangles of side h has 2 / (sqrt(3) h^2) vertices per unit
    area (each vertex is shared by six triangles of area sqrt(3) h^2 / 4), plus the outline's
    vertices, one per h of perimeter (the perimeter is bounded by the mask's boundary pixels).
    The refinement splits every edge longer than the target, so edges come out at about 3/4
    of it on average: the interior term is scaled by (4/3)^2.
    """
    total = 0.0
    for m in masks:
        m = np.asarray(m, dtype=bool)
        area = float(m.sum())
        boundary = float(np.count_nonzero(m[1:, :] != m[:-1, :]) + np.count_nonzero(m[:, 1:] != m[:, :-1]))
        total += (16.0 / 9.0) * 2.0 * area / (math.sqrt(3.0) * edge_px ** 2) + boundary / edge_px
    return int(total * 4 ** subdivide)


def _check_vertex_estimate(masks: list[np.ndarray], edge_px: float, subdivide: int) -> None:
    n = estimated_vertices(masks, edge_px, subdivide)
    if n > MAX_VERTICES:
        area = sum(float(np.asarray(m, bool).sum()) for m in masks)
        # the edge length at which the interior alone would give MAX_VERTICES / 2
        suggest = math.sqrt((16.0 / 9.0) * 2.0 * area * 4 ** subdivide / (math.sqrt(3.0) * MAX_VERTICES / 2))
        raise InputError(f"these parts meshed with {edge_px:.3g} px edges would give about {n} vertices, more than the "
                         f"{MAX_VERTICES} a puppet may have; use --edge-length {math.ceil(suggest)} or more, "
                         "--target-vertices N, or the default density (no --edge-length)")


def build_puppet(
    source: PartSource,
    settings: BuildSettings | None = None,
    joints: tuple[bool, list[JointEdit]] | None = None,
) -> Puppet:
    """Build a puppet from a segmented reference frame.

    The stages: the parts checked (:func:`_check_parts`), their masks cleaned
    (:func:`_clean_masks`), completed under the parts in front and grown under them
    (:func:`_complete_and_grow`), outlined, jointed (:func:`_joints`), triangulated
    (:func:`_triangulate_budget`), packed into one mesh (:func:`_pack_meshes`), subdivided,
    textured (:func:`_textures`) and measured (:func:`_mesh_quality`).

    Warnings (a part without joint, dropped specks...) are issued as :class:`PuppetWarning`
    and recorded in ``meta["warnings"]``.

    Raises:
        PuppetError: an empty part, a part in several pieces, a bad joint.
        InputError: bad settings, masks of the wrong size, a reference frame over
            :data:`~neuralpuppet.puppet.sources.MAX_PUPPET_PIXELS`.
    """
    t_start = time.perf_counter()
    settings = (settings or BuildSettings()).validate()
    notes: list[str] = list(source.warnings)
    ref, layers, names = _check_parts(source)
    H, W = ref.shape[:2]

    masks = _clean_masks(layers, source.modal, settings, notes)  # 1. clean masks
    masks, completed, complete, grow = _complete_and_grow(masks, names, source.modal, settings)

    # the mesh density follows the training canvas (BuildSettings.canvas_edge_px)
    px_scale = canvas_pixel_size(masks, settings.canvas_size) if settings.target_edge_px is None else 1.0
    h = settings.target_edge_px if settings.target_edge_px is not None else settings.canvas_edge_px * px_scale
    if not settings.target_vertices:
        _check_vertex_estimate(masks, h, settings.subdivide)

    # 2. polygons and joints
    polys = [_part_polygon(m, settings.simplify_px * px_scale) for m in masks]
    joint_list, suggested = _joints(masks, polys, layers, names, joints, settings, notes)

    # 3. triangulate (choosing the edge length for a vertex budget if asked), packed back to front
    h, meshes = _triangulate_budget(polys, joint_list, h, settings)
    V, F, VP, J = _pack_meshes(meshes, joint_list, layers, names, notes)

    # 4. subdivision
    for _ in range(settings.subdivide):
        V, F, parents = midpoint_subdivide(V, F)
        VP = VP[parents[:, 0]]

    # 5. textures and atlas
    atlas, tiles = _textures(layers, masks, ref, settings, notes)
    uvs = vertex_uvs(V, VP, tiles, (atlas.shape[1], atlas.shape[0]))

    quality, min_ang = _mesh_quality(V, F, VP, polys, masks, layers, names, notes)  # checks and measures
    for n in notes:
        warnings.warn(n, PuppetWarning, stacklevel=2)
    resolved = replace(settings, grow_under_px=grow, complete_under=complete)
    meta = {
        "builder": f"neuralpuppet {__version__}",
        "source": {"kind": source.kind, "path": source.path},
        "settings": asdict(resolved),
        "triangulator": settings.triangulator,
        "target_edge_px": float(h),
        "canvas_px_per_reference_px": float(1.0 / px_scale) if settings.target_edge_px is None else None,
        "joint_rule": settings.joint_rule,
        "suggested_joints": [{"parts": [names[a], names[b]], "at": [round(float(p[0]), 2), round(float(p[1]), 2)],
                              "overlap_px": int(n)} for a, b, p, n in suggested],
        "subdivide": settings.subdivide,
        "completed_under_px": completed,
        "warnings": notes,
        "atlas_tiles": [t.to_json() for t in tiles],
        "quality": {
            "min_angle_deg": float(min_ang),
            "parts": [{k: float(v) for k, v in q.items()} for q in quality],
        },
        "build_seconds": round(time.perf_counter() - t_start, 4),
    }
    return Puppet(
        part_names=tuple(names),
        vertices=V,
        faces=F,
        uvs=uvs,
        vertex_part=VP,
        joints=J,
        atlas=atlas,
        reference=ref.copy(),
        image_size=(W, H),
        meta=meta,
    )


def _check_parts(source: PartSource):
    """The reference (H, W, 4), the layers and their names, checked: sizes, names, textures."""
    ref = source.reference
    H, W = ref.shape[:2]
    check_puppet_size(source.path or "the reference frame", W, H)  # before a mask is cut at this size
    layers = source.parts
    if not layers:
        raise PuppetError(f"{source.path or 'parts'}: no parts to build a puppet from")
    names = [l.name for l in layers]
    for l in layers:
        if not l.name or l.name != l.name.strip():
            raise InputError(f"{l.origin}: part names must be non-empty without surrounding spaces, got {l.name!r}")
        if names.count(l.name) > 1:
            raise InputError(f"{l.origin}: part name {l.name!r} is used twice; part names must be unique")
        if l.mask.shape != (H, W):
            raise InputError(f"{l.origin}: mask is {l.mask.shape[1]}x{l.mask.shape[0]} but the image is {W}x{H}; they must match")
        if l.texture is not None and l.texture.shape != (H, W, 4):
            raise InputError(f"{l.origin}: texture must be {W}x{H} RGBA, got {l.texture.shape}")
    return ref, layers, names


def _clean_masks(layers, modal: bool, settings: BuildSettings, notes: list[str]) -> list[np.ndarray]:
    """Each part's mask without specks and pinholes; a label-map part that the parts in front
    cut in pieces joined underneath (:func:`join_under_front`). Appends what it did to ``notes``."""
    masks = []
    for l in layers:
        m, n_specks, n_holes = remove_specks(np.asarray(l.mask, dtype=bool), settings.min_speck_px)
        if n_specks:
            notes.append(f"{l.origin}: dropped {n_specks} speck(s) smaller than {settings.min_speck_px} px from part {l.name!r}")
        if n_holes:
            notes.append(f"{l.origin}: filled {n_holes} hole(s) smaller than {settings.min_speck_px} px in part {l.name!r}")
        if not m.any():
            extra = f" (only specks smaller than {settings.min_speck_px} px)" if l.mask.any() else ""
            raise PuppetError(f"{l.origin}: part {l.name!r} is empty{extra}; draw it or remove it from the order")
        labels, sizes = mask_pieces(m)
        if len(sizes) > 1 and modal:
            joined = join_under_front(m, layers, masks_in=[np.asarray(x.mask, dtype=bool) for x in layers], k=len(masks))
            if joined is not None:
                notes.append(f"{l.origin}: part {l.name!r} is cut in {len(sizes)} pieces by the parts in front of it; joined them underneath")
                m = joined
                labels, sizes = mask_pieces(m)
        if len(sizes) > 1:  # two eyes on one layer, buttons: meshed piece by piece, moved as one part
            notes.append(f"{l.origin}: part {l.name!r} is in {len(sizes)} separate pieces "
                         f"({', '.join(str(int(s)) for s in np.sort(sizes)[::-1][:4])} px); they are meshed separately "
                         "and move as one part (tied together by the ARAP term)")
        masks.append(m)
    return masks


def _complete_and_grow(masks: list[np.ndarray], names, modal: bool, settings: BuildSettings):
    """The masks completed under the parts hung in front of them (``complete_under``) and grown
    under the parts in front (``grow_under_px``); defaults resolved by the source's kind.

    Returns:
        masks, completed (part name -> pixels added underneath), complete, grow (as resolved).
    """
    complete = settings.complete_under if settings.complete_under is not None else bool(modal)
    grow = settings.grow_under_px if settings.grow_under_px is not None else (3 if modal else 0)
    completed = {}
    if complete:  # reported in meta["completed_under_px"], not as a warning: it is the default
        # the parts that hang from each part (the tree of the label map as it is, grown as below)
        grown = grow_under(masks, grow) if grow else masks
        under = hung_in_front(kinematic_parents(_find_joints(grown, settings.min_overlap_px), grown), len(masks))
        reach = settings.complete_max_px * canvas_pixel_size(masks, settings.canvas_size)
        masks, added = complete_under_front(masks, int(round(reach)), under)
        completed = {names[k]: n for k, n in enumerate(added) if n}
    if grow:
        masks = grow_under(masks, grow)
    return masks, completed, complete, grow


def _joints(masks, polys, layers, names, joints, settings: BuildSettings, notes: list[str]):
    """The joints ``[(a, b, (2,) point)]`` by the joint rule, edited by the joints file and
    placed inside both parts, and the overlaps left as suggestions; notes the parts left
    without a joint."""
    overlaps = _find_joints(masks, settings.min_overlap_px)
    overlapping = {k for (a, b, _, _) in overlaps for k in (a, b)}
    joint_list, suggested = (kinematic_joints(overlaps, masks) if settings.joint_rule == "tree"
                             else ([(a, b, p) for a, b, p, _ in overlaps], []))
    joint_list = _edit_joints(joint_list, joints, names, polys, masks, {(a, b) for a, b, _, _ in suggested})
    made = {(a, b) for a, b, _ in joint_list}
    suggested = [j for j in suggested if (j[0], j[1]) not in made]
    joint_list = _place_joints(joint_list, polys, names, notes)
    has_joint = {k for (a, b, _) in joint_list for k in (a, b)}
    if len(layers) > 1:
        for k, n in enumerate(names):
            if k not in has_joint and k not in overlapping:
                notes.append(f"{layers[k].origin}: part {n!r} overlaps no other part, so it gets no joint (it will move freely)")
            elif k not in has_joint:
                notes.append(f"{layers[k].origin}: part {n!r} has no joint left after the joints file (it will move freely)")
    return joint_list, suggested


def _triangulate_budget(polys, joint_list, h: float, settings: BuildSettings):
    """Each part triangulated at edge length ``h``, or, with ``target_vertices``, at the edge
    length found for that budget (three tries). Returns the edge length used and the meshes."""
    if settings.target_vertices:
        budget = settings.target_vertices / 4.0**settings.subdivide
        area = sum(p.area for p in polys)
        h = max(math.sqrt(area / (0.75 * budget)), 0.5)
        for _ in range(3):
            meshes = _triangulate_all(polys, joint_list, h, settings)
            n = sum(len(m.vertices) for m in meshes)
            if abs(n - budget) <= 0.1 * budget:
                break
            h = max(h * math.sqrt(n / budget), 0.5)
    return h, _triangulate_all(polys, joint_list, h, settings)


def _pack_meshes(meshes, joint_list, layers, names, notes: list[str]):
    """The parts' meshes as one, back to front: vertices (V, 2), faces (F, 3), each vertex's part
    (V,) and the joints (J, 2) as pairs of vertex indices (their Steiner points)."""
    verts, faces, vpart, offsets = [], [], [], []
    base = 0
    for k, m in enumerate(meshes):
        if not m.complete:
            notes.append(f"{layers[k].origin}: mesh refinement of part {names[k]!r} stopped at its limit; some triangles may be below the size/angle targets")
        offsets.append(base)
        verts.append(m.vertices)
        faces.append(m.faces + base)
        vpart.append(np.full(len(m.vertices), k, dtype=np.int64))
        base += len(m.vertices)
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    VP = np.concatenate(vpart)
    J = np.array(
        [[offsets[a] + meshes[a].steiner[ia], offsets[b] + meshes[b].steiner[ib]] for (a, b, _), (ia, ib) in zip(joint_list, _steiner_slots(joint_list, len(meshes)))],
        dtype=np.int64,
    ).reshape(-1, 2)
    return V, F, VP, J


def _textures(layers, masks, ref: np.ndarray, settings: BuildSettings, notes: list[str]):
    """Each part's texture (its own layer's, or the reference with what is hidden filled in,
    :func:`~neuralpuppet.puppet.inpaint.fill_hidden`) packed into the atlas: (atlas, tiles)."""
    H, W = ref.shape[:2]
    textures, keep_alpha = [], []
    for k, l in enumerate(layers):
        if l.texture is not None:
            textures.append(l.texture)
            keep_alpha.append(True)
            continue
        front = np.zeros((H, W), dtype=bool)
        for m in masks[k + 1 :]:
            front |= m
        visible = masks[k] & ~front & (ref[..., 3] > 0)
        if not visible.any():
            notes.append(f"{l.origin}: part {l.name!r} is hidden everywhere in the reference; its texture is the reference under it")
        textures.append(fill_hidden(ref, masks[k], visible))
        keep_alpha.append(False)
    return pack_atlas(textures, masks, settings.atlas_pad_px, keep_alpha)


def _mesh_quality(V, F, VP, polys, masks, layers, names, notes: list[str]):
    """Each part's mesh checked (one piece per piece of its outline) and measured against its
    mask (:func:`~neuralpuppet.geometry.mesh.mask_quality`); the smallest angle of all."""
    quality = []
    for k in range(len(layers)):
        sel = np.flatnonzero(VP == k)
        remap = np.full(len(V), -1, dtype=np.int64)
        remap[sel] = np.arange(len(sel))
        fk = remap[F[VP[F[:, 0]] == k]]
        n_comp, _ = connected_components(len(sel), fk)
        if n_comp != len(getattr(polys[k], "geoms", [polys[k]])):  # pragma: no cover - one mesh per piece
            raise PuppetError(f"{layers[k].origin}: the mesh of part {names[k]!r} fell into {n_comp} pieces (internal error)")
        quality.append(mask_quality(V[sel], fk, masks[k], region=pixel_region(masks[k])))
    min_ang = min_angle_deg(V, F)
    if min_ang < 20.0:
        notes.append(f"smallest triangle angle is {min_ang:.1f} degrees, below 20 (try a smaller --edge-length)")
    return quality, min_ang


def join_under_front(mask: np.ndarray, layers, masks_in: list[np.ndarray], k: int) -> np.ndarray | None:
    """Amodal completion of a label-map part that the parts in front of it cut in pieces.

    Adds the part's convex hull where it lies under the parts in front (never over the
    background). Returns the joined mask, or None if that does not make it one piece.
    """
    front = np.zeros_like(mask)
    for m in masks_in[k + 1 :]:
        front |= m
    joined = mask | (convex_hull_mask(mask) & front)
    return joined if len(mask_pieces(joined)[1]) == 1 else None


def convex_hull_mask(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: the convex hull of a non-empty mask's pixels, filled."""
    import cv2

    ys, xs = np.nonzero(mask)
    filled = np.zeros(mask.shape, np.uint8)
    cv2.fillPoly(filled, [cv2.convexHull(np.stack([xs, ys], 1).astype(np.int32))], 1)
    return filled.astype(bool)


def hung_in_front(parents: dict[int, tuple[int, tuple]], n_parts: int) -> list[set[int]]:
    """Per part, the parts hung from it (``parents``, from :func:`kinematic_parents`) that are
    drawn in front of it (parts are back to front)."""
    out: list[set[int]] = [set() for _ in range(n_parts)]
    for child, (parent, _) in parents.items():
        if child > parent:
            out[parent].add(child)
    return out


def complete_under_front(masks: list[np.ndarray], reach_px: int,
                         under: list[set[int]] | None = None) -> tuple[list[np.ndarray], list[int]]:
    """Amodal completion of label-map parts (back to front) under the parts in front of them.

    ``under[k]``, if given, names the front parts that part ``k`` may continue under (the build
    passes :func:`hung_in_front`: a part continues under the parts hung from it, a body under
    its hand and its head, whose moves about their hinges reveal it; a limb drawn behind the
    torso, or a leg behind the other leg, keeps the outline the label map gives it: on gbot,
    completing those too moved its fits from 98.3 to 95.7 % PCK@0.05, the legs' look-alike
    trade no longer putting its side-on legs right). Default: every part in front.

    A part continues where its convex hull lies under those parts (never over
    the background), reached from its visible pixels through that region (geodesic, so an
    island of the hull under a front part that the part does not touch is not added) and
    at most ``reach_px`` pixels from them. A part in several pieces (two eyes on one layer)
    is completed piece by piece, so the pieces are not merged.

    Args:
        masks: (H, W) bool masks, back to front, as the label map shows them.
        reach_px: the furthest reach, reference pixels.

    Returns:
        the completed masks and, per part, the pixels added.
    """
    cross = ndimage.generate_binary_structure(2, 1)
    out, added = [], []
    for k, m in enumerate(masks):
        front = np.zeros_like(m)
        for j in range(k + 1, len(masks)):
            if under is None or j in under[k]:
                front |= masks[j]
        grown = m.copy()
        if front.any() and reach_px > 0:
            labels, sizes = mask_pieces(m)
            for piece in range(1, len(sizes) + 1):
                sel = labels == piece
                allowed = (convex_hull_mask(sel) & front) | sel
                grown |= ndimage.binary_dilation(sel, cross, iterations=reach_px, mask=allowed)
        out.append(grown)
        added.append(int(grown.sum() - m.sum()))
    return out, added


def grow_under(masks: list[np.ndarray], px: int) -> list[np.ndarray]:
    """Grow each mask up to ``px`` pixels into the masks of the parts in front of it.

    The growth is geodesic (one pixel at a time, staying inside the front parts), so a part
    stays in one piece and never grows into the background.
    """
    out = [m.copy() for m in masks]
    cross = ndimage.generate_binary_structure(2, 1)
    for k in range(len(masks) - 1):
        front = np.zeros_like(masks[k])
        for m in masks[k + 1 :]:
            front |= m
        g = masks[k]
        for _ in range(px):
            g = g | (ndimage.binary_dilation(g, cross) & front)
        out[k] = g
    return out


def canvas_pixel_size(masks: list[np.ndarray], canvas_size: int, fill: float = 0.9) -> float:
    """Reference pixels per pixel of a ``canvas_size`` training canvas.

    The frames loader fits the character's box into the canvas with a 5 % margin each side
    (``fill`` = 0.9 of the side); the reference's box of all parts stands in for the box of
    the footage (a character that moves beyond it is fitted smaller, so the mesh is, if
    anything, a little finer than asked).
    """
    union = np.zeros_like(masks[0], dtype=bool)
    for m in masks:
        union |= m
    rows, cols = np.nonzero(union.any(1))[0], np.nonzero(union.any(0))[0]
    side = max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)
    return float(side) / (fill * canvas_size)


def kinematic_parents(overlaps, masks: list[np.ndarray]) -> dict[int, tuple[int, tuple]]:
    """The kinematic tree among overlapping parts: per part hung from another, ``(parent,
    overlap)`` (the overlap it hinges by, as in ``overlaps``); roots are absent.

    The skeleton's tree rule (:func:`~neuralpuppet.puppet.skeleton.hang_parts`) over the
    overlaps: one tree per connected group of parts, rooted at its part with the most
    overlapping neighbours (ties: the larger part); breadth first, so each part hinges to a part
    one hinge nearer the root (ties in hinge count: the larger overlap).

    Args:
        overlaps: (a, b, (2,) centroid, overlap pixels) of each overlapping pair.
        masks: the parts' masks (their areas break ties for the root).
    """
    adj: list[dict[int, tuple[float, tuple]]] = [{} for _ in masks]
    for a, b, p, n in overlaps:
        adj[a][b] = adj[b][a] = (n, (a, b, p, n))
    order, parent, via, _ = hang_parts(adj, [int(m.sum()) for m in masks])
    return {v: (parent[v], via[v]) for v in order if parent[v] is not None}


def kinematic_joints(overlaps, masks: list[np.ndarray]):
    """The joints of the kinematic tree among overlapping parts (``BuildSettings.joint_rule``,
    :func:`kinematic_parents`).

    Returns:
        joints [(a, b, centroid)] of the tree (a forest where parts do not all connect), and
        the other overlaps [(a, b, centroid, pixels)] as suggestions.
    """
    tree = kinematic_parents(overlaps, masks)
    used = {(e[0], e[1]) for _, e in tree.values()}
    joints = [(e[0], e[1], e[2]) for _, e in tree.values()]
    suggested = [o for o in overlaps if (o[0], o[1]) not in used]
    return sorted(joints, key=lambda j: (j[0], j[1])), suggested


def _find_joints(masks: list[np.ndarray], min_px: int) -> list[tuple[int, int, np.ndarray, int]]:
    """(a, b, (2,) centroid, overlap pixels) for every pair of parts overlapping in >= min_px pixels."""
    out = []
    boxes = [ndimage.find_objects(m.astype(np.uint8))[0] for m in masks]
    for a in range(len(masks)):
        for b in range(a + 1, len(masks)):
            ya, xa = boxes[a]
            yb, xb = boxes[b]
            y0, y1 = max(ya.start, yb.start), min(ya.stop, yb.stop)
            x0, x1 = max(xa.start, xb.start), min(xa.stop, xb.stop)
            if y1 <= y0 or x1 <= x0:
                continue
            ov = masks[a][y0:y1, x0:x1] & masks[b][y0:y1, x0:x1]
            if ov.sum() < min_px:
                continue
            ys, xs = np.nonzero(ov)
            out.append((a, b, np.array([xs.mean() + x0 + 0.5, ys.mean() + y0 + 0.5]), int(ov.sum())))
    return out


def _edit_joints(joint_list, joints, names, polys, masks, suggested=frozenset()):
    if joints is None:
        return joint_list
    auto, edits = joints
    index = {n: k for k, n in enumerate(names)}
    current = {(a, b): p for a, b, p in joint_list} if auto else {}
    for e in edits:
        for n in e.parts:
            if n not in index:
                raise InputError(f"{e.where}: no part named {n!r} (parts: {', '.join(names)})")
        a, b = sorted((index[e.parts[0]], index[e.parts[1]]))
        if e.at is None:
            if (a, b) not in current and (a, b) in suggested:
                continue  # an overlap the tree rule did not make a hinge: nothing to remove
            if (a, b) not in current:
                raise InputError(f"{e.where}: there is no joint between {names[a]!r} and {names[b]!r} to remove")
            del current[(a, b)]
            continue
        pt = shapely.Point(e.at)
        for k in (a, b):
            d = polys[k].distance(pt)
            if d > 1.0:
                raise InputError(f"{e.where}: joint at ({e.at[0]:g}, {e.at[1]:g}) is {d:.1f} px outside part {names[k]!r}; a joint must lie inside both parts")
        current[(a, b)] = np.asarray(e.at, dtype=np.float64)
    return [(a, b, p) for (a, b), p in sorted(current.items())]


def _place_joints(joint_list, polys, names, notes, margin: float = 0.5):
    """Move each joint strictly inside both part polygons (at least ``margin`` px in if it fits)."""
    out = []
    for a, b, p in joint_list:
        inter = shapely.intersection(polys[a], polys[b])
        if inter.is_empty or inter.area <= 0:
            raise PuppetError(f"joint between {names[a]!r} and {names[b]!r}: the two parts' outlines do not overlap")
        pt = shapely.Point(p)
        target = None
        for m in (margin, 0.25, 0.05):
            safe = inter.buffer(-m)
            if not safe.is_empty:
                target = safe
                break
        if target is None:
            q = np.asarray(inter.representative_point().coords[0])
        elif target.contains(pt):
            q = np.asarray(p, dtype=np.float64)
        else:
            q = np.asarray(nearest_points(target, pt)[0].coords[0])
            q = q + 1e-3 * (q - np.asarray(p)) / max(np.hypot(*(q - p)), 1e-12)  # just inside
            if not target.contains(shapely.Point(q)):
                q = np.asarray(target.representative_point().coords[0])
        moved = float(np.hypot(*(q - p)))
        if moved > 1.0:
            notes.append(
                f"joint {names[a]!r}-{names[b]!r}: the overlap centroid ({p[0]:.1f}, {p[1]:.1f}) is outside the overlap, "
                f"moved {moved:.1f} px to ({q[0]:.1f}, {q[1]:.1f})"
            )
        out.append((a, b, q))
    return out


def _steiner_slots(joint_list, n_parts):
    """For each joint, its index in part a's and part b's Steiner point list (shared if equal)."""
    points = [[] for _ in range(n_parts)]
    slots = []
    for a, b, p in joint_list:
        pair = []
        for k in (a, b):
            hit = next((i for i, q in enumerate(points[k]) if np.allclose(q, p, atol=1e-9)), None)
            if hit is None:
                points[k].append(p)
                hit = len(points[k]) - 1
            pair.append(hit)
        slots.append(tuple(pair))
    return slots


def _part_polygon(mask: np.ndarray, simplify_px: float):
    """A part's outline: a Polygon, or a MultiPolygon (one polygon a piece) for a part in pieces."""
    labels, sizes = mask_pieces(mask)
    if len(sizes) == 1:
        return mask_to_polygon(mask, simplify_px)
    return shapely.MultiPolygon([mask_to_polygon(labels == i + 1, simplify_px) for i in range(len(sizes))])


def _triangulate_part(poly, h, pts: np.ndarray, settings) -> TriMesh:
    """One part's mesh; a part in pieces gets one mesh a piece, packed together (each joint
    point goes to the piece that holds it)."""
    if poly.geom_type == "Polygon":
        return triangulate_polygon(poly, h, settings.min_angle_deg, pts, backend=settings.triangulator)
    pieces = list(poly.geoms)
    owner = np.array([int(np.argmin([g.distance(shapely.Point(q)) for g in pieces])) for q in pts], np.int64)
    verts, faces, steiner, base, complete = [], [], np.zeros(len(pts), np.int64), 0, True
    for i, g in enumerate(pieces):
        mine = np.nonzero(owner == i)[0]
        m = triangulate_polygon(g, h, settings.min_angle_deg, pts[mine].reshape(-1, 2), backend=settings.triangulator)
        verts.append(m.vertices)
        faces.append(m.faces + base)
        steiner[mine] = m.steiner + base
        base += len(m.vertices)
        complete &= m.complete
    return TriMesh(np.concatenate(verts), np.concatenate(faces), steiner, complete)


def _triangulate_all(polys, joint_list, h, settings):
    points = [[] for _ in polys]
    for (a, b, p), (ia, ib) in zip(joint_list, _steiner_slots(joint_list, len(polys))):
        if ia == len(points[a]):
            points[a].append(p)
        if ib == len(points[b]):
            points[b].append(p)
    return [_triangulate_part(poly, h, np.asarray(pts, np.float64).reshape(-1, 2), settings)
            for poly, pts in zip(polys, points)]
