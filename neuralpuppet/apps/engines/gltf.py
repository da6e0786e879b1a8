"""glTF 2.0 out of an :class:`~.scene.EngineScene`: a ``.glb``, or a ``.gltf`` + ``.bin`` + ``.png``.

What the file holds (one buffer, float32 throughout):

- **The skeleton** (:attr:`EngineScene.bones`) as a hierarchy of plain nodes named
  ``<bone>_bone``: each bone's translation is its rest position relative to its parent bone
  (``x / pixels_per_unit``, ``-y / pixels_per_unit``, z 0), and the bones are never animated.
- **One mesh node per part, a child of its bone's node**, named after the part; the part
  nodes are the file's first nodes, in rest draw order (back to front). A part node's
  translation is ``(0, 0, layer * z_step)``: front parts sit nearer the camera, in the node
  (the object's origin), not in the vertices. Each part's mesh is one triangle primitive with
  POSITION (relative to the bone: ``vertex - bone position``, z 0), TEXCOORD_0 and its indices.
- **One material** for every part: the atlas embedded as PNG (straight alpha; the atlas has its
  edge colours spread into transparent texels, so filtering leaves no fringes), alphaMode
  BLEND, doubleSided, ``KHR_materials_unlit`` (lights do not change the colours), sampler
  LINEAR / CLAMP_TO_EDGE without mipmaps. The PNG is the atlas padded to power-of-two sides
  by repeating its last row and column (:func:`power_of_two_atlas`), TEXCOORD_0 the atlas uvs
  scaled to match (glTF's uv origin is the image's top-left corner, v down, as ours).
- **The animation as morph targets.** Each part's base POSITION is the rest pose and it has
  one morph target per key holding ``key - rest`` (2D: z 0). One animation drives the
  ``weights`` of every part node: key k's target has weight 1 at ``times[k]`` and the others 0,
  with STEP interpolation for ``interpolation == "step"`` (each key held) and LINEAR for
  ``"linear"`` (which blends key k into key k + 1 exactly as a linear in-between of the two).
  Morph targets and not bone animation, because the fitted deformation is per vertex (the
  decoder's free offsets are not rigid per part): no bone animation reproduces the fitted
  vertices, and morph targets reproduce them exactly.
- **The draw order per key**, where it changes (:attr:`EngineScene.order_changes`): a
  ``translation`` channel per part node (STEP, at the key times) whose z is the part's layer
  at that key times ``z_step``, so the objects' origins, not only their pixels, follow the
  order (three.js sorts transparent objects by them, and shows the change).
- **A closing key**: every sampler has one time more than there are keys, one frame (1 / fps)
  after the last key (``K / fps`` for keys at ``k / fps``), repeating the last key, so a looping
  player holds the last key for a frame as it holds every other (Spine's and Godot's exports
  do the same).
- **An orthographic camera** framing exactly the run's canvas square, looking down -z from in
  front of every part.

Why parts hang under bones and not on a skin: a skinned mesh node's own transform is
ignored, so with a skin every part sat at the origin, and players that sort transparent
(BLEND) objects by their origin (Blender's EEVEE, many engines) then ordered the layers
arbitrarily. With each part a child of its bone, rotating a bone in Blender or an engine
moves the part and every part hung below it, as the skin did, and the object's origin carries
its layer.

Coordinates: the scene's export pixels (x right, y down) become glTF's y-up metres, ``x =
x_px / pixels_per_unit``, ``y = -y_px / pixels_per_unit``. Flipping y mirrors every triangle,
so the scene's triangles (counter-clockwise in y-down image coordinates) are written with two
corners swapped, counter-clockwise seen from +z (front-facing to the camera). A vertex's world
position is its bone's world position (the sum of the bone translations up the hierarchy) plus
the part node's translation plus POSITION plus the morph targets' weighted deltas.

Key times are float32, each rounded down (:func:`key_times_f32`), so a player asked for the
frame at ``k / fps`` lands on key k.

The key names are the meshes' ``extras.targetNames`` (three.js names its morph targets from
them) and the animation's ``extras.keyNames``; the scene's ``extras`` hold the fps, the
interpolation, the canvas in pixels and the scale, so a reader can undo the conversion.
"""

from __future__ import annotations

import io
import json
import math
import numbers
import struct
from pathlib import Path
from urllib.parse import quote

import numpy as np
from PIL import Image

from neuralpuppet.apps.engines.scene import EngineScene, unique_names
from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import atomic_path, write_json

SUFFIXES = (".glb", ".gltf")

#: default z between two layers, in glTF units (metres): 0.1 px at 100 pixels per unit
Z_STEP = 0.001
#: distance from the front-most layer to the camera, in glTF units
CAMERA_DISTANCE = 1.0

# glTF enums
_FLOAT, _USHORT, _UINT = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _CLAMP_TO_EDGE = 9729, 33071
_TRIANGLES = 4
_COMPONENTS = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
_GLB_MAGIC, _GLB_JSON, _GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942


class _Buffer:
    """The one binary buffer, its buffer views and accessors, as the JSON lists glTF wants."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.length = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None, stride: int | None = None) -> int:
        """A buffer view over ``data`` (4-byte aligned, as every accessor type needs); its index."""
        pad = (-self.length) % 4
        if pad:
            self.chunks.append(b"\0" * pad)
            self.length += pad
        v = {"buffer": 0, "byteOffset": self.length, "byteLength": len(data)}
        if stride is not None:
            v["byteStride"] = stride
        if target is not None:
            v["target"] = target
        self.chunks.append(data)
        self.length += len(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, component: int, view: int | None = None, offset: int = 0,
                 target: int | None = None, bounds: bool = False, normalized: bool = False) -> int:
        """An accessor of ``array`` ((n,) or (n, c), already of the component's dtype); its index.

        With ``view`` None the array gets its own buffer view; otherwise it is read from
        ``offset`` bytes into that view. ``bounds`` adds min/max (POSITION and animation
        inputs need them), taken from the stored values themselves.
        """
        a = np.ascontiguousarray(array)
        if view is None:
            view = self.view(a.tobytes(), target)
        c = 1 if a.ndim == 1 else a.shape[1]
        acc = {"bufferView": view, "componentType": component, "count": int(a.shape[0]), "type": _COMPONENTS[c]}
        if offset:
            acc["byteOffset"] = offset
        if normalized:
            acc["normalized"] = True
        if bounds:
            flat = a.reshape(len(a), c).astype(np.float64)
            acc["min"], acc["max"] = flat.min(0).tolist(), flat.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def data(self) -> bytes:
        return b"".join(self.chunks) + b"\0" * ((-self.length) % 4)


def blender_suffix(name: str, i: int) -> str:
    """The ``i``-th repeat of ``name`` as Blender names it: ``name.001``, ``name.002``..."""
    return f"{name}.{i:03d}"


def _plain(x):
    """JSON-ready copy of ``x`` (numpy arrays and scalars, paths and tuples made plain)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    return x


def power_of_two_atlas(atlas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The atlas padded to power-of-two sides, and the uv scale that keeps every texel in place.

    Some engines (WebGL 1, older mobile GPUs) cannot filter or mipmap other sizes. The padding
    repeats the last row and column, so a clamped bilinear lookup reads the same colours as in
    the original atlas (which clamps to those texels): texel centres move from
    ``(c + .5) / Wa`` to ``(c + .5) / Wp``, i.e. u scales by ``Wa / Wp`` (v by ``Ha / Hp``).

    Args:
        atlas: (Ha, Wa, 4) uint8 straight RGBA.

    Returns:
        (Hp, Wp, 4) uint8 padded atlas, and (2,) float64 scale (Wa / Wp, Ha / Hp) of (u, v).
    """
    Ha, Wa = atlas.shape[:2]
    Hp, Wp = (1 << max(0, int(n) - 1).bit_length() for n in (Ha, Wa))
    padded = np.pad(np.ascontiguousarray(atlas, np.uint8), ((0, Hp - Ha), (0, Wp - Wa), (0, 0)), mode="edge")
    return padded, np.array([Wa / Wp, Ha / Hp])


def key_times_f32(times: np.ndarray) -> np.ndarray:
    """(K,) float32 key times, each the nearest float32 at or below its float64 time.

    A player asked for the frame at ``k / fps`` (a float64 time) then finds key k's time at or
    before it, so a STEP animation shows key k there and not key k - 1.
    """
    t = np.asarray(times, np.float64)
    t32 = t.astype(np.float32)
    above = t32.astype(np.float64) > t
    t32[above] = np.nextafter(t32[above], np.float32(-np.inf))
    return t32


def _closing_time(scene: EngineScene) -> float:
    """The closing key's time: one frame after the last key, ``K / fps`` for keys at ``k /
    fps`` (computed so, as a player computes frame K's time, rather than as the sum
    ``times[-1] + 1 / fps``, which can land an ulp away)."""
    after = float(scene.times[-1]) + 1.0 / float(scene.fps)
    regular = scene.num_keys / float(scene.fps)
    return regular if abs(after - regular) <= 1e-9 * max(1.0, regular) else after


def _png(atlas: np.ndarray) -> bytes:
    """(Ha, Wa, 4) uint8 straight RGBA -> PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(atlas, np.uint8), "RGBA").save(buf, format="PNG")
    return buf.getvalue()


def gltf_document(scene: EngineScene, *, pixels_per_unit: float = 100.0,
                  z_step: float = Z_STEP) -> tuple[dict, bytes, bytes]:
    """The glTF JSON of ``scene``, its binary buffer and the atlas PNG (see the module doc).

    The JSON's buffer and image carry no ``uri`` and the image no buffer view yet: the
    writer adds them for ``.glb`` (image in the buffer) or ``.gltf`` (files beside it).
    The pieces: the parts' meshes (:func:`_part_meshes`), the skeleton (:func:`_bone_nodes`),
    the camera (:func:`_camera`) and the animation (:func:`_animation`).

    Args:
        scene: the puppet and its animation, in export pixels (x right, y down).
        pixels_per_unit: export pixels per glTF unit (metre).
        z_step: z between two adjacent layers, in glTF units.

    Returns:
        (document, buffer bytes, PNG bytes).

    Raises:
        InputError: a non-positive or non-finite ``pixels_per_unit`` or ``z_step``.
    """
    for label, value in (("pixels_per_unit", pixels_per_unit), ("z_step", z_step)):
        if not (isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value) and value > 0):
            raise InputError(f"glTF export: {label} must be a positive number, got {value!r}")
    ppu, z_step = float(pixels_per_unit), float(z_step)
    P, B = len(scene.parts), len(scene.bones)
    buf = _Buffer()

    def to_gltf(px: np.ndarray) -> np.ndarray:  # (n, 2) px -> (n, 3) float64 metres, y up, z 0
        return np.stack([px[:, 0] / ppu, -px[:, 1] / ppu, np.zeros(len(px))], 1)

    # names: parts keep theirs, bones are "<bone>_bone", the camera "camera"; all unique
    node_names = unique_names([p.name for p in scene.parts] + [f"{b.name}_bone" for b in scene.bones] + ["camera"],
                              blender_suffix)
    part_names, bone_names, camera_name = node_names[:P], node_names[P:-1], node_names[-1]
    target_names = unique_names(list(scene.key_names), blender_suffix)
    bone_node0 = P  # nodes: parts, then bones (skeleton root first), then the camera
    camera_node = P + B

    atlas, uv_scale = power_of_two_atlas(scene.atlas)
    meshes, nodes = _part_meshes(scene, buf, to_gltf, part_names, target_names, uv_scale, z_step)
    bones, roots = _bone_nodes(scene, to_gltf, part_names, bone_names, bone_node0)
    camera, cameras = _camera(scene, to_gltf, camera_name, ppu, z_step)
    nodes += bones + [camera]
    animation = _animation(scene, buf, target_names, z_step)

    doc = {
        "asset": {"version": "2.0", "generator": "neuralpuppet"},
        "extensionsUsed": ["KHR_materials_unlit"],
        "scene": 0,
        "scenes": [{"name": scene.name, "nodes": [bone_node0 + j for j in roots] + [camera_node],
                    "extras": _plain({"generator": "neuralpuppet", "fps": scene.fps,
                                      "interpolation": scene.interpolation, "keyNames": list(scene.key_names),
                                      "keyTimes": scene.times, "drawOrder": scene.draw_order,
                                      "canvasOrigin": scene.canvas_origin, "canvasExtent": scene.canvas_extent,
                                      "pixelsPerUnit": ppu, "zStep": z_step,
                                      "atlasSize": [scene.atlas.shape[1], scene.atlas.shape[0]],
                                      "meta": scene.meta})}],
        "nodes": nodes,
        "meshes": meshes,
        "cameras": cameras,
        "animations": [animation],
        "materials": [{"name": f"{scene.name}_atlas",
                       "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                                "roughnessFactor": 1.0},
                       "alphaMode": "BLEND", "doubleSided": True, "extensions": {"KHR_materials_unlit": {}}}],
        "textures": [{"sampler": 0, "source": 0}],
        "samplers": [{"magFilter": _LINEAR, "minFilter": _LINEAR, "wrapS": _CLAMP_TO_EDGE, "wrapT": _CLAMP_TO_EDGE}],
        "images": [{"name": f"{scene.name}_atlas", "mimeType": "image/png"}],
        "bufferViews": buf.views,
        "accessors": buf.accessors,
        "buffers": [{"byteLength": 0}],
    }
    data = buf.data()
    doc["buffers"][0]["byteLength"] = len(data)
    return doc, data, _png(atlas)


def _part_meshes(scene: EngineScene, buf, to_gltf, part_names, target_names, uv_scale, z_step: float):
    """Each part's mesh (relative to its bone, a morph target per key) and its node, at its
    layer's z at rest (parts are listed back to front)."""
    K = scene.num_keys
    meshes, nodes = [], []
    for k, part in enumerate(scene.parts):
        n = len(part.vertex_index)
        bone_px = scene.bones[part.bone].position
        base = to_gltf(scene.part_vertices(k) - bone_px).astype(np.float32)  # (n, 3), relative to the bone
        attributes = {
            "POSITION": buf.accessor(base, _FLOAT, target=_ARRAY_BUFFER, bounds=True),
            "TEXCOORD_0": buf.accessor((part.uvs * uv_scale).astype(np.float32), _FLOAT, target=_ARRAY_BUFFER),
        }
        # deltas against the stored float32 base, so that base + delta lands on the key
        deltas = np.stack([to_gltf(scene.part_vertices(k, key) - bone_px) for key in range(K)]) - base  # (K, n, 3)
        deltas = deltas.astype(np.float32)
        morph_view = buf.view(deltas.tobytes(), _ARRAY_BUFFER, stride=12)
        targets = [{"POSITION": buf.accessor(deltas[key], _FLOAT, view=morph_view, offset=key * n * 12, bounds=True)}
                   for key in range(K)]
        tri = np.asarray(part.triangles, np.int64)[:, [0, 2, 1]]  # y flip: swap two corners to stay CCW
        index_dtype, index_type = (np.uint16, _USHORT) if n < 65535 else (np.uint32, _UINT)
        indices = buf.accessor(tri.reshape(-1).astype(index_dtype), index_type, target=_ELEMENT_ARRAY_BUFFER)
        meshes.append({
            "name": part_names[k],
            "primitives": [{"attributes": attributes, "indices": indices, "material": 0, "mode": _TRIANGLES,
                            "targets": targets}],
            "weights": [0.0] * K,
            "extras": {"targetNames": target_names},
        })
        # the part's layer at rest (its index: parts are listed back to front) in the node
        nodes.append({"name": part_names[k], "mesh": k, "translation": [0.0, 0.0, k * z_step]})
    return meshes, nodes


def _bone_nodes(scene: EngineScene, to_gltf, part_names, bone_names, bone_node0: int):
    """The skeleton's nodes: translations relative to the parent bone, never animated; each bone
    carries its part's node, then its child bones. Returns the nodes and the root bones."""
    B = len(scene.bones)
    nodes = []
    world = [to_gltf(b.position.reshape(1, 2))[0] for b in scene.bones]  # (3,) each
    children: dict[int, list[int]] = {j: [] for j in range(B)}
    for k, part in enumerate(scene.parts):
        children[part.bone].append(k)
    for j, b in enumerate(scene.bones):
        if b.parent is not None:
            children[b.parent].append(bone_node0 + j)
    for j, b in enumerate(scene.bones):
        local = world[j] - (world[b.parent] if b.parent is not None else 0.0)
        node = {"name": bone_names[j]}
        if np.any(local != 0):
            node["translation"] = [float(c) for c in local]
        if children[j]:
            node["children"] = children[j]
        node["extras"] = {"part": None if b.part is None else part_names[b.part],
                          "pixels": [float(c) for c in b.position]}
        nodes.append(node)
    roots = [j for j, b in enumerate(scene.bones) if b.parent is None]
    return nodes, roots


def _camera(scene: EngineScene, to_gltf, camera_name: str, ppu: float, z_step: float):
    """The camera's node and glTF camera: the canvas square, from in front of every layer."""
    P = len(scene.parts)
    centre = np.asarray(scene.canvas_origin, np.float64) + scene.canvas_extent / 2.0
    half = scene.canvas_extent / 2.0 / ppu
    front = (P - 1) * z_step
    cam_pos = to_gltf(centre.reshape(1, 2))[0] + [0.0, 0.0, front + CAMERA_DISTANCE]
    node = {"name": camera_name, "camera": 0, "translation": [float(c) for c in cam_pos]}
    cameras = [{"name": camera_name, "type": "orthographic",
                "orthographic": {"xmag": half, "ymag": half, "znear": CAMERA_DISTANCE / 100.0,
                                 "zfar": front + 2.0 * CAMERA_DISTANCE}}]
    return node, cameras


def _animation(scene: EngineScene, buf, target_names, z_step: float) -> dict:
    """The animation: key k's target at weight 1 from times[k], and a closing key one frame
    after the last repeating it; one pair of accessors for all parts; where the draw order
    changes, each part's layer (z) at each key, held (STEP) to the next."""
    P, K = len(scene.parts), scene.num_keys
    # each part's layer (its place back to front) at each key, and the closing key
    layer_key = np.argsort(scene.draw_order, axis=1)  # (K, P): draw_order[k, layer] = part
    layer_key = np.concatenate([layer_key, layer_key[-1:]]).astype(np.float64)  # (K + 1, P)
    closing = _closing_time(scene)
    times = buf.accessor(key_times_f32(np.append(scene.times, closing)), _FLOAT, bounds=True)
    eye = np.eye(K, dtype=np.float32)
    weights = buf.accessor(np.concatenate([eye, eye[-1:]]).reshape(-1), _FLOAT)
    mode = "STEP" if scene.interpolation == "step" else "LINEAR"
    samplers = [{"input": times, "output": weights, "interpolation": mode} for _ in range(P)]
    channels = [{"sampler": k, "target": {"node": k, "path": "weights"}} for k in range(P)]
    if scene.order_changes:  # each part's layer at each key, held (STEP) to the next
        z = np.zeros((P, K + 1, 3), np.float32)
        z[:, :, 2] = layer_key.T * z_step
        z_view = buf.view(z.tobytes())
        for k in range(P):
            out = buf.accessor(z[k], _FLOAT, view=z_view, offset=k * (K + 1) * 12)
            channels.append({"sampler": len(samplers), "target": {"node": k, "path": "translation"}})
            samplers.append({"input": times, "output": out, "interpolation": "STEP"})
    return {"name": scene.name, "samplers": samplers, "channels": channels, "extras": {"keyNames": target_names}}


def write_gltf(scene: EngineScene, path, *, pixels_per_unit: float = 100.0, z_step: float = Z_STEP) -> list[Path]:
    """Write ``scene`` as glTF 2.0: ``path`` ending in ``.glb`` (one binary file, everything
    embedded) or ``.gltf`` (JSON, with ``<stem>.bin`` and ``<stem>.png`` beside it).

    Every file is written atomically. See the module doc for what the file holds.

    Args:
        scene: the puppet and its animation, in export pixels (x right, y down).
        path: the ``.glb`` or ``.gltf`` file to write (its folder is created).
        pixels_per_unit: export pixels per glTF unit (metre); 100 makes a 1920 px frame 19.2 m.
        z_step: z between two adjacent layers, in glTF units.

    Returns:
        the written paths (the ``.gltf`` first, then its ``.bin`` and ``.png``).

    Raises:
        InputError: a suffix other than ``.glb`` / ``.gltf``, or a bad ``pixels_per_unit`` / ``z_step``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        got = f"not {path.suffix!r}" if suffix else "give the name a suffix"
        raise InputError(f"{path}: a glTF export is a .glb or .gltf file ({got})")
    doc, data, png = gltf_document(scene, pixels_per_unit=pixels_per_unit, z_step=z_step)
    if suffix == ".gltf":
        bin_path, png_path = path.with_suffix(".bin"), path.with_suffix(".png")
        doc["buffers"][0]["uri"] = quote(bin_path.name)
        doc["images"][0]["uri"] = quote(png_path.name)
        with atomic_path(bin_path) as tmp:
            tmp.write_bytes(data)
        with atomic_path(png_path) as tmp:
            tmp.write_bytes(png)
        write_json(path, doc)
        return [path, bin_path, png_path]
    # .glb: the PNG goes into the buffer, after the geometry
    pad = (-len(data)) % 4
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(data) + pad, "byteLength": len(png)})
    doc["images"][0]["bufferView"] = len(doc["bufferViews"]) - 1
    data = data + b"\0" * pad + png
    data += b"\0" * ((-len(data)) % 4)
    doc["buffers"][0]["byteLength"] = len(data)
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(data)
    blob = b"".join([struct.pack("<III", _GLB_MAGIC, 2, total), struct.pack("<II", len(js), _GLB_JSON), js,
                     struct.pack("<II", len(data), _GLB_BIN), data])
    with atomic_path(path) as tmp:
        tmp.write_bytes(blob)
    return [path]
