"""The puppet as a Spine 4.2 skeleton: JSON data, a libGDX atlas and its page.

:func:`write_spine` turns an :class:`~.scene.EngineScene` into the three files a Spine runtime
loads (``<name>.json``, ``<name>.atlas``, ``<name>.png``), which the Spine editor also imports
(Import Data: the images path ``./`` finds ``<name>.png`` for every mesh). :func:`read_spine`
reads them back the way a runtime would, for the checks.

Axes. Spine is y-up; the scene is in export pixels, y down. The skeleton's origin (the root
bone, at Spine (0, 0)) is the scene's origin, pixel (0, 0) of the user's frames (their
top-left corner), and ``(x, y)`` pixels are ``(x, -y)`` in Spine, so the character stands below
and right of the root exactly as it stands in the footage, at the same scale. Nothing is
rotated or scaled: bones carry translations only.

What is written:

- ``bones``: the scene's bones, root first, each at its rest position relative to its parent.
- ``slots``: one per part, in the rest draw order (Spine's slot list is its setup draw order),
  each on its part's bone, showing its part's mesh.
- ``skins[0]`` ("default"): each part's mesh, unweighted: ``vertices`` its rest vertices in its
  bone's space, ``hull`` (Spine's JSON key: hull *vertices*; runtimes hold ``hullLength`` =
  2 x hull) the length of the boundary loop listed first, ``uvs`` in the atlas region (one
  region covering the whole page, so they are the scene's atlas uvs), ``triangles`` as the
  scene's (the same on-screen winding: flipping the y of the numbers and the screen together
  changes neither). The deformation is per vertex, so bones stay in their setup pose and the
  animation deforms the meshes.
- ``animations["animation"]``: a ``deform`` timeline per slot, one key per scene key at its
  time (``"time"`` left out at 0, as Spine writes it), ``"curve": "stepped"`` for step
  interpolation (linear, Spine's default, otherwise), plus a **closing key** at K / fps that
  repeats the last one: a Spine animation lasts until its last key, so without it a looping
  player would show the last frame for no time at all; with it every key lasts 1 / fps, as in
  the footage (and as the Godot writer's animation length). A ``drawOrder`` timeline holds a
  key at 0 and at every key whose order differs from the previous one, only when the order
  ever leaves the rest order.

Deform keys hold offsets from the setup vertices in bone space, trimmed of leading and
trailing zeros with ``"offset"`` (Spine's own exports do the same). Numbers are rounded to 1e-4
px (Spine runtimes hold float32 anyway); bone positions are rounded first and vertices are
expressed against the rounded bones, so the error does not add up along a chain of bones.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuralpuppet.apps.engines.scene import export_folder, export_stem, unique_names
from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import atomic_path, write_image

#: the editor version the JSON says it comes from (runtimes look at "4.2" only)
SPINE_VERSION = "4.2.40"
#: the animation's name in the JSON
ANIMATION = "animation"
#: decimals kept for positions (pixels) and offsets
DECIMALS = 4
#: decimals kept for uvs (1e-7 of a 4096 px page is 0.0004 px)
UV_DECIMALS = 7


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def write_spine(scene, folder, *, name: str | None = None) -> list[Path]:
    """Write ``folder/<name>.json``, ``folder/<name>.atlas`` and ``folder/<name>.png`` (see the module doc).

    Args:
        scene: an :class:`~.scene.EngineScene`.
        folder: the output folder (created if missing).
        name: file stem and atlas region name (default ``scene.name``).

    Returns:
        the paths written: JSON, atlas, PNG. Each is written atomically.

    Raises:
        InputError: a name that is not a plain file name, or a folder that cannot be written.
    """
    stem = export_stem(scene.name if name is None else name)
    out = export_folder(folder)
    H, W = scene.atlas.shape[:2]
    skeleton = spine_json(scene, region=stem)
    atlas = atlas_text(f"{stem}.png", (W, H), stem)
    paths = (out / f"{stem}.json", out / f"{stem}.atlas", out / f"{stem}.png")
    try:
        with atomic_path(paths[0]) as tmp:
            tmp.write_text(json.dumps(skeleton, separators=(",", ":"), ensure_ascii=False) + "\n", encoding="utf-8")
        with atomic_path(paths[1]) as tmp:
            tmp.write_text(atlas, encoding="utf-8")
        write_image(paths[2], np.ascontiguousarray(scene.atlas, np.uint8))
    except OSError as exc:
        raise InputError(f"{out}: cannot write the Spine files ({exc.strerror or exc})") from None
    return list(paths)


def atlas_text(page: str, size: tuple[int, int], region: str) -> str:
    """The libGDX / Spine 4 atlas: one page (straight alpha, linear filtering), one region covering it.

    Args:
        page: the page's image file name, beside the atlas.
        size: (W, H) of the page in pixels.
        region: the region's name (the meshes' ``path``).
    """
    W, H = size
    return (f"{page}\nsize:{W},{H}\nfilter:Linear,Linear\npma:false\n"
            f"{region}\nbounds:0,0,{W},{H}\n")


def spine_json(scene, region: str) -> dict:
    """The skeleton data of ``scene`` as Spine 4.2 JSON (a dict; see the module doc).

    Args:
        scene: an :class:`~.scene.EngineScene`.
        region: the atlas region every mesh samples (covering the whole page).
    """
    K = scene.num_keys
    H, W = scene.atlas.shape[:2]
    bone_names = unique_names([b.name for b in scene.bones])
    # bones: rounded local positions, then the world positions those give (what a runtime computes)
    world = np.zeros((len(scene.bones), 2))
    bones = []
    for i, b in enumerate(scene.bones):
        entry = {"name": bone_names[i]}
        if b.parent is not None:
            local = _round(_flip(b.position) - world[b.parent])
            world[i] = world[b.parent] + local
            entry["parent"] = bone_names[b.parent]
            if local[0]:
                entry["x"] = float(local[0])
            if local[1]:
                entry["y"] = float(local[1])
        else:
            world[i] = _flip(b.position)
            if world[i].any():
                entry["x"], entry["y"] = (float(c) for c in _round(world[i]))
                world[i] = _round(world[i])
        bones.append(entry)

    slots, attachments, deforms = [], {}, {}
    setup_world = []
    for k, part in enumerate(scene.parts):
        origin = world[part.bone]
        setup = _round(_flip(scene.part_vertices(k)) - origin)  # (n, 2) bone space
        setup_world.append(setup + origin)
        slots.append({"name": part.name, "bone": bone_names[part.bone], "attachment": part.name})
        attachments[part.name] = {part.name: {
            "type": "mesh", "path": region,
            "uvs": _floats(np.round(np.asarray(part.uvs, np.float64), UV_DECIMALS)),
            "triangles": [int(i) for i in np.asarray(part.triangles).reshape(-1)],
            "vertices": _floats(setup), "hull": int(part.hull), "width": int(W), "height": int(H),
        }}
        keys = []
        for key in range(K):
            offsets = _round(_flip(scene.part_vertices(k, key)) - origin - setup).reshape(-1)
            keys.append(_deform_key(float(scene.times[key]), offsets, scene.interpolation == "step"))
        closing = dict(keys[-1], time=_time(K / scene.fps))
        closing.pop("curve", None)
        keys.append(closing)
        deforms[part.name] = {part.name: {"deform": keys}}

    animation = {"attachments": {"default": deforms}}
    if scene.order_changes:
        animation["drawOrder"] = draw_order_keys(scene.draw_order, scene.times, [p.name for p in scene.parts])

    pts = np.concatenate(setup_world) if setup_world else np.zeros((1, 2))
    lo, hi = pts.min(0), pts.max(0)
    head = {"hash": "", "spine": SPINE_VERSION, "x": float(_round(lo[0])), "y": float(_round(lo[1])),
            "width": float(_round(hi[0] - lo[0])), "height": float(_round(hi[1] - lo[1])),
            "fps": float(scene.fps), "images": "./", "audio": ""}
    data = {"skeleton": head, "bones": bones, "slots": slots,
            "skins": [{"name": "default", "attachments": attachments}],
            "animations": {ANIMATION: animation}}
    body = json.dumps(data, separators=(",", ":"), ensure_ascii=False).encode()
    head["hash"] = base64.b64encode(hashlib.sha1(body).digest()[:8]).decode().rstrip("=")
    return data


def draw_order_keys(draw_order: np.ndarray, times: np.ndarray, slot_names: list[str]) -> list[dict]:
    """Spine ``drawOrder`` keys for (K, P) orders (back to front) at ``times`` (K,).

    A key lists, in setup order, the slots not at their setup place, each with ``offset`` = its
    place now minus its setup place; the slots left out keep their setup place (the only
    places left, in order). A key with no ``offsets`` restores the setup order.
    """
    keys, last = [], None
    for k, order in enumerate(np.asarray(draw_order, np.int64).tolist()):
        if last is not None and order == last:
            continue
        place = {slot: pos for pos, slot in enumerate(order)}
        entry = {} if k == 0 else {"time": _time(times[k])}
        moved = [{"slot": slot_names[s], "offset": place[s] - s} for s in range(len(order)) if place[s] != s]
        if moved:
            entry["offsets"] = moved
        keys.append(entry)
        last = order
    return keys


def _deform_key(time: float, offsets: np.ndarray, stepped: bool) -> dict:
    key = {} if time == 0 else {"time": _time(time)}
    nz = np.nonzero(offsets)[0]
    if len(nz):
        start, end = int(nz[0]), int(nz[-1]) + 1
        if start:
            key["offset"] = start
        key["vertices"] = _floats(offsets[start:end])
    if stepped:
        key["curve"] = "stepped"
    return key


def _flip(v) -> np.ndarray:
    """Export pixels (y down) -> Spine (y up)."""
    return np.asarray(v, np.float64) * np.array([1.0, -1.0])


def _round(v):
    return np.round(np.asarray(v, np.float64), DECIMALS) + 0.0  # + 0.0: no "-0.0" in the file


def _time(t: float) -> float:
    return round(float(t), 9)


def _floats(a) -> list[float]:
    return [float(x) for x in np.asarray(a, np.float64).reshape(-1)]


# ---------------------------------------------------------------------------------------------
# reading (the checks): what a runtime makes of the files
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SpineMesh:
    """One slot's mesh attachment as read.

    Attributes:
        slot: the slot's name; ``bone`` the bone it is on; ``region`` the atlas region it samples.
        uvs: (n, 2) float64 page coordinates in [0, 1] (v down), from the region-relative uvs.
        triangles: (m, 3) int64 vertex indices.
        hull: hull vertices (Spine's ``hullLength`` / 2).
        setup: (n, 2) float64 world vertices of the setup pose, Spine axes (y up).
    """

    slot: str
    bone: str
    region: str
    uvs: np.ndarray
    triangles: np.ndarray
    hull: int
    setup: np.ndarray


@dataclass(frozen=True)
class SpineDeform:
    """One slot's deform timeline as read: ``times`` (F,), ``world`` (F, n, 2) world vertices
    at each key (setup vertices + offsets, through the slot bone's setup world transform, y up),
    ``curves`` (F,) "stepped" or "linear" (what leads from each key to the next)."""

    times: np.ndarray
    world: np.ndarray
    curves: tuple[str, ...]


@dataclass(frozen=True)
class SpineSkeleton:
    """The Spine files as a runtime sees them (setup pose, one animation).

    Attributes:
        version: ``skeleton.spine``.
        bones: bone name -> (2, 3) world affine of the setup pose.
        slots: slot names in setup (draw) order.
        meshes: slot name -> :class:`SpineMesh`.
        deform: slot name -> :class:`SpineDeform` (slots with a deform timeline).
        draw_order: the ``drawOrder`` keys as (time, slot indices back to front).
        page: (file name, (W, H), pma, (min filter, mag filter)) of the atlas page.
        regions: region name -> (x, y, w, h) pixels in the page.
        header: the ``skeleton`` object.
    """

    version: str
    bones: dict
    slots: tuple[str, ...]
    meshes: dict
    deform: dict
    draw_order: tuple
    page: tuple
    regions: dict
    header: dict

    def order_at(self, time: float) -> tuple[int, ...]:
        """Slot indices back to front at ``time``: the last drawOrder key at or before it (setup before the first)."""
        order = tuple(range(len(self.slots)))
        for t, o in self.draw_order:
            if t <= time + 1e-9:
                order = o
        return order


def read_spine(folder, name: str | None = None, animation: str | None = None) -> SpineSkeleton:
    """Read ``folder/<name>.json`` and its atlas back (unweighted meshes, the subset this module writes).

    Bones may carry translation, rotation, scale and shear (normal inheritance); the setup
    world transforms are composed as Spine's ``Bone.updateWorldTransform`` does.

    Args:
        folder: the folder :func:`write_spine` wrote.
        name: the file stem (default: the one ``.json`` in the folder).
        animation: which animation (default the first).

    Raises:
        InputError: a file missing or malformed, or something outside the subset.
    """
    folder = Path(folder)
    if name is None:
        found = sorted(folder.glob("*.json"))
        if len(found) != 1:
            raise InputError(f"{folder}: expected one Spine .json, found {len(found)}")
        name = found[0].stem
    path = folder / f"{name}.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from None
    try:
        return _read(data, folder / f"{name}.atlas", animation)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: not Spine data this reader knows ({exc.__class__.__name__}: {exc})") from None


def _read(data: dict, atlas_path: Path, animation: str | None) -> SpineSkeleton:
    page, regions = read_atlas(atlas_path)
    W, H = page[1]
    bones: dict[str, np.ndarray] = {}
    for b in data["bones"]:
        rot, sx, sy = b.get("rotation", 0.0), b.get("scaleX", 1.0), b.get("scaleY", 1.0)
        shx, shy = b.get("shearX", 0.0), b.get("shearY", 0.0)
        rx, ry = math.radians(rot + shx), math.radians(rot + 90 + shy)
        local = np.array([[math.cos(rx) * sx, math.cos(ry) * sy, b.get("x", 0.0)],
                          [math.sin(rx) * sx, math.sin(ry) * sy, b.get("y", 0.0)]])
        parent = b.get("parent")
        if parent is None:
            bones[b["name"]] = local
        else:
            p = bones[parent]  # KeyError: a parent after its child
            bones[b["name"]] = np.concatenate([p[:, :2] @ local[:, :2], p[:, :2] @ local[:, 2:] + p[:, 2:]], 1)
    slots = tuple(s["name"] for s in data["slots"])
    slot_bone = {s["name"]: s["bone"] for s in data["slots"]}
    skins = {s["name"]: s["attachments"] for s in data.get("skins", [])}
    default = skins.get("default", {})
    meshes = {}
    for s in data["slots"]:
        att_name = s.get("attachment")
        if att_name is None:
            continue
        att = default[s["name"]][att_name]
        if att.get("type") != "mesh":
            raise InputError(f"slot {s['name']}: attachment type {att.get('type')!r}, expected mesh")
        uvs = np.asarray(att["uvs"], np.float64).reshape(-1, 2)
        verts = np.asarray(att["vertices"], np.float64)
        if len(verts) != 2 * len(uvs):
            raise InputError(f"slot {s['name']}: weighted or malformed mesh ({len(verts)} numbers for {len(uvs)} uvs)")
        rx, ry, rw, rh = regions[att.get("path", att_name)]
        page_uvs = np.stack([(rx + uvs[:, 0] * rw) / W, (ry + uvs[:, 1] * rh) / H], 1)
        A = bones[slot_bone[s["name"]]]
        local = verts.reshape(-1, 2)
        meshes[s["name"]] = SpineMesh(
            slot=s["name"], bone=slot_bone[s["name"]], region=att.get("path", att_name), uvs=page_uvs,
            triangles=np.asarray(att["triangles"], np.int64).reshape(-1, 3), hull=int(att.get("hull", 0)),
            setup=local @ A[:, :2].T + A[:, 2])
    anims = data.get("animations", {})
    if animation is None:
        animation = next(iter(anims), None)
    anim = anims.get(animation, {}) if animation is not None else {}
    deform = {}
    for slot, per_att in anim.get("attachments", {}).get("default", {}).items():
        for att_name, timelines in per_att.items():
            if "deform" not in timelines or slot not in meshes:
                continue
            base = np.asarray(default[slot][att_name]["vertices"], np.float64)
            A = bones[slot_bone[slot]]
            times, world, curves = [], [], []
            for key in timelines["deform"]:
                v = base.copy()
                if "vertices" in key:
                    start = int(key.get("offset", 0))
                    off = np.asarray(key["vertices"], np.float64)
                    if start < 0 or start + len(off) > len(v):
                        raise InputError(f"slot {slot}: deform key at {key.get('time', 0)} runs past the mesh")
                    v[start:start + len(off)] += off
                times.append(float(key.get("time", 0.0)))
                world.append(v.reshape(-1, 2) @ A[:, :2].T + A[:, 2])
                curve = key.get("curve", "linear")
                curves.append("stepped" if curve == "stepped" else "linear" if curve == "linear" else "bezier")
            deform[slot] = SpineDeform(np.asarray(times), np.stack(world), tuple(curves))
    draw_order = []
    for key in anim.get("drawOrder", []):
        draw_order.append((float(key.get("time", 0.0)), _apply_offsets(key.get("offsets"), slots)))
    return SpineSkeleton(version=str(data.get("skeleton", {}).get("spine", "")), bones=bones, slots=slots,
                         meshes=meshes, deform=deform, draw_order=tuple(draw_order), page=page, regions=regions,
                         header=data.get("skeleton", {}))


def _apply_offsets(offsets, slots: tuple[str, ...]) -> tuple[int, ...]:
    """A drawOrder key's slot order, decoded as Spine's ``SkeletonJson`` does."""
    n = len(slots)
    if not offsets:
        return tuple(range(n))
    index = {s: i for i, s in enumerate(slots)}
    order = [-1] * n
    unchanged = []
    original = 0
    for entry in offsets:
        s = index[entry["slot"]]
        if s < original:
            raise InputError(f"drawOrder offsets must list slots in setup order ({entry['slot']} is out of order)")
        while original != s:
            unchanged.append(original)
            original += 1
        target = original + int(entry["offset"])
        if not 0 <= target < n or order[target] != -1:
            raise InputError(f"drawOrder offset of {entry['slot']} puts it at {target}, outside or taken")
        order[target] = original
        original += 1
    unchanged += list(range(original, n))
    for i in range(n - 1, -1, -1):
        if order[i] == -1:
            order[i] = unchanged.pop()
    return tuple(order)


def read_atlas(path) -> tuple[tuple, dict]:
    """A one-page libGDX / Spine 4 atlas: ((page file, (W, H), pma, filters), {region: (x, y, w, h)}).

    Reads the 4.x fields (``bounds``) and the older ones (``xy`` + ``size``); rotated regions
    are refused (this module never writes them).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    page, regions, region, closed = None, {}, None, False
    for raw in lines:
        line = raw.strip()
        if not line:
            closed = page is not None  # a blank line ends a page
            continue
        if ":" not in line:
            if page is None:
                page = {"file": line, "size": None, "pma": False, "filter": None}
            elif closed:
                raise InputError(f"{path}: more than one atlas page; not read here")
            else:
                region = line
                regions[region] = [0, 0, 0, 0]
            continue
        key, value = (s.strip() for s in line.split(":", 1))
        fields = [v.strip() for v in value.split(",")]
        if page is None:
            continue  # header fields before the page
        if region is None:
            if key == "size":
                page["size"] = (int(fields[0]), int(fields[1]))
            elif key == "pma":
                page["pma"] = value == "true"
            elif key == "filter":
                page["filter"] = tuple(fields)
        else:
            r = regions[region]
            if key == "bounds":
                r[:] = [int(f) for f in fields]
            elif key == "xy":
                r[0:2] = [int(f) for f in fields]
            elif key == "size":
                r[2:4] = [int(f) for f in fields]
            elif key == "rotate" and value not in ("false", "0"):
                raise InputError(f"{path}: region {region} is rotated; not read here")
    if page is None or page["size"] is None:
        raise InputError(f"{path}: no atlas page with a size")
    return (page["file"], page["size"], page["pma"], page["filter"]), {k: tuple(v) for k, v in regions.items()}
