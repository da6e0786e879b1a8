"""Ground truth for any character: where points of the character are in every frame.

Two kinds, read from whatever the user has:

* **Point tracks** (:class:`PointTracks`): named points and, per frame, their pixel position
  and visibility; a point may be missing from a frame. This is what the paper's Table 2
  measures (PCK of annotated keypoints). Read from neuralpuppet's own JSON format
  (:data:`TRACKS_FORMAT`, below) or from COCO keypoint annotations (the export of CVAT,
  Label Studio and most annotation tools).
* **Rigs** (:class:`MeshRig`, :class:`AffineRig`): the character's own animation rig, which
  carries *any* template point into every frame exactly:

  - ``gbot``-style skinned meshes: per part a triangle mesh whose vertices move per frame; a
    point moves with its barycentric coordinates (the rig is linear per triangle);
  - ``brawler``-style cut-out parts: per part and frame a 2 x 3 affine map from the part's
    image to the frame, a per-frame draw order and parts that may be missing;
  - ``neuralpuppet synth`` characters: per part and frame an affine map from the reference
    frame's pixels.

  Every rig also has per-frame label maps of the visible parts, which say whether a
  carried point is visible (the top-most part there is its own part).

:func:`load_truth` tells the formats apart. A rig becomes point tracks through
:func:`rig_tracks` over template points (:func:`template_points`: a grid over the parts of
the reference frame), which is also what ``neuralpuppet keypoints convert`` writes.

Point-tracks JSON (``"format": "neuralpuppet.point_tracks"``, ``"version": 1``)::

    {"format": "neuralpuppet.point_tracks", "version": 1,
     "points": ["nose", {"name": "left_hand", "part": "LeftArm"}],
     "frames": {"walk_000.png": {"nose": [120.5, 80.0], "left_hand": [88.0, 140.2, 0]},
                "walk_001.png": {"nose": [121.0, 80.5]}}}

``points`` lists the names (optionally with the puppet part each belongs to). Per frame
(keyed by file name), a point is ``[x, y]`` (visible), ``[x, y, 0]`` (its position is known
but it is hidden behind another part) or absent / ``null`` (not annotated). Positions are
pixels of that frame, x right, y down, the top-left corner of the image at (0, 0), so the
centre of the top-left pixel is (0.5, 0.5).

Positions everywhere in this module are frame pixels of the ground truth's own frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neuralpuppet.errors import InputError
from neuralpuppet.geometry.locate import locate_nearest
from neuralpuppet.utils.io import read_image, read_json

TRACKS_FORMAT = "neuralpuppet.point_tracks"
TRACKS_VERSION = 1
GROUND_TRUTH_NAME = "ground_truth.json"


class UnknownTruthFormat(InputError):
    """A JSON file that is none of the ground-truth formats this module reads."""


# ---------------------------------------------------------------------------------------------
# point tracks
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PointTracks:
    """Named points per frame. P points, N frames.

    Attributes:
        names: (P,) point names.
        frames: (N,) frame file names (base names, as in the frames folder).
        xy: (N, P, 2) float64 positions in frame pixels; NaN where not annotated.
        visible: (N, P) bool: annotated and not hidden.
        parts: (P,) the part each point belongs to, or None where unknown.
        kind: where the tracks came from ("tracks", "coco", or a rig's kind).
        source: the file they were read from.
        template: (P, 2) positions in the template (reference) image, NaN where unknown, or
            None: for a rig, the template points it was sampled from (the reference frame's
            pixels, which for a synth character is not one of its frames).
    """

    names: tuple[str, ...]
    frames: tuple[str, ...]
    xy: np.ndarray
    visible: np.ndarray
    parts: tuple[str | None, ...]
    kind: str = "tracks"
    source: str = ""
    template: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        N, P = len(self.frames), len(self.names)
        if self.xy.shape != (N, P, 2) or self.visible.shape != (N, P) or len(self.parts) != P:
            raise InputError(f"point tracks: inconsistent shapes xy {self.xy.shape}, visible "
                             f"{self.visible.shape} for {N} frames and {P} points")
        if len(set(self.names)) != P:
            raise InputError(f"{self.source or 'point tracks'}: point names are not unique")

    def frame_index(self, name: str) -> int | None:
        """Index of a frame by file name (base name match), None if it has no annotation."""
        idx = {Path(f).name: i for i, f in enumerate(self.frames)}
        return idx.get(Path(name).name)

    def for_frames(self, names) -> tuple[np.ndarray, np.ndarray]:
        """Positions and visibility for the given frame names, in that order.

        Returns:
            xy (M, P, 2) NaN and visible (M, P) False for frames without annotations.
        """
        idx = {Path(f).name: i for i, f in enumerate(self.frames)}
        xy = np.full((len(names), len(self.names), 2), np.nan)
        vis = np.zeros((len(names), len(self.names)), bool)
        for j, n in enumerate(names):
            i = idx.get(Path(n).name)
            if i is not None:
                xy[j], vis[j] = self.xy[i], self.visible[i]
        return xy, vis

    def to_json(self) -> dict:
        """The point-tracks JSON document (see the module docstring)."""
        pts = [n if p is None else {"name": n, "part": p} for n, p in zip(self.names, self.parts)]
        frames = {}
        for i, f in enumerate(self.frames):
            row = {}
            for j, n in enumerate(self.names):
                x, y = self.xy[i, j]
                if np.isfinite(x) and np.isfinite(y):
                    xy = [round(float(x), 3), round(float(y), 3)]
                    row[n] = xy if self.visible[i, j] else xy + [0]
            frames[Path(f).name] = row
        doc = {"format": TRACKS_FORMAT, "version": TRACKS_VERSION,
               "coordinates": "frame pixels, x right, y down, top-left image corner at (0, 0)",
               "converted_from": self.kind if self.kind != "tracks" else None,
               "points": pts, "frames": frames}
        if self.template is not None:
            doc["template"] = {n: [round(float(x), 3), round(float(y), 3)]
                               for n, (x, y) in zip(self.names, self.template) if np.isfinite(x)}
        return doc


def _parse_tracks(doc: dict, path: Path) -> PointTracks:
    if doc.get("version") != TRACKS_VERSION:
        raise InputError(f"{path}: point-tracks version {doc.get('version')} is not supported "
                         f"(this neuralpuppet reads version {TRACKS_VERSION})")
    pts, frames = doc.get("points"), doc.get("frames")
    if not isinstance(pts, list) or not pts:
        raise InputError(f"{path}: 'points' must be a non-empty list of point names")
    if not isinstance(frames, dict) or not frames:
        raise InputError(f"{path}: 'frames' must map frame file names to their points")
    names, parts = [], []
    for p in pts:
        if isinstance(p, str):
            names.append(p)
            parts.append(None)
        elif isinstance(p, dict) and isinstance(p.get("name"), str):
            if p.get("part") is not None and not isinstance(p["part"], str):
                raise InputError(f"{path}: point {p['name']!r}: 'part' must be a part name, got {_short(p['part'])}")
            names.append(p["name"])
            parts.append(p.get("part"))
        else:
            raise InputError(f"{path}: each entry of 'points' is a name or {{\"name\": ..., \"part\": ...}}, "
                             f"got {_short(p)}")
    col = {n: j for j, n in enumerate(names)}
    fnames = list(frames)
    xy = np.full((len(fnames), len(names), 2), np.nan)
    vis = np.zeros((len(fnames), len(names)), bool)
    for i, f in enumerate(fnames):
        row = frames[f]
        if row is None:
            continue
        if not isinstance(row, dict):
            raise InputError(f"{path}: frame {f!r}: expected an object of point name -> [x, y]")
        for n, v in row.items():
            if n not in col:
                raise InputError(f"{path}: frame {f!r} names point {n!r}, which is not in 'points'")
            if v is None:
                continue
            if not _is_point(v):
                raise InputError(f"{path}: frame {f!r}, point {n!r}: expected [x, y] or [x, y, visible] "
                                 f"(finite numbers, visible 0 or 1), got {_short(v)}")
            xy[i, col[n]] = v[:2]
            vis[i, col[n]] = bool(v[2]) if len(v) == 3 else True
    template = None
    if doc.get("template") is not None:
        if not isinstance(doc["template"], dict):
            raise InputError(f"{path}: 'template' must map point names to [x, y]")
        template = np.full((len(names), 2), np.nan)
        for n, v in doc["template"].items():
            if n not in col:
                raise InputError(f"{path}: 'template' names point {n!r}, which is not in 'points'")
            if not _is_point(v) or len(v) != 2:
                raise InputError(f"{path}: template point {n!r}: expected [x, y] (finite numbers), got {_short(v)}")
            template[col[n]] = v[:2]
    kind = doc.get("converted_from") or "tracks"
    if not isinstance(kind, str):
        raise InputError(f"{path}: 'converted_from' must be a string, got {_short(kind)}")
    return PointTracks(tuple(names), tuple(fnames), xy, vis, tuple(parts), kind, str(path), template)


def _is_number(c) -> bool:
    """A finite JSON number (not a boolean; an integer too large for a float is not finite)."""
    if isinstance(c, bool) or not isinstance(c, (int, float)):
        return False
    try:
        return bool(np.isfinite(float(c)))
    except OverflowError:
        return False


def _is_point(v) -> bool:
    """``[x, y]`` or ``[x, y, visible]`` with finite numbers and a 0/1 or boolean flag."""
    if not isinstance(v, (list, tuple)) or len(v) not in (2, 3):
        return False
    flag_ok = len(v) == 2 or ((isinstance(v[2], bool) or _is_number(v[2])) and v[2] in (0, 1))
    return flag_ok and all(_is_number(c) for c in v[:2])


def _short(v, n: int = 60) -> str:
    """``repr(v)`` cut to ``n`` characters, on one line (for messages about a bad value)."""
    r = " ".join(repr(v).split())
    return r if len(r) <= n else r[: n - 3] + "..."


def _far_outside(x: float, y: float, W: float, H: float) -> bool:
    """More than one frame size outside the W x H frame: a corrupt file or another frame's
    coordinates, not a point the annotator placed just past the edge (the puppet's rule for
    its vertices)."""
    return not (-W <= x <= 2 * W and -H <= y <= 2 * H)


def _parse_coco(doc: dict, path: Path) -> PointTracks:
    """COCO keypoints: ``categories[].keypoints`` names, ``images[]`` (id, file_name),
    ``annotations[]`` (image_id, category_id, keypoints = [x, y, v] * P) with v = 0 not
    labelled, 1 labelled but hidden, 2 visible. One annotated character per image.
    Coordinates are taken as continuous pixels with the image's top-left corner at (0, 0),
    as CVAT and Label Studio export them."""
    cats = [c for c in doc.get("categories", []) if isinstance(c, dict) and c.get("keypoints")]
    if not cats:
        raise InputError(f"{path}: COCO file has no category with keypoints")
    if len(cats) > 1:
        raise InputError(f"{path}: COCO file has {len(cats)} categories with keypoints; expected one character")
    cat = cats[0]
    kps = cat["keypoints"]
    if not isinstance(kps, list) or not all(isinstance(n, str) and n for n in kps):
        raise InputError(f"{path}: the category's 'keypoints' must be a list of point names, got {_short(kps)}")
    names = tuple(kps)
    P = len(names)
    images, sizes = {}, {}
    for im in doc.get("images", []):
        try:
            images[im["id"]] = Path(str(im["file_name"])).name
        except (KeyError, TypeError):
            raise InputError(f"{path}: COCO image entry without id / file_name: {_short(im)}") from None
        w, h = im.get("width"), im.get("height")
        if _is_number(w) and _is_number(h) and w > 0 and h > 0:
            sizes[im["id"]] = (float(w), float(h))
    rows: dict[str, np.ndarray] = {}
    for ann in doc.get("annotations", []):
        if not isinstance(ann, dict) or ann.get("category_id", cat.get("id")) != cat.get("id"):
            continue
        if ann.get("image_id") not in images:
            raise InputError(f"{path}: annotation {ann.get('id')} points at unknown image {ann.get('image_id')}")
        kp = ann.get("keypoints")
        if not isinstance(kp, list) or len(kp) != 3 * P:
            raise InputError(f"{path}: annotation {ann.get('id')}: expected {3 * P} keypoint numbers "
                             f"([x, y, v] for each of {P} points), got {len(kp) if isinstance(kp, list) else kp!r}")
        name = images[ann["image_id"]]
        if name in rows:
            raise InputError(f"{path}: image {name} has more than one annotated character")
        for j in range(P):
            x, y, v = kp[3 * j:3 * j + 3]
            where = f"{path}: annotation {_short(ann.get('id'))} ({name}), point {names[j]!r}"
            if not (_is_number(x) and _is_number(y)):
                raise InputError(f"{where}: x and y must be finite numbers, got {_short([x, y])}")
            if isinstance(v, bool) or v not in (0, 1, 2):
                raise InputError(f"{where}: visibility must be 0 (not labelled), 1 (hidden) or 2 (visible), "
                                 f"got {_short(v)}")
            if v > 0 and ann["image_id"] in sizes and _far_outside(x, y, *sizes[ann["image_id"]]):
                W, H = sizes[ann["image_id"]]
                raise InputError(f"{where}: ({x:g}, {y:g}) lies far outside the {W:g} x {H:g} image")
        rows[name] = np.asarray(kp, np.float64).reshape(P, 3)
    if not rows:
        raise InputError(f"{path}: COCO file has no keypoint annotations")
    fnames = tuple(rows)
    arr = np.stack([rows[f] for f in fnames])  # (N, P, 3)
    xy = np.where((arr[..., 2:] > 0), arr[..., :2], np.nan)
    vis = arr[..., 2] >= 2
    return PointTracks(names, fnames, xy, vis, (None,) * P, "coco", str(path))


# ---------------------------------------------------------------------------------------------
# rigs
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Rig:
    """A character's rig: any point of part k in frame i has an exact position in frame j.

    Subclasses define the part coordinates; K parts, N frames.

    Attributes:
        kind: "mesh rig" (gbot), "cut-out rig" (brawler) or "synth".
        folder: the folder of ground_truth.json (frames and masks are relative to it).
        part_names: (K,) in label order (label k + 1 in the label maps is part k).
        frame_names: (N,) frame file names.
        image_size: (W, H) of every frame.
        mask_files: (N,) label-map files relative to ``folder``.
        reference_frame: the frame whose pixels are the template's, or None when the template
            is a separate reference image (synth: its affines map reference pixels).
    """

    kind: str
    folder: Path
    part_names: tuple[str, ...]
    frame_names: tuple[str, ...]
    image_size: tuple[int, int]
    mask_files: tuple[str, ...]
    reference_frame: str | None

    def __len__(self) -> int:
        return len(self.frame_names)

    def index(self, name: str) -> int:
        idx = {Path(f).name: i for i, f in enumerate(self.frame_names)}
        if Path(name).name not in idx:
            raise InputError(f"{self.folder / GROUND_TRUTH_NAME}: has no frame named {Path(name).name}")
        return idx[Path(name).name]

    def labels(self, n: int) -> np.ndarray:
        """(H, W) int label map of frame n: 0 background, k + 1 where part k is on top."""
        lab = read_image(self.folder / self.mask_files[n], "raw")
        if lab.ndim != 2:
            raise InputError(f"{self.folder / self.mask_files[n]}: a label map must have one channel")
        return lab.astype(np.int64)

    def reference_labels(self) -> np.ndarray:
        """(H, W) label map of the template image."""
        return self.labels(self.index(self.reference_frame))

    # subclasses: part coordinates
    def to_part(self, n: int | None, points: np.ndarray, parts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Part coordinates of frame-n points (n None: the template image).

        Returns:
            local (M, D) and inside (M,) bool: the point lies on the part's rig geometry
            (outside, the part's nearest piece is extrapolated).
        """
        raise NotImplementedError

    def from_part(self, n: int, local: np.ndarray, parts: np.ndarray) -> np.ndarray:
        """(M, 2) frame-n positions of part coordinates; NaN where the part is absent in frame n."""
        raise NotImplementedError

    def present(self, n: int) -> np.ndarray:
        """(K,) bool: the part is drawn in frame n."""
        return np.ones(len(self.part_names), bool)


@dataclass(frozen=True, eq=False)
class MeshRig(Rig):
    """Per-part triangle meshes whose vertices move per frame (gbot).

    Attributes:
        triangles: (K,) arrays (T_k, 3) int.
        vertices: (N,) lists of (K,) arrays (V_k, 2) frame pixels, or None where the part is absent.
    """

    triangles: tuple = ()
    vertices: tuple = ()

    def to_part(self, n, points, parts):
        n = self.index(self.reference_frame) if n is None else int(n)
        p = np.asarray(points, float).reshape(-1, 2)
        k = np.broadcast_to(np.asarray(parts, np.int64), (len(p),))
        local = np.full((len(p), 4), np.nan)
        inside = np.zeros(len(p), bool)
        for part in np.unique(k):
            rows = np.nonzero(k == part)[0]
            verts = self.vertices[n][part]
            if verts is None:
                continue
            face, bary, ins = locate_nearest(verts, self.triangles[part], p[rows])
            ok = face >= 0
            local[rows[ok], 0] = face[ok]
            local[rows[ok], 1:] = bary[ok]
            inside[rows] = ins
        return local, inside

    def from_part(self, n, local, parts):
        local = np.asarray(local, float).reshape(-1, 4)
        k = np.broadcast_to(np.asarray(parts, np.int64), (len(local),))
        out = np.full((len(local), 2), np.nan)
        for part in np.unique(k):
            verts = self.vertices[int(n)][part]
            if verts is None:
                continue
            rows = np.nonzero((k == part) & np.isfinite(local[:, 0]))[0]
            tri = verts[self.triangles[part][local[rows, 0].astype(np.int64)]]  # (m, 3, 2)
            out[rows] = (local[rows, 1:, None] * tri).sum(1)
        return out

    def present(self, n):
        return np.array([v is not None for v in self.vertices[int(n)]])


@dataclass(frozen=True, eq=False)
class AffineRig(Rig):
    """Per-part, per-frame affine maps from part coordinates to frame pixels (brawler, synth).

    Attributes:
        affines: (N, K, 2, 3) float64, NaN where the part is absent from the frame.
        template_label_map: (H, W) label map of the template image when it is not a frame
            (synth: the reference image, whose part maps are the identity).
        part_sizes: (K, 2) the part images' (w, h), points outside are not on the part; None: unbounded.
    """

    affines: np.ndarray = None
    template_label_map: np.ndarray | None = field(default=None, repr=False)
    part_sizes: np.ndarray | None = None

    def reference_labels(self) -> np.ndarray:
        if self.reference_frame is None and self.template_label_map is not None:
            return self.template_label_map
        return super().reference_labels()

    def to_part(self, n, points, parts):
        p = np.asarray(points, float).reshape(-1, 2)
        k = np.broadcast_to(np.asarray(parts, np.int64), (len(p),))
        if n is None and self.reference_frame is None:  # the synth reference image: identity maps
            local = p.copy()
            return local, np.ones(len(p), bool)
        n = self.index(self.reference_frame) if n is None else int(n)
        A = self.affines[n, k]  # (M, 2, 3)
        with np.errstate(invalid="ignore"):
            M = A[..., :2]
            det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
            ok = np.isfinite(det) & (np.abs(det) > 1e-12)
            local = np.full((len(p), 2), np.nan)
            if ok.any():
                local[ok] = np.einsum("mij,mj->mi", np.linalg.inv(M[ok]), p[ok] - A[ok, :, 2])
        inside = ok.copy()
        if self.part_sizes is not None:
            wh = self.part_sizes[k]
            with np.errstate(invalid="ignore"):
                inside &= (local >= 0).all(-1) & (local <= wh).all(-1)
        return local, inside

    def from_part(self, n, local, parts):
        q = np.asarray(local, float).reshape(-1, 2)
        k = np.broadcast_to(np.asarray(parts, np.int64), (len(q),))
        A = self.affines[int(n), k]
        return np.einsum("mij,mj->mi", A[..., :2], q) + A[..., 2]

    def present(self, n):
        return np.isfinite(self.affines[int(n)]).all((-1, -2))


def _parse_mesh_rig(doc: dict, path: Path) -> MeshRig:
    parts = sorted(doc["parts"], key=lambda p: int(p["label"]))
    names = tuple(str(p["name"]) for p in parts)
    tris = tuple(np.asarray(p["triangles"], np.int64).reshape(-1, 3) for p in parts)
    frames = doc["frames"]
    verts = []
    for f in frames:
        row = []
        for k, name in enumerate(names):
            v = f["vertices"].get(name)
            if v is None:
                row.append(None)
                continue
            v = np.asarray(v, np.float64).reshape(-1, 2)
            if len(v) <= tris[k].max(initial=-1):
                raise InputError(f"{path}: frame {f['file']}: part {name} has {len(v)} vertices, its "
                                 f"triangles index {tris[k].max() + 1}")
            row.append(v)
        verts.append(row)
    files = tuple(Path(f["file"]).name for f in frames)
    return MeshRig("mesh rig", path.parent, names, files, _size(doc, path), _masks(files, frames),
                   _rest_frame(doc, files, path), triangles=tris, vertices=tuple(verts))


def _parse_affine_rig(doc: dict, path: Path) -> AffineRig:
    parts = sorted(doc["parts"], key=lambda p: int(p["label"]))
    names = tuple(str(p["name"]) for p in parts)
    frames = doc["frames"]
    N, K = len(frames), len(names)
    A = np.full((N, K, 2, 3), np.nan)
    for i, f in enumerate(frames):
        for k, name in enumerate(names):
            if name in f["affine"]:
                A[i, k] = np.asarray(f["affine"][name], np.float64).reshape(2, 3)
    files = tuple(Path(f["file"]).name for f in frames)
    ref = _rest_frame(doc, files, path)
    sizes = None
    try:
        sizes = np.asarray([np.asarray(p["uv"], float).reshape(-1, 2).max(0) for p in parts])
    except (KeyError, ValueError):
        sizes = None
    return AffineRig("cut-out rig", path.parent, names, files, _size(doc, path), _masks(files, frames), ref,
                     affines=A, part_sizes=sizes)


def _synth_rig(path: Path) -> tuple[AffineRig, PointTracks]:
    from neuralpuppet.data.synth import load_ground_truth

    gt = load_ground_truth(path.parent)
    files = tuple(Path(f).name for f in gt.frame_files)
    # the template image is reference.png; its visible label map from the amodal part masks
    W, H = gt.image_size
    lab = np.zeros((H, W), np.int64)
    parts_dir = gt.folder / "parts"
    for k, name in enumerate(gt.part_names):
        f = parts_dir / f"{k:02d}_{name}.png"
        if f.is_file():
            lab[read_image(f, "L") >= 128] = k + 1
    rig = AffineRig("synth", gt.folder, tuple(gt.part_names), files, tuple(gt.image_size), tuple(gt.mask_files),
                    None, affines=gt.affines, template_label_map=lab)
    kp = PointTracks(tuple(gt.keypoint_names), files, gt.keypoints.copy(), gt.keypoint_visible.copy(),
                     tuple(gt.part_names[k] for k in gt.keypoint_parts), "synth keypoints", str(path),
                     template=gt.keypoints_rest.copy())
    return rig, kp


def _size(doc: dict, path: Path) -> tuple[int, int]:
    s = doc.get("size") or doc.get("image_size")
    if not (isinstance(s, list) and len(s) == 2):
        raise InputError(f"{path}: missing 'size' [W, H]")
    return int(s[0]), int(s[1])


def _masks(files, frames) -> tuple[str, ...]:
    return tuple(str(f.get("mask") or f"masks/{name}") for name, f in zip(files, frames))


def _rest_frame(doc: dict, files: tuple[str, ...], path: Path) -> str:
    for f in files:
        if f.startswith("rest_"):
            return f
    rest = doc.get("rest_animation")
    for f in files:
        if rest and f.startswith(f"{rest}_"):
            return f
    return files[0]


# ---------------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Truth:
    """What a ground-truth file gave: a rig (dense, any template point) and/or point tracks."""

    path: Path
    rig: Rig | None = None
    tracks: PointTracks | None = None

    @property
    def kind(self) -> str:
        return self.rig.kind if self.rig is not None else self.tracks.kind


def truth_file(path: str | Path) -> Path:
    """The ground-truth file: ``path`` itself, or ``path/ground_truth.json`` for a folder."""
    p = Path(path)
    if p.is_dir():
        p = p / GROUND_TRUTH_NAME
    if not p.is_file():
        raise InputError(f"{p}: ground truth not found")
    return p


def load_truth(path: str | Path) -> Truth:
    """Read ground truth in any of the formats of this module.

    Raises:
        UnknownTruthFormat: valid JSON, but none of the formats.
        InputError: missing, not JSON, or a known format with missing or bad fields.
    """
    from neuralpuppet.data.synth import GT_FORMAT

    p = truth_file(path)
    doc = read_json(p)
    if not isinstance(doc, dict):
        raise UnknownTruthFormat(f"{p}: not a ground-truth file this neuralpuppet reads "
                                 "(point tracks, COCO keypoints, a mesh or cut-out rig, or a synth character)")
    try:
        if doc.get("format") == GT_FORMAT:
            rig, kp = _synth_rig(p)
            return Truth(p, rig, kp)
        if doc.get("format") == TRACKS_FORMAT:
            return Truth(p, tracks=_parse_tracks(doc, p))
        if "annotations" in doc and "categories" in doc:
            return Truth(p, tracks=_parse_coco(doc, p))
        frames, parts = doc.get("frames"), doc.get("parts")
        if isinstance(frames, list) and frames and isinstance(parts, list) and parts and isinstance(frames[0], dict):
            if "affine" in frames[0]:
                return Truth(p, rig=_parse_affine_rig(doc, p))
            if "vertices" in frames[0] and "triangles" in parts[0]:
                return Truth(p, rig=_parse_mesh_rig(doc, p))
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{p}: incomplete or malformed ground truth ({exc.__class__.__name__}: {exc})") from None
    raise UnknownTruthFormat(f"{p}: not a ground-truth file this neuralpuppet reads "
                             "(point tracks, COCO keypoints, a mesh or cut-out rig, or a synth character)")


# ---------------------------------------------------------------------------------------------
# rig -> point tracks
# ---------------------------------------------------------------------------------------------
def label_at(labels: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Label under continuous pixel positions (pixel centre at +0.5); 0 outside the image or at NaN."""
    H, W = labels.shape
    p = np.nan_to_num(np.asarray(pts, float).reshape(-1, 2), nan=-1.0)
    c = np.floor(p[:, 0]).astype(np.int64)
    r = np.floor(p[:, 1]).astype(np.int64)
    ok = (c >= 0) & (c < W) & (r >= 0) & (r < H)
    out = np.zeros(len(p), np.int64)
    out[ok] = labels[r[ok], c[ok]]
    return out


def template_points(rig: Rig, count: int = 300) -> tuple[np.ndarray, np.ndarray]:
    """Template points: pixel centres on a regular grid over the parts of the reference image,
    spaced so that about ``count`` fall on the character; each takes the part visible there,
    and is kept where it lies on that part's rig geometry.

    Returns:
        points (M, 2) template-image pixels, parts (M,) int64.
    """
    if count < 1:
        raise InputError(f"template point count must be at least 1, got {count}")
    lab = rig.reference_labels()
    area = int((lab > 0).sum())
    if area == 0:
        raise InputError(f"{rig.folder}: the reference label map is empty")
    step = max(1, int(round(np.sqrt(area / count))))
    H, W = lab.shape
    ys, xs = np.mgrid[step // 2:H:step, step // 2:W:step]
    pts = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], -1)
    part = label_at(lab, pts) - 1
    keep = (part >= 0) & (part < len(rig.part_names))
    pts, part = pts[keep], part[keep]
    _, inside = rig.to_part(None, pts, part)
    return pts[inside], part[inside]


def rig_tracks(rig: Rig, points: np.ndarray | None = None, parts: np.ndarray | None = None,
               count: int = 300) -> PointTracks:
    """Point tracks of template points carried by the rig into every frame.

    A point is visible in a frame where its part is drawn and is the top-most part at the
    point's position there (the frame's label map); elsewhere its position is kept but hidden.

    Args:
        points, parts: template points (M, 2) in template-image pixels and their parts (M,);
            default :func:`template_points` with ``count``.
    """
    if points is None:
        points, parts = template_points(rig, count)
    points = np.asarray(points, float).reshape(-1, 2)
    parts = np.broadcast_to(np.asarray(parts, np.int64), (len(points),)).copy()
    local, _ = rig.to_part(None, points, parts)
    N, M = len(rig), len(points)
    xy = np.full((N, M, 2), np.nan)
    vis = np.zeros((N, M), bool)
    for n in range(N):
        q = rig.from_part(n, local, parts)
        present = rig.present(n)[parts]
        q[~present] = np.nan
        xy[n] = q
        vis[n] = present & (label_at(rig.labels(n), q) == parts + 1)
    counters: dict[int, int] = {}
    names = []
    for k in parts:
        counters[k] = counters.get(k, 0) + 1
        names.append(f"{rig.part_names[k]}#{counters[k]}")
    return PointTracks(tuple(names), rig.frame_names, xy, vis, tuple(rig.part_names[k] for k in parts),
                       rig.kind, str(rig.folder / GROUND_TRUTH_NAME), template=points.copy())


def check_tracks(tracks: PointTracks, part_names=None, frame_sizes=None) -> None:
    """Check point tracks against the puppet and the frames they are used with.

    Args:
        tracks: the point tracks.
        part_names: the puppet's part names; every part a point names must be one of them.
        frame_sizes: frame file name -> ``(W, H)`` of that frame; an annotated point more than
            one frame size outside its frame is refused (frames not listed are not checked).

    Raises:
        InputError: a point of a part the puppet lacks, or far outside its frame (one line:
            the file, the point, the frame).
    """
    where = tracks.source or "point tracks"
    if part_names is not None:
        have = list(part_names)
        for n, part in zip(tracks.names, tracks.parts):
            if part is not None and part not in have:
                raise InputError(f"{where}: point {n!r} belongs to part {part!r}, which the puppet does not have "
                                 f"(its parts: {', '.join(have)})")
    if frame_sizes:
        sizes = {Path(str(k)).name: v for k, v in dict(frame_sizes).items()}
        for i, f in enumerate(tracks.frames):
            if Path(f).name not in sizes:
                continue
            W, H = (float(v) for v in sizes[Path(f).name])
            xy = tracks.xy[i]
            known = np.isfinite(xy).all(1)
            far = known & ((xy[:, 0] < -W) | (xy[:, 0] > 2 * W) | (xy[:, 1] < -H) | (xy[:, 1] > 2 * H))
            if far.any():
                j = int(np.nonzero(far)[0][0])
                more = f" (and {int(far.sum()) - 1} more)" if far.sum() > 1 else ""
                raise InputError(f"{where}: frame {Path(f).name}: point {tracks.names[j]!r} at ({xy[j, 0]:g}, "
                                 f"{xy[j, 1]:g}) lies far outside the {W:g} x {H:g} frame{more}")


def match_parts(truth_parts, puppet_parts, source: str = "ground truth") -> dict[str, int]:
    """Ground-truth part name -> puppet part index, matched by name.

    Raises:
        InputError: the two sets of names differ (the message lists both).
    """
    t, p = list(truth_parts), list(puppet_parts)
    if set(t) != set(p):
        raise InputError(f"{source}: its parts ({', '.join(t)}) are not the puppet's parts ({', '.join(p)}); "
                         "name the puppet's parts as the ground truth does")
    return {n: p.index(n) for n in t}
