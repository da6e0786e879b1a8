"""The glTF 2.0 writer (:mod:`neuralpuppet.apps.engines.gltf`), read back three ways.

1. Our own reader (struct + json + numpy, below): the GLB chunks, buffer views and accessors
   read back must give every key's vertices (the bone's origin + base + morph target, undoing
   the unit and axis conversion) to 1e-4 px, front-facing triangles, the key times (with the
   closing key) and interpolation, each part's layer at each key (its node's translation), the
   node order, the parts under their bones (no skin), the skeleton and the camera framing.
   Deliberately wrong exports must fail it.
2. The Khronos glTF validator (npm ``gltf-validator``, run by ``tests/js/validate_gltf.mjs``):
   no errors, warnings, infos or hints.
3. three.js (npm ``three``) in headless Chromium renders the .glb through its own camera and
   animation, and the pictures must match the project's renderer at the same poses, in the
   key's draw order where it changes.

The node tools live in ``tests/js`` (``make js`` runs ``npm ci --prefix tests/js``); without
them, or without chromium / chromedriver, those tests skip saying what to install, and fail
when ``NEURALPUPPET_REQUIRE_BROWSER`` is set. Pictures go to
``$NEURALPUPPET_TEST_ARTIFACTS/engines`` (default ``test-artifacts/engines``).

Runs are parametrised by fixture name (:data:`RUNS`), so larger runs join by name.
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import io
import json
import os
import shutil
import struct
import subprocess
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest
import torch
from PIL import Image

from neuralpuppet.apps.engines.gltf import Z_STEP, blender_suffix, gltf_document, write_gltf
from neuralpuppet.apps.engines.scene import Bone, EngineScene, PartMesh, scene_from_model, unique_names
from neuralpuppet.errors import InputError

#: the run fixtures every run-based test is repeated on: the procedural tiny run and tiny runs
#: of two shared characters (tests/conftest.py; they skip where the shared datasets are absent)
RUNS = ["tiny_run", "gbot_run", "brawler_run"]
JS_DIR = Path(__file__).resolve().parent / "js"
ARTIFACTS = Path(os.environ.get("NEURALPUPPET_TEST_ARTIFACTS", Path(__file__).resolve().parents[1] / "test-artifacts"))
PPU = 100.0
RENDER_SIZE = 256


# ---------------------------------------------------------------------------------------------
# a small glTF reader
# ---------------------------------------------------------------------------------------------
_DTYPES = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def read_glb(path: Path) -> tuple[dict, bytes]:
    """(JSON document, BIN chunk) of a .glb, its header and chunk layout checked."""
    data = Path(path).read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert (magic, version, length) == (0x46546C67, 2, len(data)), "bad GLB header"
    chunks, off = [], 12
    while off < length:
        size, kind = struct.unpack_from("<II", data, off)
        assert size % 4 == 0, "GLB chunks are 4-byte aligned"
        chunks.append((kind, data[off + 8:off + 8 + size]))
        off += 8 + size
    assert off == length and [k for k, _ in chunks] == [0x4E4F534A, 0x004E4942], "GLB needs one JSON then one BIN chunk"
    doc = json.loads(chunks[0][1])
    assert doc["buffers"][0]["byteLength"] <= len(chunks[1][1]) and "uri" not in doc["buffers"][0]
    return doc, chunks[1][1]


def read_gltf(path: Path) -> tuple[dict, bytes]:
    """(JSON document, buffer) of a .gltf and the .bin its buffer names."""
    doc = json.loads(Path(path).read_text())
    data = (Path(path).parent / unquote(doc["buffers"][0]["uri"])).read_bytes()
    assert len(data) == doc["buffers"][0]["byteLength"]
    return doc, data


def accessor(doc: dict, buf: bytes, i: int) -> np.ndarray:
    """Accessor ``i`` as (count,) or (count, components), normalised integers as floats."""
    a = doc["accessors"][i]
    view = doc["bufferViews"][a["bufferView"]]
    dt = np.dtype(_DTYPES[a["componentType"]]).newbyteorder("<")
    c, n = _NCOMP[a["type"]], a["count"]
    elem = dt.itemsize * c
    stride = view.get("byteStride", elem)
    start = view.get("byteOffset", 0) + a.get("byteOffset", 0)
    assert start % dt.itemsize == 0 and stride >= elem, f"accessor {i}: misaligned"
    assert a.get("byteOffset", 0) + stride * (n - 1) + elem <= view["byteLength"], f"accessor {i} overruns its view"
    out = np.ndarray((n, c), dt, buffer=buf, offset=start, strides=(stride, dt.itemsize)).copy()
    if a.get("normalized"):
        out = out / np.iinfo(dt).max
    return out[:, 0] if c == 1 else out


def image_bytes(doc: dict, buf: bytes, folder: Path | None = None) -> bytes:
    """The bytes of the document's one image (buffer view in a GLB, a file beside a .gltf)."""
    im = doc["images"][0]
    if "bufferView" in im:
        v = doc["bufferViews"][im["bufferView"]]
        return buf[v.get("byteOffset", 0):v.get("byteOffset", 0) + v["byteLength"]]
    return (folder / unquote(im["uri"])).read_bytes()


def _signed_area(xy: np.ndarray, tri: np.ndarray) -> np.ndarray:
    a, b, c = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))


def _to_px(p: np.ndarray, ppu: float) -> np.ndarray:
    """(n, 3) glTF metres, y up -> (n, 2) export pixels, y down."""
    return np.stack([p[:, 0] * ppu, -p[:, 1] * ppu], 1)


def _parents(doc: dict) -> dict[int, int]:
    """child node -> its parent node."""
    return {c: i for i, n in enumerate(doc["nodes"]) for c in n.get("children", [])}


def _world_translation(doc: dict, node: int, parents: dict[int, int]) -> np.ndarray:
    """(3,) the node's origin in the scene: the translations summed up its parents (the writer
    puts neither rotation nor scale on any node, which :func:`check_export` asserts)."""
    world, at = np.zeros(3), node
    while at is not None:
        world += doc["nodes"][at].get("translation", [0.0, 0.0, 0.0])
        at = parents.get(at)
    return world


def key_vertices(doc: dict, buf: bytes, key: int) -> dict[str, np.ndarray]:
    """Part node name -> (n, 2) its vertices at key ``key`` in export pixels, as a player computes
    them: the node's world origin + POSITION + the key's morph target."""
    ppu = float(doc["scenes"][0]["extras"]["pixelsPerUnit"])
    parents = _parents(doc)
    out = {}
    for i, node in enumerate(doc["nodes"]):
        if "mesh" in node:
            prim = doc["meshes"][node["mesh"]]["primitives"][0]
            p = (accessor(doc, buf, prim["attributes"]["POSITION"]).astype(np.float64)
                 + accessor(doc, buf, prim["targets"][key]["POSITION"]))
            out[node["name"]] = _to_px(p + _world_translation(doc, i, parents), ppu)
    return out


def check_export(scene: EngineScene, doc: dict, buf: bytes, png: bytes, ppu: float = PPU, z_step: float = Z_STEP):
    """Assert that the glTF ``doc`` + ``buf`` (+ its image ``png``) holds ``scene`` exactly.

    The file's layout is the writer's: nodes ``0 .. P - 1`` the parts (rest draw order), then
    one node per bone (:attr:`EngineScene.bones` order), then the camera."""
    P, K = len(scene.parts), scene.num_keys
    assert doc["asset"]["version"] == "2.0" and doc["asset"]["generator"] == "neuralpuppet"
    assert len(doc["buffers"]) == 1 and "KHR_materials_unlit" in doc["extensionsUsed"]
    nodes = doc["nodes"]
    names = [n.get("name") for n in nodes]
    assert len(set(names)) == len(names), f"node names repeat: {names}"
    # no skin: the parts hang under their bones' nodes
    assert "skins" not in doc and not any("skin" in n for n in nodes), "the export has a skin"
    assert not any(t in n for n in nodes for t in ("rotation", "scale", "matrix"))
    # one node per part, in draw order, first
    assert names[:P] == [p.name for p in scene.parts]
    parents = _parents(doc)
    assert doc["scenes"][doc["scene"]]["extras"]["generator"] == "neuralpuppet"
    bone_node0 = P
    layer_z = _check_animation(scene, doc, buf)  # (P, K) each part node's z at each key
    all_z = []
    for k, part in enumerate(scene.parts):
        node = nodes[k]
        # under its bone, at its rest layer: the object's origin is the bone's, z its layer
        assert parents.get(k) == bone_node0 + part.bone, f"{part.name}: not a child of its bone's node"
        np.testing.assert_allclose(node.get("translation", [0.0] * 3), [0.0, 0.0, k * z_step], rtol=0, atol=1e-12,
                                   err_msg=f"{part.name}: node translation")
        origin = _world_translation(doc, k, parents)  # (3,) the rest layer in z
        np.testing.assert_allclose(origin[:2], scene.bones[part.bone].position * [1, -1] / ppu, rtol=0, atol=1e-9,
                                   err_msg=f"{part.name}: the node's origin is not its bone's")
        mesh = doc["meshes"][node["mesh"]]
        (prim,) = mesh["primitives"]
        assert set(prim["attributes"]) == {"POSITION", "TEXCOORD_0"}
        n = len(part.vertex_index)
        base = accessor(doc, buf, prim["attributes"]["POSITION"]).astype(np.float64)  # (n, 3), relative to the bone
        assert base.shape == (n, 3)
        pos_acc = doc["accessors"][prim["attributes"]["POSITION"]]
        assert pos_acc["min"] == base.min(0).tolist() and pos_acc["max"] == base.max(0).tolist()
        assert (base[:, 2] == 0).all(), f"{part.name}: the mesh has a z (the layer belongs in the node)"
        # the rest pose itself is float32 (half an ulp: 1e-4 px at 3000 px from the bone)
        np.testing.assert_allclose(_to_px(base + origin, ppu), scene.part_vertices(k), rtol=2.0 ** -24, atol=1e-4,
                                   err_msg=f"{part.name}: rest vertices")
        # every key: base + its morph target, in 2D, placed by the node (z: its layer at that key)
        assert len(prim["targets"]) == K and mesh["weights"] == [0.0] * K
        for key in range(K):
            d = accessor(doc, buf, prim["targets"][key]["POSITION"]).astype(np.float64)
            acc = doc["accessors"][prim["targets"][key]["POSITION"]]
            assert acc["min"] == d.min(0).tolist() and acc["max"] == d.max(0).tolist()
            assert (d[:, 2] == 0).all(), f"{part.name}: key {key}'s morph target moves z"
            v = base + d + origin
            np.testing.assert_allclose(_to_px(v, ppu), scene.part_vertices(k, key), rtol=0, atol=1e-4,
                                       err_msg=f"{part.name}: key {key}")
            np.testing.assert_allclose(layer_z[k, key], scene.layer(k, key) * z_step, rtol=0, atol=1e-7,
                                       err_msg=f"{part.name}: z at key {key}")
        all_z.append(layer_z[k])
        assert mesh["extras"]["targetNames"] == list(unique_names(scene.key_names, blender_suffix))
        # triangles: in range, the scene's own with two corners swapped, front-facing from +z
        tri = accessor(doc, buf, prim["indices"]).astype(np.int64).reshape(-1, 3)
        assert prim.get("mode", 4) == 4 and tri.min() >= 0 and tri.max() < n
        np.testing.assert_array_equal(tri[:, [0, 2, 1]], part.triangles)
        assert (_signed_area(base[:, :2], tri) > 0).all(), f"{part.name}: a triangle faces away from +z"
        # uvs (the atlas padded to powers of two scales them)
        uv = accessor(doc, buf, prim["attributes"]["TEXCOORD_0"]).astype(np.float64)
        Ha, Wa = scene.atlas.shape[:2]
        Hp, Wp = Image.open(io.BytesIO(png)).size[::-1]
        np.testing.assert_allclose(uv * [Wp / Wa, Hp / Ha], part.uvs, rtol=0, atol=1e-6)
    _check_skeleton(scene, doc, ppu)
    _check_camera(scene, doc, np.concatenate(all_z), ppu)
    _check_material(scene, doc, png)


def _check_skeleton(scene, doc, ppu):
    """Bone j is node ``P + j``: the hierarchy of the scene's bones, at their rest positions,
    never animated, each carrying its parts' nodes; the scene's roots are the root bones and
    the camera (no part is outside the skeleton)."""
    nodes, P = doc["nodes"], len(scene.parts)
    parents = _parents(doc)
    bone_nodes = [P + j for j in range(len(scene.bones))]
    for j, b in enumerate(scene.bones):
        node = bone_nodes[j]
        assert nodes[node]["name"].startswith(f"{b.name}_bone") and "mesh" not in nodes[node]
        assert parents.get(node) == (None if b.parent is None else bone_nodes[b.parent]), f"bone {b.name}: parent"
        world = _world_translation(doc, node, parents)
        assert world[2] == 0, f"bone {b.name}: z"
        np.testing.assert_allclose(_to_px(world[None], ppu)[0], b.position, atol=1e-6, err_msg=f"bone {b.name}")
        carried = sorted(c for c in nodes[node].get("children", []) if c < P)
        assert carried == [k for k, p in enumerate(scene.parts) if p.bone == j], f"bone {b.name}: its parts"
    (cam,) = [i for i, n in enumerate(nodes) if "camera" in n]
    roots = [bone_nodes[j] for j, b in enumerate(scene.bones) if b.parent is None]
    assert doc["scenes"][doc["scene"]]["nodes"] == roots + [cam]
    assert not any(ch["target"]["node"] in bone_nodes for a in doc["animations"] for ch in a["channels"])


def _check_animation(scene, doc, buf) -> np.ndarray:
    """The animation: per part node, the key weights (the scene's interpolation) and, where the
    draw order changes, its translation (STEP, z the part's layer), both at the key times plus
    a closing key one frame after the last that repeats it. Returns (P, K) every part node's z
    at every key."""
    P, K = len(scene.parts), scene.num_keys
    (anim,) = doc["animations"]
    paths = ["weights", "translation"] if scene.order_changes else ["weights"]
    assert sorted((ch["target"]["node"], ch["target"]["path"]) for ch in anim["channels"]) == sorted(
        (k, p) for k in range(P) for p in paths), "one weights (and translation where the order changes) per part"
    # the closing key: a frame after the last, K / fps for keys at k / fps (as every scene here)
    regular = np.allclose(scene.times, np.arange(K) / scene.fps, rtol=0, atol=1e-12)
    want_t = np.append(scene.times, K / scene.fps if regular else scene.times[-1] + 1.0 / scene.fps)
    z = np.array([[doc["nodes"][k].get("translation", [0.0] * 3)[2]] * K for k in range(P)], np.float64)
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        t = accessor(doc, buf, s["input"]).astype(np.float64)
        assert t.shape == (K + 1,), f"{len(t)} sampler times for {K} keys and the closing key"
        np.testing.assert_allclose(t, want_t, rtol=1e-6, atol=1e-7)
        assert (t <= want_t).all(), "a key time rounds up: a player at k / fps would show key k - 1"
        out = accessor(doc, buf, s["output"]).astype(np.float64)
        if ch["target"]["path"] == "weights":
            assert s["interpolation"] == {"step": "STEP", "linear": "LINEAR"}[scene.interpolation]
            np.testing.assert_array_equal(out.reshape(K + 1, K), np.eye(K)[list(range(K)) + [K - 1]])
        else:  # the draw order: only z moves, held from key to key
            assert s["interpolation"] == "STEP"
            assert out.shape == (K + 1, 3) and (out[:, :2] == 0).all()
            np.testing.assert_array_equal(out[K], out[K - 1], err_msg="the closing key repeats the last")
            z[ch["target"]["node"]] = out[:K, 2]
    assert anim["extras"]["keyNames"] == unique_names(scene.key_names, blender_suffix)
    return z


def _check_camera(scene, doc, z, ppu):
    (cam_node,) = [n for n in doc["nodes"] if "camera" in n]
    cam = doc["cameras"][cam_node["camera"]]
    assert cam["type"] == "orthographic" and "rotation" not in cam_node  # looks down -z
    o = cam["orthographic"]
    half = scene.canvas_extent / 2 / ppu
    assert o["xmag"] == pytest.approx(half, rel=1e-9) and o["ymag"] == pytest.approx(half, rel=1e-9)
    cx, cy, cz = cam_node["translation"]
    # the camera's view rectangle is the canvas square, corner for corner
    top_left = _to_px(np.array([[cx - o["xmag"], cy + o["ymag"], 0.0]]), ppu)[0]
    bottom_right = _to_px(np.array([[cx + o["xmag"], cy - o["ymag"], 0.0]]), ppu)[0]
    np.testing.assert_allclose(top_left, scene.canvas_origin, atol=1e-6)
    np.testing.assert_allclose(bottom_right, scene.canvas_origin + scene.canvas_extent, atol=1e-6)
    # every layer of every key between the near and far planes, in front of the camera
    assert cz - o["zfar"] < z.min() and z.max() < cz - o["znear"]


def _check_material(scene, doc, png):
    (mat,) = doc["materials"]
    assert mat["alphaMode"] == "BLEND" and mat["doubleSided"] is True
    assert "KHR_materials_unlit" in mat["extensions"]
    tex = doc["textures"][mat["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
    assert doc["samplers"][tex["sampler"]] == {"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071}
    assert doc["images"][tex["source"]]["mimeType"] == "image/png"
    im = np.asarray(Image.open(io.BytesIO(png)))
    Ha, Wa = scene.atlas.shape[:2]
    Hp, Wp = im.shape[:2]
    assert im.shape[2] == 4 and Hp & (Hp - 1) == 0 and Wp & (Wp - 1) == 0 and Hp >= Ha and Wp >= Wa
    np.testing.assert_array_equal(im[:Ha, :Wa], scene.atlas)  # straight alpha, untouched
    np.testing.assert_array_equal(im[Ha:, :Wa], np.broadcast_to(scene.atlas[-1:], (Hp - Ha, Wa, 4)))
    np.testing.assert_array_equal(im[:, Wa:], np.broadcast_to(im[:, Wa - 1:Wa], (Hp, Wp - Wa, 4)))


# ---------------------------------------------------------------------------------------------
# scenes
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module", params=RUNS)
def run_scenes(request):
    """A trained run's model and three scenes of it: three network poses of its frames held
    (step), the same keys blended (linear), and step keys whose draw order changes."""
    from neuralpuppet.pipeline import Pipeline

    pipe = Pipeline(request.getfixturevalue(request.param)["dir"])
    model = pipe.model
    rf = pipe.run_frames()
    pick = [0, len(rf.frameset.names) // 3, 2 * len(rf.frameset.names) // 3]
    with torch.no_grad():
        keys = model.network(rf.images[pick]).double().cpu().numpy()  # (3, V, 2) normalised
    names = [Path(rf.frameset.names[i]).stem for i in pick]
    P = len(model.puppet.part_names)
    order = np.tile(np.arange(P), (3, 1))
    order[1] = order[1][::-1]  # key 1: back to front reversed
    order[2, [0, P - 1]] = order[2, [P - 1, 0]]  # key 2: first and last swapped
    return {
        "name": request.param, "model": model, "keys": keys,
        "step": scene_from_model(model, keys, fps=12, interpolation="step", key_names=names, name="tiny"),
        "linear": scene_from_model(model, keys, fps=8, interpolation="linear", key_names=names, name="tiny"),
        "order": scene_from_model(model, keys, fps=12, interpolation="step", key_names=names, name="tiny",
                                  draw_order=order),
    }


def tiny_scene(num_keys: int = 2, part_names=("root_bone", "camera")) -> EngineScene:
    """A hand-made scene: two unit quads on a 5 x 3 atlas, part names that collide with the
    writer's bone and camera node names, repeated key names, non-integral pixel positions."""
    quad = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], np.float64)
    rest = np.concatenate([quad + [3.25, 4.5], quad + [9.0, 2.0]])  # (8, 2)
    tri = np.array([[0, 1, 2], [0, 2, 3]])  # counter-clockwise in y-down coordinates (positive area)
    uvs = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    parts = tuple(PartMesh(name=n, vertex_index=np.arange(4) + 4 * k, hull=4, triangles=tri, uvs=uvs, bone=k + 1)
                  for k, n in enumerate(part_names))
    bones = (Bone("root", None, np.zeros(2), None), Bone(part_names[0], 0, rest[:4].mean(0), 0),
             Bone(part_names[1], 1, rest[4], 1))
    rng = np.random.default_rng(0)
    atlas = rng.integers(0, 256, (3, 5, 4), dtype=np.uint8)
    keys = rest[None] + rng.normal(0, 2, (num_keys, 8, 2))
    order = np.tile([0, 1], (num_keys, 1))
    order[1::2] = [1, 0]
    return EngineScene(name="quads", parts=parts, bones=bones, atlas=atlas, rest=rest, keys=keys,
                       times=np.arange(num_keys) / 24.0, draw_order=order, interpolation="step",
                       key_names=("same",) * num_keys, canvas_origin=np.array([-2.0, -3.0]), canvas_extent=30.0,
                       fps=24.0, meta={"source": Path("/nowhere"), "k": np.int64(3)})


# ---------------------------------------------------------------------------------------------
# 1. our reader
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["step", "linear", "order"])
def test_glb_holds_the_scene(run_scenes, kind, tmp_path):
    scene = run_scenes[kind]
    written = write_gltf(scene, tmp_path / "puppet.glb")
    assert written == [tmp_path / "puppet.glb"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["puppet.glb"]  # no temporaries left
    doc, buf = read_glb(written[0])
    check_export(scene, doc, buf, image_bytes(doc, buf))
    (anim,) = doc["animations"]
    K, P = scene.num_keys, len(scene.parts)
    # the closing key: one frame after the last, K / fps rounded down to float32
    t = accessor(doc, buf, anim["samplers"][0]["input"])
    assert t.dtype == np.float32 and len(t) == K + 1 and t[-1] <= K / scene.fps
    assert np.nextafter(t[-1], np.float32(np.inf)) > K / scene.fps
    moves = {ch["target"]["node"]: anim["samplers"][ch["sampler"]] for ch in anim["channels"]
             if ch["target"]["path"] == "translation"}
    if kind == "order":  # the changed draw order is in the part nodes' translations, not the targets
        assert sorted(moves) == list(range(P))
        z1 = [accessor(doc, buf, moves[k]["output"])[1, 2] for k in range(P)]
        assert np.all(np.diff(z1) < 0), "key 1 reverses the draw order"
    else:
        assert not moves, "the draw order does not change: nothing to animate but the weights"


def test_gltf_with_bin_and_png(run_scenes, tmp_path):
    scene = run_scenes["linear"]
    out = tmp_path / "my puppet.gltf"
    written = write_gltf(scene, out, pixels_per_unit=250.0, z_step=0.01)
    assert written == [out, tmp_path / "my puppet.bin", tmp_path / "my puppet.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in written)
    doc, buf = read_gltf(out)
    assert doc["buffers"][0]["uri"] == "my%20puppet.bin" and doc["images"][0]["uri"] == "my%20puppet.png"
    check_export(scene, doc, buf, image_bytes(doc, buf, tmp_path), ppu=250.0, z_step=0.01)
    # the same content as the .glb, less the embedded image
    glb_doc, glb_buf = read_glb(write_gltf(scene, tmp_path / "same.glb", pixels_per_unit=250.0, z_step=0.01)[0])
    assert (tmp_path / "my puppet.png").read_bytes() == image_bytes(glb_doc, glb_buf)
    assert glb_buf[:len(buf)] == buf


def test_hand_made_scene(tmp_path):
    """Colliding node names and repeated key names are made unique; an odd atlas is padded."""
    scene = tiny_scene()
    doc, buf = read_glb(write_gltf(scene, tmp_path / "q.glb")[0])
    check_export(scene, doc, buf, image_bytes(doc, buf))
    names = [n["name"] for n in doc["nodes"]]
    assert names == ["root_bone", "camera", "root_bone.001", "root_bone_bone", "camera_bone", "camera.001"]
    # the skeleton root carries the first part's bone, which carries its part and the second bone
    assert doc["scenes"][0]["nodes"] == [2, 5]
    assert [n.get("children") for n in doc["nodes"]] == [None, None, [3], [0, 4], [1], None]
    assert doc["nodes"][1]["translation"] == [0.0, 0.0, Z_STEP]
    # key 1 swaps the two parts: the translations swap their layers
    anim = doc["animations"][0]
    z = {ch["target"]["node"]: accessor(doc, buf, anim["samplers"][ch["sampler"]]["output"])[:, 2]
         for ch in anim["channels"] if ch["target"]["path"] == "translation"}
    np.testing.assert_allclose(z[0], [0, Z_STEP, Z_STEP], atol=1e-9)
    np.testing.assert_allclose(z[1], [Z_STEP, 0, 0], atol=1e-9)
    # one key: held for a frame, no draw-order change, nothing but the weights
    one = tiny_scene(num_keys=1)
    doc1, buf1 = read_glb(write_gltf(one, tmp_path / "one.glb")[0])
    check_export(one, doc1, buf1, image_bytes(doc1, buf1))
    (anim1,) = doc1["animations"]
    assert [ch["target"]["path"] for ch in anim1["channels"]] == ["weights", "weights"]
    np.testing.assert_allclose(accessor(doc1, buf1, anim1["samplers"][0]["input"]), [0, 1 / 24], rtol=1e-7)
    assert doc["meshes"][0]["extras"]["targetNames"] == ["same", "same.001"]
    assert doc["scenes"][0]["extras"]["meta"] == {"source": "/nowhere", "k": 3}
    assert Image.open(io.BytesIO(image_bytes(doc, buf))).size == (8, 4)


def test_the_reader_catches_a_wrong_export(run_scenes):
    """Each check above can fail: wrong keys, winding, interpolation, camera, draw order, the
    parts' places in the skeleton, a skin, the closing key, the per-key draw order."""
    scene = run_scenes["step"]
    doc, buf, png = gltf_document(scene, pixels_per_unit=PPU)
    check_export(scene, doc, buf, png)  # the real export passes
    moved = scene.keys.copy()
    moved[1, scene.parts[3].vertex_index[0], 1] += 1e-3  # one vertex of one key, a thousandth of a pixel
    wrong_scenes = [dataclasses.replace(scene, keys=moved), dataclasses.replace(scene, interpolation="linear"),
                    dataclasses.replace(scene, canvas_extent=scene.canvas_extent * 1.01),
                    dataclasses.replace(scene, draw_order=scene.draw_order[:, ::-1].copy())]
    for wrong in wrong_scenes:
        with pytest.raises(AssertionError):
            check_export(wrong, doc, buf, png)
    flipped = bytearray(buf)  # part 0 written with image-space winding: faces away from the camera
    prim = doc["meshes"][0]["primitives"][0]
    tri = accessor(doc, buf, prim["indices"]).reshape(-1, 3)[:, [0, 2, 1]]
    view = doc["bufferViews"][doc["accessors"][prim["indices"]]["bufferView"]]
    flipped[view["byteOffset"]:view["byteOffset"] + view["byteLength"]] = tri.astype(np.uint16).tobytes()
    with pytest.raises(AssertionError):
        check_export(scene, doc, bytes(flipped), png)
    # the structure: each edit of the real file must fail the reader
    P, K = len(scene.parts), scene.num_keys
    bone_of_0 = P + scene.parts[0].bone

    def at_scene_root(d):  # part 0 taken off its bone, to the scene's root
        d["nodes"][bone_of_0]["children"].remove(0)
        d["scenes"][0]["nodes"].append(0)

    def front_part_at_the_back(d):  # the front part's node at layer 0
        d["nodes"][P - 1]["translation"] = [0.0, 0.0, 0.0]

    def bones_at_origin(d):  # every bone at the origin: the vertices would have to be absolute
        for j in range(len(scene.bones)):
            d["nodes"][P + j].pop("translation", None)

    def skinned(d):
        d["skins"] = [{"joints": list(range(P, P + len(scene.bones)))}]

    def no_closing_key(d):  # the times end at the last key
        anim = d["animations"][0]
        d["accessors"].append(dict(d["accessors"][anim["samplers"][0]["input"]], count=K))
        for s in anim["samplers"]:
            s["input"] = len(d["accessors"]) - 1

    for wrong in (at_scene_root, front_part_at_the_back, bones_at_origin, skinned, no_closing_key):
        d = json.loads(json.dumps(doc))
        wrong(d)
        with pytest.raises(AssertionError):
            check_export(scene, d, buf, png)
    # where the order changes: translations missing, or two parts' layers swapped
    order = run_scenes["order"]
    order_doc, order_buf, order_png = gltf_document(order, pixels_per_unit=PPU)
    check_export(order, order_doc, order_buf, order_png)

    def unmoved(d):
        anim = d["animations"][0]
        anim["channels"] = [ch for ch in anim["channels"] if ch["target"]["path"] != "translation"]

    def swapped(d):
        chans = [ch for ch in d["animations"][0]["channels"] if ch["target"]["path"] == "translation"]
        chans[0]["sampler"], chans[1]["sampler"] = chans[1]["sampler"], chans[0]["sampler"]

    for wrong in (unmoved, swapped):
        d = json.loads(json.dumps(order_doc))
        wrong(d)
        with pytest.raises(AssertionError):
            check_export(order, d, order_buf, order_png)
    with pytest.raises(AssertionError):
        check_export(scene, doc, buf, png, ppu=PPU * 1.0001)


def test_bad_input_is_one_line(tmp_path):
    scene = tiny_scene()
    for name in ("puppet.obj", "puppet", "puppet.glb.tmp"):
        with pytest.raises(InputError) as e:
            write_gltf(scene, tmp_path / name)
        assert "\n" not in str(e.value) and ".glb or .gltf" in str(e.value)
    for kw in ({"pixels_per_unit": 0.0}, {"pixels_per_unit": float("nan")}, {"z_step": -1.0}):
        with pytest.raises(InputError, match="positive number"):
            write_gltf(scene, tmp_path / "p.glb", **kw)
    assert list(tmp_path.iterdir()) == []
    assert write_gltf(scene, tmp_path / "UPPER.GLB") == [tmp_path / "UPPER.GLB"]


# ---------------------------------------------------------------------------------------------
# node tools
# ---------------------------------------------------------------------------------------------
def _need(what: str, missing: list[str]) -> None:
    if missing:
        msg = f"{what} needs {', '.join(missing)}"
        if os.environ.get("NEURALPUPPET_REQUIRE_BROWSER"):
            pytest.fail(msg)
        pytest.skip(msg)


def _need_node_modules(*packages: str) -> None:
    missing = [] if shutil.which("node") else ["node (apt-get install nodejs npm)"]
    if any(not (JS_DIR / "node_modules" / p / "package.json").exists() for p in packages):
        missing.append(f"the npm packages {', '.join(packages)} (make js, i.e. npm ci --prefix tests/js)")
    _need("the glTF validator test", missing)


def validate(path: Path) -> dict:
    """The Khronos validator's report on ``path``."""
    r = subprocess.run(["node", str(JS_DIR / "validate_gltf.mjs"), str(path)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, f"validator did not run: {r.stderr.strip()}"
    return json.loads(r.stdout)


# ---------------------------------------------------------------------------------------------
# 2. the Khronos validator
# ---------------------------------------------------------------------------------------------
def test_khronos_validator_finds_nothing(run_scenes, tmp_path):
    _need_node_modules("gltf-validator")
    files = [write_gltf(run_scenes["step"], tmp_path / "step.glb")[0],
             write_gltf(run_scenes["order"], tmp_path / "order.glb")[0],
             write_gltf(run_scenes["linear"], tmp_path / "linear.gltf")[0],
             write_gltf(tiny_scene(), tmp_path / "quads.glb")[0],
             write_gltf(tiny_scene(num_keys=1), tmp_path / "one_key.glb")[0]]
    out = ARTIFACTS / "engines"
    out.mkdir(parents=True, exist_ok=True)
    reports = {p.name: validate(p) for p in files}
    (out / f"gltf_validator_{run_scenes['name']}.json").write_text(json.dumps(reports, indent=1))
    for name, rep in reports.items():
        issues = rep["issues"]
        found = [f"{m['code']} at {m.get('pointer')}: {m['message']}" for m in issues["messages"]]
        assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, f"{name}: {found}"
        assert issues["numInfos"] == 0 and issues["numHints"] == 0, f"{name}: {found}"
        assert rep["info"]["hasMorphTargets"] and rep["info"]["animationCount"] == 1
        assert not rep["info"]["hasSkins"], f"{name}: a skin"
    # and it does look: a file with a wrong POSITION bound is an error
    doc, buf, png = gltf_document(tiny_scene())
    doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["max"][0] += 1.0
    doc["buffers"][0]["uri"] = "bad.bin"
    doc["images"][0]["uri"] = "bad.png"
    (tmp_path / "bad.bin").write_bytes(buf)
    (tmp_path / "bad.png").write_bytes(png)
    (tmp_path / "bad.gltf").write_text(json.dumps(doc))
    assert validate(tmp_path / "bad.gltf")["issues"]["numErrors"] >= 1


# ---------------------------------------------------------------------------------------------
# 3. three.js in headless Chromium
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def three_page():
    """Headless Chromium with software WebGL (SwiftShader), on a page that renders a .glb with
    three.js (tests/js/render_gltf.html), served with three's modules from 127.0.0.1.

    Yields ``render(glb_path, poses) -> dict`` (see the page)."""
    from neuralpuppet.serve.headless import CHROMIUM_FLAGS, chromium_paths

    exe, driver_exe = chromium_paths()
    missing = [] if exe and driver_exe else ["chromium and chromedriver (apt-get install chromium chromium-driver)"]
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        missing.append("selenium (pip install -e .[test])")
    if not (JS_DIR / "node_modules" / "three" / "package.json").exists():
        missing.append("the npm package three (make js, i.e. npm ci --prefix tests/js)")
    _need("the three.js render test", missing)
    models: dict[str, Path] = {}

    class Handler(SimpleHTTPRequestHandler):
        def translate_path(self, path):
            p = urlparse(path).path
            if p.startswith("/model/"):
                return str(models.get(p[len("/model/"):], "/nonexistent"))
            return super().translate_path(path)

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Handler, directory=str(JS_DIR)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    opts = webdriver.ChromeOptions()
    opts.binary_location = exe
    # headless Chromium has no GPU here: WebGL runs on SwiftShader (software), which Chromium
    # only offers to pages when told that it may
    for a in CHROMIUM_FLAGS + ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--window-size=400,400"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(driver_exe), options=opts)
    d.set_script_timeout(60)
    d.get(f"http://127.0.0.1:{server.server_address[1]}/render_gltf.html")
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(d, 30).until(lambda drv: drv.execute_script("return !!window.pageReady"))

    def render(path: Path, poses: list[dict]) -> dict:
        models[path.name] = path
        r = d.execute_async_script(
            "const done = arguments[arguments.length - 1];"
            "window.renderGltf(arguments[0], arguments[1], arguments[2])"
            ".then(done, (e) => done({error: String(e && e.stack || e)}));", f"/model/{path.name}", RENDER_SIZE, poses)
        assert "error" not in r, r.get("error")
        # three.js took the file without a word (its loader warns about what it skips or doubts);
        # SwiftShader's own performance notes on readPixels are no concern of the file's
        said = [e["message"] for e in d.get_log("browser")
                if e["level"] in ("WARNING", "SEVERE") and "GL Driver Message" not in e["message"]]
        assert not said, f"the browser console: {said}"
        assert not any(r["skinned"]), "three.js made a skinned mesh: the export has no skin"
        for p in r["poses"]:
            p["rgba"] = np.frombuffer(base64.b64decode(p.pop("pixels")), np.uint8).reshape(RENDER_SIZE, RENDER_SIZE, 4)
        return r

    yield render
    d.quit()
    server.shutdown()
    thread.join(5)


def project_renders(model, v: torch.Tensor, order=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The project's renderer at (1, V, 2) normalised vertices, background None: (H, W, 4)
    premultiplied, as one surface per pixel (``model.renderer``, which draws the parts in index
    order) and as its parts rendered one by one and put over each other back to front in
    ``order`` (part indices; default the index order), what a layered player does; and (H, W)
    True where two or more parts cover a pixel."""
    from neuralpuppet.render.renderer import render

    R = model.renderer
    v = v.float()
    P = len(model.puppet.part_names)
    order = range(P) if order is None else [int(k) for k in order]
    with torch.no_grad():
        direct = R(v, RENDER_SIZE, background=None).rgba[0]
        layered, covered = torch.zeros(4, RENDER_SIZE, RENDER_SIZE), 0
        for k in order:
            sel = R.face_layer == k
            o = render(v, R.faces[sel], R.uvs, R.face_layer[sel], R.atlas, RENDER_SIZE, background=None)
            layered = o.rgba[0] + (1 - o.rgba[0, 3:]) * layered
            covered = covered + o.fragments.mask[0].long()
    hwc = lambda t: t.permute(1, 2, 0).double().numpy()  # noqa: E731
    return hwc(direct), hwc(layered), (covered > 1).numpy()


def _over_white(premultiplied: np.ndarray) -> np.ndarray:
    return premultiplied[..., :3] + (1.0 - premultiplied[..., 3:])


def test_three_js_renders_like_the_project(run_scenes, three_page, tmp_path):
    """three.js draws the .glb as the project's renderer draws the same poses.

    Colour management: the project blends the atlas's sRGB-encoded bytes as plain numbers, so
    the page turns every conversion off (``THREE.ColorManagement.enabled = false``, the atlas
    texture ``NoColorSpace``, ``renderer.outputColorSpace = LinearSRGBColorSpace``, no tone
    mapping): three.js would otherwise decode the texture to linear, blend there and encode
    again, which lightens every semi-transparent edge. The canvas is premultiplied (three's
    default) and is read with ``gl.readPixels`` (``preserveDrawingBuffer``), which gives the
    premultiplied framebuffer as it is, as the project's ``background=None`` output; both are
    then put over white.

    Where parts overlap, the project's renderer shows one surface per pixel (a front part's
    semi-transparent edge texels let the background through, not the part behind), while a
    player blends the layers. So the bound holds for (a) the project's parts rendered one by one
    and put over each other in the key's draw order, everywhere in the character's box, and (b)
    ``model.renderer`` itself away from overlaps (2 px margin). Its MAD over the whole box is
    reported too.

    The draw order: three.js sorts transparent objects by their world position, which is the
    part node's (its bone's, at its layer's z). The "order" scene reverses the order at key 1
    and swaps the first and last part at key 2; there three.js must show the key's layering:
    where the key's and the rest order's references differ, it matches the key's.
    """
    from scipy.ndimage import binary_dilation

    model, keys = run_scenes["model"], torch.as_tensor(run_scenes["keys"])
    step, linear, order = run_scenes["step"], run_scenes["linear"], run_scenes["order"]
    P, K = len(step.parts), step.num_keys
    rest = model.network.decoder.rest.detach()[None]
    # (kind, pose, vertices, the weights three.js must read, the key whose draw order applies)
    cases = [("step", {"rest": True}, rest, None, None),
             ("step", {"time": float(step.times[0])}, keys[0:1], [1, 0, 0], 0),
             ("step", {"time": float(step.times[2])}, keys[2:3], [0, 0, 1], 2),
             ("step", {"time": float(step.times[:2].mean())}, keys[0:1], [1, 0, 0], 0),
             ("step", {"time": float(step.times[2] + 0.5 / step.fps)}, keys[2:3], [0, 0, 1], 2),  # the closing key's frame
             ("linear", {"time": float(linear.times[:2].mean())}, keys[0:2].mean(0, keepdim=True), [.5, .5, 0], 0),
             ("order", {"time": float(order.times[0])}, keys[0:1], [1, 0, 0], 0),
             ("order", {"time": float(order.times[1])}, keys[1:2], [0, 1, 0], 1),
             ("order", {"time": float(order.times[2])}, keys[2:3], [0, 0, 1], 2)]
    results = {}
    for kind in ("step", "linear", "order"):
        scene = run_scenes[kind]
        path = write_gltf(scene, tmp_path / f"{kind}.glb")[0]
        got = three_page(path, [c[1] for c in cases if c[0] == kind])
        # three's meshes: one per part, each under its bone's node, morph targets named after the keys
        assert sorted(got["names"]) == sorted(p.name for p in scene.parts)
        bone_of = {p.name: scene.bones[p.bone].name + "_bone" for p in scene.parts}
        assert got["parents"] == [bone_of[n] for n in got["names"]], "three.js: a part is not under its bone"
        assert all(t == list(scene.key_names) for t in got["targets"])
        # the clip runs to the closing key, one frame after the last
        assert got["duration"] == pytest.approx(K / scene.fps, rel=1e-6)
        results[kind] = iter(got["poses"])
    out = ARTIFACTS / "engines"
    out.mkdir(parents=True, exist_ok=True)
    report, failures = {}, []
    for kind, pose, v, expect_weights, key in cases:
        scene = run_scenes[kind]
        got = next(results[kind])
        label = f"{run_scenes['name']}_{kind}_" + ("rest" if "rest" in pose else f"t{pose['time']:.4f}")
        if expect_weights is not None:  # three.js's own reading of the animation
            for part_weights in got["weights"].values():
                np.testing.assert_allclose(part_weights, expect_weights, atol=1e-6, err_msg=label)
        # and of the draw order: every part's origin at its layer's z (the rest pose: rest order)
        for k, p in enumerate(scene.parts):
            assert got["z"][p.name] == pytest.approx(scene.layer(k, key) * Z_STEP, abs=1e-7), f"{label}: {p.name}'s z"
        key_order = np.arange(P) if key is None else scene.draw_order[key]
        three = got["rgba"].astype(np.float64) / 255.0
        direct, layered, overlap = project_renders(model, v, key_order)
        tw, dw, lw = _over_white(three), _over_white(direct), _over_white(layered)
        ys, xs = np.nonzero((three[..., 3] > 0) | (direct[..., 3] > 0))
        box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
        assert three[..., 3][box].mean() > 0.3, f"{label}: three.js drew (almost) nothing"
        away = ~binary_dilation(overlap, iterations=2)[box]
        mad = {"layered": (np.abs(tw - lw)[box].mean((0, 1)) * 255).round(3).tolist(),
               "direct_away_from_overlaps": (np.abs(tw - dw)[box][away].mean(0) * 255).round(3).tolist(),
               "direct_whole_box": (np.abs(tw - dw)[box].mean((0, 1)) * 255).round(3).tolist(),
               "box": [int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1]}
        rows = [np.concatenate([tw, ref, np.clip(np.abs(tw - ref) * 8, 0, 1)], 1) for ref in (dw, lw)]
        if not (key_order == np.arange(P)).all():
            # where the key's layering and the rest order's differ, three.js shows the key's
            _, rest_layered, _ = project_renders(model, v)
            rw = _over_white(rest_layered)
            differ = np.abs(lw - rw).max(-1) > 0.1
            mad["order_differs_px"] = int(differ.sum())  # 0 where the swapped parts do not overlap
            if key == 1 and differ.sum() < 10:
                failures.append(f"{label}: reversing the order changes {differ.sum()} px: the case tests nothing")
            if differ.any():
                mad["layered_where_orders_differ"] = (np.abs(tw - lw)[differ].mean(0) * 255).round(3).tolist()
                mad["rest_order_where_orders_differ"] = (np.abs(tw - rw)[differ].mean(0) * 255).round(3).tolist()
                if max(mad["layered_where_orders_differ"]) > min(mad["rest_order_where_orders_differ"]) / 4:
                    failures.append(f"{label}: three.js does not show the key's draw order: {mad}")
            rows.append(np.concatenate([tw, rw, np.clip(np.abs(tw - rw) * 8, 0, 1)], 1))
        report[label] = mad
        for k in ("layered", "direct_away_from_overlaps"):
            if max(mad[k]) > 2.0:
                failures.append(f"{label}: {k} MAD {mad[k]} / 255 > 2")
        Image.fromarray((np.concatenate(rows, 0) * 255 + 0.5).astype(np.uint8)).save(out / f"gltf_three_{label}.png")
    (out / f"gltf_three_mad_{run_scenes['name']}.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))
    assert not failures, failures
