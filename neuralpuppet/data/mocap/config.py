"""AnimatedDrawings' configuration files, read and checked once into typed dataclasses.

Three of its four formats (the AnimatedDrawings ``examples/config/README.md`` documents them):

* a **character** folder: ``char_cfg.yaml`` (``width``, ``height``, ``skeleton``: joints with
  ``name``, ``loc`` [x, y] in texture pixels, top-left origin, and ``parent``), beside
  ``texture.png`` and ``mask.png``;
* a **motion** config: the BVH's frame range, the joint pairs its forward direction is
  perpendicular to, its scale and up axis;
* a **retarget** config: the groups of BVH joints projected onto one plane each, the
  character's body-part groups and their depth drivers, the root-offset chains, the
  character joint -> BVH joint pair mapping, and runtime checks.

The YAML files carry ``!!python/tuple`` tags (PyYAML's dump of a tuple); they are read as
lists by a safe loader, nothing else is constructed. Every problem raises
:class:`~neuralpuppet.errors.InputError` in one line naming the file and the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuralpuppet.errors import InputError

#: projection methods of ``bvh_projection_bodypart_groups`` (AnimatedDrawings' code spells the
#: sagittal one ``saggital``; both spellings are read)
METHODS = ("frontal", "sagittal", "pca")


def _loader():
    import yaml

    class Loader(yaml.SafeLoader):
        """SafeLoader that reads ``!!python/tuple`` as a list (AnimatedDrawings' configs use it)."""

    Loader.add_constructor("tag:yaml.org,2002:python/tuple", lambda ld, node: ld.construct_sequence(node))
    return Loader


def read_yaml(path: str | Path, what: str) -> dict:
    """A YAML mapping from ``path``.

    Raises:
        InputError: missing, unreadable, not YAML, or not a mapping (one line).
    """
    import yaml

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: {what} not found")
    try:
        doc = yaml.load(p.read_text(), Loader=_loader())  # noqa: S506 (a SafeLoader subclass)
    except UnicodeDecodeError:
        raise InputError(f"{p}: {what} is not a text file") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(f"{p}: malformed YAML{where} ({problem})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{p}: {what} must be a YAML mapping, got {type(doc).__name__}")
    return doc


def _get(doc: dict, key: str, path: Path, kind, what: str | None = None):
    if key not in doc:
        raise InputError(f"{path}: missing '{key}'")
    v = doc[key]
    if not isinstance(v, kind):
        raise InputError(f"{path}: '{key}' must be {what or getattr(kind, '__name__', kind)}, got {_short(v)}")
    return v


def _short(v, n: int = 60) -> str:
    r = " ".join(repr(v).split())
    return r if len(r) <= n else r[: n - 3] + "..."


def _names(v, path: Path, key: str) -> list[str]:
    if not isinstance(v, list) or not v or not all(isinstance(s, str) and s for s in v):
        raise InputError(f"{path}: '{key}' must be a non-empty list of joint names, got {_short(v)}")
    return list(v)


# ---------------------------------------------------------------------------------------------
# character
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Character:
    """A drawn character: texture, mask and 2D skeleton. J joints.

    Attributes:
        folder: the character folder.
        texture: (H, W, 4) uint8 RGBA, its alpha replaced by the mask (the photo around the
            figure is not part of it).
        mask: (H, W) bool foreground.
        joint_names: (J,) in the file's order.
        parents: (J,) int64 index of each joint's parent, -1 for the root.
        rest: (J, 2) float64 joint positions in texture pixels (x right, y down).
    """

    folder: Path
    texture: np.ndarray
    mask: np.ndarray
    joint_names: tuple[str, ...]
    parents: np.ndarray
    rest: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of the texture."""
        return self.mask.shape[1], self.mask.shape[0]

    def index(self, name: str) -> int:
        return self.joint_names.index(name)


def load_character(folder: str | Path) -> Character:
    """Read an AnimatedDrawings character folder (``char_cfg.yaml``, ``texture.png``, ``mask.png``).

    Raises:
        InputError: a missing file, a malformed config, a skeleton that is not a tree with one
            root, sizes that disagree, or a joint outside the mask.
    """
    from neuralpuppet.utils.io import read_image

    d = Path(folder)
    if not d.is_dir():
        raise InputError(f"{d}: character folder not found")
    cfg_path = d / "char_cfg.yaml"
    doc = read_yaml(cfg_path, "character config (char_cfg.yaml)")
    skel = _get(doc, "skeleton", cfg_path, list, "a list of joints")
    names, locs, parent_names = [], [], []
    for j in skel:
        if not isinstance(j, dict) or not isinstance(j.get("name"), str) or not j.get("name"):
            raise InputError(f"{cfg_path}: each skeleton entry needs a 'name', got {_short(j)}")
        loc = j.get("loc")
        if not (isinstance(loc, list) and len(loc) == 2 and all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                                              and np.isfinite(c) for c in loc)):
            raise InputError(f"{cfg_path}: joint {j['name']!r}: 'loc' must be [x, y] (pixels), got {_short(loc)}")
        if j.get("parent") is not None and not isinstance(j.get("parent"), str):
            raise InputError(f"{cfg_path}: joint {j['name']!r}: 'parent' must be a joint name or null")
        names.append(j["name"])
        locs.append([float(loc[0]), float(loc[1])])
        parent_names.append(j.get("parent"))
    if not names:
        raise InputError(f"{cfg_path}: the skeleton has no joints")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"{cfg_path}: joint {dup!r} is listed twice")
    roots = [n for n, p in zip(names, parent_names) if p is None]
    if len(roots) != 1:
        raise InputError(f"{cfg_path}: the skeleton must have exactly one joint with parent null, has {len(roots)}")
    parents = []
    for n, p in zip(names, parent_names):
        if p is not None and p not in names:
            raise InputError(f"{cfg_path}: joint {n!r} names parent {p!r}, which is not a joint of the skeleton")
        parents.append(-1 if p is None else names.index(p))
    for i in range(len(names)):  # every chain reaches the root
        seen, k = set(), i
        while k >= 0:
            if k in seen:
                raise InputError(f"{cfg_path}: joint {names[i]!r} is in a parent cycle")
            seen.add(k)
            k = parents[k]
    for f in ("texture.png", "mask.png"):
        if not (d / f).is_file():
            raise InputError(f"{d / f}: not found (a character folder holds char_cfg.yaml, texture.png and mask.png)")
    tex = read_image(d / "texture.png", "RGBA")
    mask = read_image(d / "mask.png", "L") >= 128
    if tex.shape[:2] != mask.shape:
        raise InputError(f"{d}: texture.png is {tex.shape[1]} x {tex.shape[0]}, mask.png {mask.shape[1]} x {mask.shape[0]}")
    for key, val in (("width", mask.shape[1]), ("height", mask.shape[0])):
        if key in doc and doc[key] != val:
            raise InputError(f"{cfg_path}: '{key}' is {_short(doc[key])} but the images' {key} is {val} pixels")
    if not mask.any():
        raise InputError(f"{d / 'mask.png'}: the mask is empty")
    rest = np.asarray(locs, np.float64)
    H, W = mask.shape
    for n, (x, y) in zip(names, rest):
        c, r = int(np.floor(x)), int(np.floor(y))
        if not (0 <= c < W and 0 <= r < H) or not mask[r, c]:
            raise InputError(f"{cfg_path}: joint {n!r} at ({x:g}, {y:g}) lies outside the mask")
    tex = tex.copy()
    tex[..., 3] = np.where(mask, tex[..., 3], 0)
    return Character(d, tex, mask, tuple(names), np.asarray(parents, np.int64), rest)


# ---------------------------------------------------------------------------------------------
# motion
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MotionConfig:
    """How to read a BVH clip (AnimatedDrawings' motion config).

    Attributes:
        path: the config file ("" when made in code).
        start: first BVH frame used; end: one past the last (None: to the end of the file).
        forward_pairs: BVH joint pairs (left, right): the skeleton's forward direction is
            perpendicular to their mean direction (``up x mean``).
        up: "+y" or "+z", the BVH's up axis.
        scale: the BVH's scale (recorded; retargeting keeps the character's own size, so
            it does not change the frames).
        frame_time: seconds per BVH frame overriding the file's, or None.
        groundplane_joint: recorded (it only places AnimatedDrawings' 3D view of the BVH).
    """

    path: str
    start: int
    end: int | None
    forward_pairs: tuple[tuple[str, str], ...]
    up: str
    scale: float = 1.0
    frame_time: float | None = None
    groundplane_joint: str | None = None

    def to_dict(self) -> dict:
        return {"path": self.path, "start_frame_idx": self.start, "end_frame_idx": self.end,
                "forward_perp_joint_vectors": [list(p) for p in self.forward_pairs], "up": self.up,
                "scale": self.scale, "frame_time": self.frame_time, "groundplane_joint": self.groundplane_joint}


def load_motion_config(path: str | Path) -> MotionConfig:
    """Read a motion config.

    Raises:
        InputError: malformed YAML, missing or bad fields (one line).
    """
    p = Path(path)
    doc = read_yaml(p, "motion config")
    start = doc.get("start_frame_idx", 0)
    end = doc.get("end_frame_idx")
    for key, v in (("start_frame_idx", start), ("end_frame_idx", end)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
            raise InputError(f"{p}: '{key}' must be a whole number of frames, got {_short(v)}")
    pairs = _get(doc, "forward_perp_joint_vectors", p, list, "a list of [left, right] BVH joint pairs")
    fwd = []
    for pair in pairs:
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(s, str) for s in pair)):
            raise InputError(f"{p}: 'forward_perp_joint_vectors' entries must be [joint, joint], got {_short(pair)}")
        fwd.append((pair[0], pair[1]))
    if not fwd:
        raise InputError(f"{p}: 'forward_perp_joint_vectors' is empty")
    up = str(doc.get("up", "+y")).strip()
    if up not in ("+y", "+z"):
        raise InputError(f"{p}: 'up' must be +y or +z (as in AnimatedDrawings), got {_short(doc.get('up'))}")
    scale = doc.get("scale", 1.0)
    ft = doc.get("frame_time")
    for key, v in (("scale", scale), ("frame_time", ft)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise InputError(f"{p}: '{key}' must be a positive number, got {_short(v)}")
    gp = doc.get("groundplane_joint")
    return MotionConfig(str(p), int(start), None if end is None else int(end), tuple(fwd), up, float(scale),
                        None if ft is None else float(ft), gp if isinstance(gp, str) else None)


def find_motion_config(bvh: str | Path) -> Path | None:
    """The motion config named after a BVH clip: ``config/motion/<stem>.yaml`` in a folder
    above the BVH (the layout of AnimatedDrawings' ``examples/``), or None."""
    b = Path(bvh).resolve()
    for d in b.parents:
        c = d / "config" / "motion" / f"{b.stem}.yaml"
        if c.is_file():
            return c
    return None


# ---------------------------------------------------------------------------------------------
# retarget
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProjectionGroup:
    """BVH joints projected onto one plane: ``method`` frontal, sagittal or pca."""

    name: str
    joints: tuple[str, ...]
    method: str


@dataclass(frozen=True)
class DepthGroup:
    """Character bones (named by their distal joint) drawn in one pass, ordered per frame by
    the mean depth of the BVH joints ``drivers``."""

    char_joints: tuple[str, ...]
    drivers: tuple[str, ...]


@dataclass(frozen=True)
class RetargetConfig:
    """How a BVH skeleton drives a 2D character (AnimatedDrawings' retarget config).

    Attributes:
        projection_groups: the BVH joint groups and their planes.
        depth_groups: the character's body-part groups and their depth drivers.
        mapping: character joint -> (proximal, distal) BVH joints: the bone ending at the
            character joint takes the projected direction of proximal -> distal.
        offset_group: name of the projection group whose plane projects the root's motion.
        offset_bvh_chains, offset_char_chains: joint chains whose summed lengths give the
            BVH-to-character scale of the root's motion.
        runtime_checks: ``("above", target, joint1, joint2)``: the mapping of ``target`` is
            dropped when the drawn ``target`` is not above the line joint1 -> joint2.
        start_location: ``char_starting_location`` (recorded; the frames are framed by the
            motion's bounding box instead).
    """

    path: str
    projection_groups: tuple[ProjectionGroup, ...]
    depth_groups: tuple[DepthGroup, ...]
    mapping: dict
    offset_group: str
    offset_bvh_chains: tuple[tuple[str, ...], ...]
    offset_char_chains: tuple[tuple[str, ...], ...]
    runtime_checks: tuple[tuple[str, str, str, str], ...] = ()
    start_location: tuple[float, ...] = (0.0, 0.0, 0.0)

    def bvh_joints(self) -> list[tuple[str, str]]:
        """Every BVH joint the config names, with where: [(name, field)]."""
        out = [(j, f"bvh_projection_bodypart_groups[{g.name}]") for g in self.projection_groups for j in g.joints]
        out += [(j, "char_bodypart_groups.bvh_depth_drivers") for g in self.depth_groups for j in g.drivers]
        out += [(j, f"char_joint_bvh_joints_mapping[{k}]") for k, v in self.mapping.items() for j in v]
        out += [(j, "char_bvh_root_offset.bvh_joints") for c in self.offset_bvh_chains for j in c]
        return out

    def char_joints(self) -> list[tuple[str, str]]:
        """Every character joint the config names, with where."""
        out = [(j, "char_bodypart_groups.char_joints") for g in self.depth_groups for j in g.char_joints]
        out += [(j, "char_joint_bvh_joints_mapping") for j in self.mapping]
        out += [(j, "char_bvh_root_offset.char_joints") for c in self.offset_char_chains for j in c]
        out += [(j, "char_runtime_checks") for c in self.runtime_checks for j in c[1:]]
        return out


def load_retarget_config(path: str | Path) -> RetargetConfig:
    """Read a retarget config.

    Raises:
        InputError: malformed YAML, missing or bad fields (one line).
    """
    p = Path(path)
    doc = read_yaml(p, "retarget config")
    groups = []
    for g in _get(doc, "bvh_projection_bodypart_groups", p, list, "a list of groups"):
        if not isinstance(g, dict) or not isinstance(g.get("name"), str):
            raise InputError(f"{p}: each of 'bvh_projection_bodypart_groups' needs a 'name', got {_short(g)}")
        method = str(g.get("method", "")).replace("saggital", "sagittal")
        if method not in METHODS:
            raise InputError(f"{p}: projection group {g['name']!r}: 'method' must be one of {', '.join(METHODS)}, "
                             f"got {_short(g.get('method'))}")
        groups.append(ProjectionGroup(g["name"], tuple(_names(g.get("bvh_joint_names"), p,
                                                              f"{g['name']}.bvh_joint_names")), method))
    if not groups:
        raise InputError(f"{p}: 'bvh_projection_bodypart_groups' is empty")
    depth = []
    for i, g in enumerate(_get(doc, "char_bodypart_groups", p, list, "a list of groups")):
        if not isinstance(g, dict):
            raise InputError(f"{p}: char_bodypart_groups[{i}] must be a mapping, got {_short(g)}")
        depth.append(DepthGroup(tuple(_names(g.get("char_joints"), p, f"char_bodypart_groups[{i}].char_joints")),
                                tuple(_names(g.get("bvh_depth_drivers"), p,
                                             f"char_bodypart_groups[{i}].bvh_depth_drivers"))))
    if not depth:
        raise InputError(f"{p}: 'char_bodypart_groups' is empty")
    mapping = {}
    for k, v in _get(doc, "char_joint_bvh_joints_mapping", p, dict, "a mapping").items():
        if not (isinstance(k, str) and isinstance(v, list) and len(v) == 2 and all(isinstance(s, str) for s in v)):
            raise InputError(f"{p}: char_joint_bvh_joints_mapping: {_short(k)} must map to two BVH joint names, "
                             f"got {_short(v)}")
        mapping[k] = (v[0], v[1])
    off = _get(doc, "char_bvh_root_offset", p, dict, "a mapping")
    og = off.get("bvh_projection_bodypart_group_for_offset")
    if og not in [g.name for g in groups]:
        raise InputError(f"{p}: char_bvh_root_offset.bvh_projection_bodypart_group_for_offset {_short(og)} is not the "
                         f"name of a projection group ({', '.join(g.name for g in groups)})")
    chains = {}
    for key in ("bvh_joints", "char_joints"):
        v = off.get(key)
        if not isinstance(v, list) or not v:
            raise InputError(f"{p}: char_bvh_root_offset.{key} must be a list of joint chains, got {_short(v)}")
        chains[key] = tuple(tuple(_names(c, p, f"char_bvh_root_offset.{key}")) for c in v)
    checks = []
    for c in doc.get("char_runtime_checks") or []:
        if not (isinstance(c, list) and len(c) == 4 and all(isinstance(s, str) for s in c)):
            raise InputError(f"{p}: char_runtime_checks entries are [test, target, joint1, joint2], got {_short(c)}")
        if c[0] != "above":
            raise InputError(f"{p}: char_runtime_checks: unknown test {c[0]!r} (only 'above' exists)")
        checks.append(tuple(c))
    loc = doc.get("char_starting_location", [0.0, 0.0, 0.0])
    try:
        loc = tuple(float(c) for c in loc)
    except (TypeError, ValueError):
        raise InputError(f"{p}: 'char_starting_location' must be three numbers, got {_short(loc)}") from None
    return RetargetConfig(str(p), tuple(groups), tuple(depth), mapping, og, chains["bvh_joints"],
                          chains["char_joints"], tuple(checks), loc)
