"""The puppet data structure and its folder format.

A puppet (paper section 3.1, Figure 1) is one packed triangle mesh whose connected
components are the body parts (layers), a texture atlas I_uv holding translated copies of
the part textures, and hinge joints {(p_i, q_i)}: pairs of vertices of different parts.

Conventions used everywhere in the project:

- Positions are ``(x, y)`` in pixels of the reference frame, x to the right, y down, the
  centre of pixel (row r, column c) at ``(c + 0.5, r + 0.5)``. ``image_size`` is ``(W, H)``.
- Parts are listed back to front: ``part_names[0]`` is drawn first (furthest back). The draw
  order of part k is simply k.
- UVs are ``(u, v)`` in [0, 1] over the atlas, u to the right, v down, with the same
  pixel-centre convention: atlas texel (r, c) has its centre at ``((c + .5) / Wa, (r + .5) / Ha)``.

The folder format (versioned, JSON plus PNG, no pickle)::

    puppet.json    metadata, parts, joints, mesh arrays as lists
    atlas.png      RGBA texture atlas
    reference.png  RGBA reference frame the puppet was built from
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, FiniteFloat, NonNegativeInt, PositiveInt, ValidationError

from neuralpuppet.errors import PuppetError
from neuralpuppet.utils.io import MAX_IMAGE_PIXELS, read_image, write_image, write_json

PUPPET_FORMAT_VERSION = 1


@dataclass(frozen=True, eq=False)
class Puppet:
    """A layered deformable puppet.

    Attributes:
        part_names: names of the parts, back to front (draw order).
        vertices: (V, 2) float64 rest positions \\hat V in reference pixels.
        faces: (F, 3) int64 vertex indices, counter-clockwise in image coordinates
            (y down), i.e. positive signed area with the formula used in ``geometry``.
        uvs: (V, 2) float64 atlas coordinates in [0, 1].
        vertex_part: (V,) int64 part index of each vertex.
        joints: (J, 2) int64 vertex pairs (p, q), p and q in different parts.
        atlas: (Ha, Wa, 4) uint8 RGBA texture atlas I_uv.
        reference: (H, W, 4) uint8 RGBA reference frame.
        image_size: (W, H) of the reference frame in pixels.
        meta: free-form JSON-serialisable build settings (triangulator, edge length...).
    """

    part_names: tuple[str, ...]
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    vertex_part: np.ndarray
    joints: np.ndarray
    atlas: np.ndarray
    reference: np.ndarray
    image_size: tuple[int, int]
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        V = len(self.vertices)
        checks = [
            (self.vertices.shape == (V, 2), f"vertices must be (V, 2), got {self.vertices.shape}"),
            (self.faces.ndim == 2 and self.faces.shape[1] == 3, f"faces must be (F, 3), got {self.faces.shape}"),
            (self.uvs.shape == (V, 2), f"uvs must be ({V}, 2), got {self.uvs.shape}"),
            (self.vertex_part.shape == (V,), f"vertex_part must be ({V},), got {self.vertex_part.shape}"),
            (self.joints.ndim == 2 and self.joints.shape[1] == 2, f"joints must be (J, 2), got {self.joints.shape}"),
            (self.atlas.ndim == 3 and self.atlas.shape[2] == 4, f"atlas must be (Ha, Wa, 4), got {self.atlas.shape}"),
        ]
        W, H = self.image_size
        checks += [
            (W > 0 and H > 0, f"image_size must be positive, got {W} x {H}"),
            (W * H <= MAX_IMAGE_PIXELS, f"image_size {W} x {H} is larger than the {MAX_IMAGE_PIXELS / 1e6:.0f} "
                                        "megapixels this tool reads"),
            (len(self.part_names) > 0, "a puppet needs at least one part"),
            (len(set(self.part_names)) == len(self.part_names), f"part names must be unique, got {list(self.part_names)}"),
            (bool(np.isfinite(self.vertices).all()), "vertices must be finite numbers (found NaN or infinity)"),
            (bool(np.isfinite(self.uvs).all()), "uvs must be finite numbers (found NaN or infinity)"),
        ]
        for ok, msg in checks:
            if not ok:
                raise PuppetError(msg)
        if V and ((self.uvs < 0).any() or (self.uvs > 1).any()):  # outside the atlas: nothing to sample
            lo, hi = self.uvs.min(0), self.uvs.max(0)
            raise PuppetError(f"uvs must lie in [0, 1] over the atlas: u in [{lo[0]:.4g}, {hi[0]:.4g}], "
                              f"v in [{lo[1]:.4g}, {hi[1]:.4g}]")
        if V:  # a vertex far outside the frame is a corrupt file, not a drawing
            lo, hi = self.vertices.min(0), self.vertices.max(0)
            size = np.array([W, H], np.float64)
            if (lo < -size).any() or (hi > 2 * size).any():
                raise PuppetError(f"vertices lie outside the reference frame ({W} x {H}): x in [{lo[0]:.4g}, "
                                  f"{hi[0]:.4g}], y in [{lo[1]:.4g}, {hi[1]:.4g}]")
        if not len(self.faces):
            raise PuppetError("the puppet has no triangles (faces is empty)")
        if self.faces.min() < 0 or self.faces.max() >= V:
            raise PuppetError(f"face indices must lie in [0, {V}), got [{self.faces.min()}, {self.faces.max()}]")
        if V and (self.vertex_part.min() < 0 or self.vertex_part.max() >= len(self.part_names)):
            raise PuppetError("vertex_part holds an index outside part_names")
        empty = sorted(set(range(len(self.part_names))) - set(self.vertex_part[self.faces[:, 0]].tolist()))
        if empty:
            raise PuppetError(f"part(s) without triangles: {', '.join(self.part_names[k] for k in empty)}")
        if len(self.joints):
            if self.joints.min() < 0 or self.joints.max() >= V:
                raise PuppetError(f"joint vertex indices must lie in [0, {V}), got "
                                  f"[{self.joints.min()}, {self.joints.max()}]")
            same = np.nonzero(self.vertex_part[self.joints[:, 0]] == self.vertex_part[self.joints[:, 1]])[0]
            if len(same):
                raise PuppetError(f"joint {int(same[0])} joins two vertices of the same part "
                                  f"({self.part_names[self.vertex_part[self.joints[same[0], 0]]]})")

    # ---- derived quantities -------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        return len(self.vertices)

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    @property
    def face_part(self) -> np.ndarray:
        """(F,) int64 part index of each face (= its draw order, 0 at the back)."""
        return self.vertex_part[self.faces[:, 0]]

    def normalized_vertices(self) -> np.ndarray:
        """(V, 2) rest vertices divided by ``image_size``: (0, 0) top-left, (1, 1) bottom-right."""
        return self.vertices / np.asarray(self.image_size, dtype=np.float64)

    def content_hash(self) -> str:
        """SHA-256 of everything that defines the puppet (mesh, parts, joints, atlas).

        Checkpoints store it so a run cannot be loaded with another puppet. Computed once per
        puppet (a puppet is immutable: frozen, its arrays never written after building).
        """
        cached = self.__dict__.get("_content_hash")
        if cached is not None:
            return cached
        h = hashlib.sha256()
        h.update(json.dumps(list(self.part_names)).encode())
        h.update(json.dumps(list(self.image_size)).encode())
        for a in (self.vertices, self.faces, self.uvs, self.vertex_part, self.joints, self.atlas):
            arr = np.ascontiguousarray(a)
            h.update(str(arr.shape).encode())
            h.update(arr.astype(arr.dtype.newbyteorder("<")).tobytes())
        object.__setattr__(self, "_content_hash", h.hexdigest())  # frozen dataclass: set once, here
        return self.__dict__["_content_hash"]


def save_puppet(puppet: Puppet, folder: str | Path) -> Path:
    """Write ``puppet`` to ``folder`` (created if needed). Files are written atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_image(folder / "atlas.png", puppet.atlas)
    write_image(folder / "reference.png", puppet.reference)
    doc = {
        "format": "neuralpuppet.puppet",
        "version": PUPPET_FORMAT_VERSION,
        "image_size": list(puppet.image_size),
        "parts": list(puppet.part_names),
        # float64 -> JSON via repr keeps the values bit-exact on load
        "vertices": puppet.vertices.tolist(),
        "faces": puppet.faces.tolist(),
        "uvs": puppet.uvs.tolist(),
        "vertex_part": puppet.vertex_part.tolist(),
        "joints": puppet.joints.tolist(),
        "meta": puppet.meta,
    }
    write_json(folder / "puppet.json", doc)
    return folder


class PuppetFile(BaseModel):
    """The schema of ``puppet.json`` (checked before any array is built).

    Strict JSON types: a vertex is two finite numbers, a face three vertex indices, sizes
    are positive; ranges (indices < V, a face per part, UVs in [0, 1]) are checked by
    :class:`Puppet` itself.
    """

    model_config = ConfigDict(strict=True, extra="ignore")

    format: str
    version: int
    image_size: tuple[PositiveInt, PositiveInt]
    parts: list[str]
    vertices: list[tuple[FiniteFloat, FiniteFloat]]
    faces: list[tuple[NonNegativeInt, NonNegativeInt, NonNegativeInt]]
    uvs: list[tuple[FiniteFloat, FiniteFloat]]
    vertex_part: list[NonNegativeInt]
    joints: list[tuple[NonNegativeInt, NonNegativeInt]]
    meta: dict = {}


def _schema_error(path: Path, exc: ValidationError) -> PuppetError:
    """One line: the first problem of the file (where and what), and how many there were."""
    first = exc.errors()[0]
    where = ".".join(str(k) for k in first["loc"]) or "the top level"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return PuppetError(f"{path}: invalid puppet file: {where}: {first['msg']}{more}")


def load_puppet(folder: str | Path) -> Puppet:
    """Load a puppet folder written by :func:`save_puppet`.

    Raises:
        PuppetError: the folder is missing, incomplete, or of an unknown format version.
    """
    folder = Path(folder)
    meta_path = folder / "puppet.json"
    if not folder.is_dir():
        raise PuppetError(f"{folder}: puppet folder not found")
    if not meta_path.exists():
        raise PuppetError(f"{folder}: not a puppet folder (no puppet.json)")
    try:
        text = meta_path.read_text()
        doc = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PuppetError(f"{meta_path}: corrupt puppet file ({exc})") from None
    if not isinstance(doc, dict):
        raise PuppetError(f"{meta_path}: invalid puppet file: the top level is a {type(doc).__name__}, not an object")
    if doc.get("format") != "neuralpuppet.puppet":
        raise PuppetError(f"{meta_path}: not a neuralpuppet puppet file")
    if doc.get("version") != PUPPET_FORMAT_VERSION:
        raise PuppetError(
            f"{meta_path}: puppet format version {doc.get('version')} is not supported "
            f"(this neuralpuppet reads version {PUPPET_FORMAT_VERSION}); rebuild it with `neuralpuppet puppet build`"
        )
    try:
        f = PuppetFile.model_validate_json(text)
    except ValidationError as exc:
        raise _schema_error(meta_path, exc) from None
    try:
        arrays = {"vertices": np.asarray(f.vertices, dtype=np.float64).reshape(-1, 2),
                  "faces": np.asarray(f.faces, dtype=np.int64).reshape(-1, 3),
                  "uvs": np.asarray(f.uvs, dtype=np.float64).reshape(-1, 2),
                  "vertex_part": np.asarray(f.vertex_part, dtype=np.int64).reshape(-1),
                  "joints": np.asarray(f.joints, dtype=np.int64).reshape(-1, 2)}
    except OverflowError as exc:  # an index past int64 (the schema bounds no integer)
        raise PuppetError(f"{meta_path}: invalid puppet file: a number is out of range ({exc})") from None
    try:
        return Puppet(
            part_names=tuple(f.parts),
            **arrays,
            atlas=read_image(folder / "atlas.png", "RGBA"),
            reference=read_image(folder / "reference.png", "RGBA"),
            image_size=(int(f.image_size[0]), int(f.image_size[1])),
            meta=f.meta,
        )
    except PuppetError as exc:
        raise PuppetError(f"{meta_path}: invalid puppet file: {exc}") from None
