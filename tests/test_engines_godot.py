"""The Godot 4 writer (neuralpuppet.apps.engines.godot): the .tscn read back with the project's
own reader and compared with the scene, node by node and key by key.

No Godot 4 binary can be installed from Debian (bookworm ships godot3 3.2.3, which reads no
format=3 scene) or PyPI, so nothing here runs Godot itself; PyPI's godot-parser (0.1.7) reads
Godot 3 scenes but not the ``&"..."`` StringName literals Godot 4 writes, hence the own reader.
"""

import re

import numpy as np
import pytest

from neuralpuppet.apps.engines.godot import (
    Call,
    StringName,
    node_name,
    node_path,
    parse_tscn,
    read_godot,
    write_godot,
)
from neuralpuppet.apps.engines.scene import Bone, EngineScene, PartMesh
from engine_scenes import run_model, scenes  # noqa: F401 (fixtures)
from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import read_image



# ---------------------------------------------------------------------------------------------
# scenes
# ---------------------------------------------------------------------------------------------
def small_scene(part_names=("body", "arm"), K: int = 2) -> EngineScene:
    """A hand-made scene: one quad (4 hull vertices + a centre) per part, bones chained."""
    parts, bones, rest = [], [Bone("root", None, np.zeros(2), None)], []
    quad = np.array([[0, 0], [0, 4], [4, 4], [4, 0], [2, 2]], np.float64)
    tris = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    for k, n in enumerate(part_names):
        parts.append(PartMesh(n, np.arange(5 * k, 5 * k + 5), 4, tris, (quad + [4 * k, 0]) / 16.0, k + 1))
        bones.append(Bone(n, k if k else 0, quad[4] + [10 + 5 * k, 20], k))
        rest.append(quad + [10 + 5 * k, 20])
    rest = np.concatenate(rest)
    P = len(part_names)
    return EngineScene(name="small", parts=tuple(parts), bones=tuple(bones), atlas=np.zeros((16, 16, 4), np.uint8),
                       rest=rest, keys=np.stack([rest + 0.5 * k for k in range(K)]), times=np.arange(K) / 8.0,
                       draw_order=np.tile(np.arange(P), (K, 1)), interpolation="step",
                       key_names=tuple(f"k{k}" for k in range(K)), canvas_origin=np.zeros(2), canvas_extent=64.0,
                       fps=8.0)


# ---------------------------------------------------------------------------------------------
# the check: what the scene file holds against the scene, field by field
# ---------------------------------------------------------------------------------------------
def _ref(v, kind: str):
    assert isinstance(v, Call) and v.name == kind and len(v.args) == 1, v
    return v.args[0]


def _tracks(anim: dict) -> list[dict]:
    out = {}
    for key, value in anim.items():
        m = re.fullmatch(r"tracks/(\d+)/(\w+)", key)
        if m:
            out.setdefault(int(m.group(1)), {})[m.group(2)] = value
    return [out[i] for i in sorted(out)]


def mismatches(scene, g, tol: float = 1e-3) -> list[str]:
    """Every way the read-back scene ``g`` (:class:`GodotText`) differs from ``scene`` (empty: none)."""
    bad = []
    H, W = scene.atlas.shape[:2]
    K, P = scene.num_keys, len(scene.parts)
    if g.header.get("format") != 3:
        bad.append(f"format {g.header.get('format')}")
    if g.header.get("load_steps") != 1 + len(g.ext_resources) + len(g.sub_resources):
        bad.append("load_steps does not count the resources")
    paths = {node_path(n): n for n in g.nodes}
    root = g.nodes[0]
    if root.attrs.get("parent") is not None or root.attrs.get("type") != "Node2D":
        bad.append("the first node is not a root Node2D")
    textures = [i for i, r in g.ext_resources.items() if r.attrs.get("type") == "Texture2D"]
    if len(textures) != 1:
        return bad + [f"{len(textures)} Texture2D resources"]
    # bones, in the scene's order, positions relative to their parents
    bones = [n for n in g.nodes if n.attrs.get("type") == "Bone2D"]
    if len(bones) != len(scene.bones) or paths.get("Skeleton2D", root).attrs.get("type") != "Skeleton2D":
        return bad + [f"{len(bones)} Bone2D nodes under a Skeleton2D, expected {len(scene.bones)}"]
    world, bone_path = {}, []
    for b, n in zip(scene.bones, bones):
        p = node_path(n)
        pos = n.props.get("position", Call("Vector2", (0, 0))).array()
        rest = n.props["rest"].array()
        if not np.allclose(rest[:4], [1, 0, 0, 1]) or not np.allclose(rest[4:], pos):
            bad.append(f"bone {p}: rest {rest} is not its position")
        world[p] = world.get(n.attrs["parent"], np.zeros(2)) + pos
        if np.abs(world[p] - b.position).max() > tol:
            bad.append(f"bone {p} at {world[p]}, expected {b.position}")
        expected_parent = "Skeleton2D" if b.parent is None else bone_path[b.parent]
        if n.attrs["parent"] != expected_parent:
            bad.append(f"bone {p}: parent {n.attrs['parent']}, expected {expected_parent}")
        bone_path.append(p)
    # parts, in the rest draw order
    polys = [n for n in g.nodes if n.attrs.get("type") == "Polygon2D"]
    if [n.attrs["name"] for n in polys] != [node_name(p.name) for p in scene.parts]:
        return bad + [f"Polygon2D nodes {[n.attrs['name'] for n in polys]} are not the parts in rest order"]
    for k, (part, n) in enumerate(zip(scene.parts, polys)):
        name, pr, m = part.name, n.props, len(part.vertex_index)
        if _ref(pr.get("texture"), "ExtResource") != textures[0]:
            bad.append(f"{name}: not textured with the atlas")
        if np.abs(pr["polygon"].array(2) - scene.part_vertices(k)).max() > tol:
            bad.append(f"{name}: polygon is not the rest pose")
        uv = pr["uv"].array(2) / [W, H]
        if uv.shape != (m, 2) or uv.min() < 0 or uv.max() > 1 or np.abs(uv - part.uvs).max() > 1e-4:
            bad.append(f"{name}: uv differs from the atlas uvs or leaves the texture")
        tris = [t.array() for t in pr["polygons"]]
        tris = np.asarray(tris) if all(len(t) == 3 for t in tris) else np.zeros((0, 3))
        if tris.shape != part.triangles.shape or tris.min() < 0 or tris.max() >= m or (tris != part.triangles).any():
            bad.append(f"{name}: polygons differ from the triangles or index past {m} vertices")
        if pr.get("internal_vertex_count", 0) != m - part.hull:
            bad.append(f"{name}: internal_vertex_count {pr.get('internal_vertex_count')}, expected {m - part.hull}")
        if pr.get("z_index", 0) != k:
            bad.append(f"{name}: z_index {pr.get('z_index')}, expected {k}")
        skel = _ref(pr.get("skeleton"), "NodePath")
        if skel != "../../Skeleton2D":
            bad.append(f"{name}: skeleton {skel}")
        bone_ref, weights = pr.get("bones", [None, None])
        skinned = f"Skeleton2D/{_ref(bone_ref, 'NodePath')}" == bone_path[part.bone]
        if not skinned or not np.array_equal(weights.array(), np.ones(m)):
            bad.append(f"{name}: not skinned to its bone with weight 1")
    # the animation
    player = paths.get("AnimationPlayer")
    try:
        lib = g.sub_resources[_ref(player.props["libraries"][""], "SubResource")]
        anim_id = _ref(lib.props["_data"]["animation"], "SubResource")
        anim = g.sub_resources[anim_id].props
    except (AttributeError, KeyError, AssertionError) as exc:
        return bad + [f"no AnimationPlayer -> library -> animation ({exc})"]
    if abs(anim.get("length", 0) - K / scene.fps) > 1e-6 or anim.get("loop_mode") != 1:
        bad.append(f"length {anim.get('length')} / loop_mode {anim.get('loop_mode')}")
    step = scene.interpolation == "step"
    z = np.tile(np.arange(P), (K, 1))  # (K, P) z_index of each part at each key
    seen = set()
    part_of = {f"Parts/{node_name(p.name)}": k for k, p in enumerate(scene.parts)}
    for i, t in enumerate(_tracks(anim)):
        target, _, prop = _ref(t.get("path"), "NodePath").partition(":")
        keys = t.get("keys", {})
        k = part_of.get(target)
        if t.get("type") != "value" or k is None or target not in paths or prop not in ("polygon", "z_index"):
            bad.append(f"track {i}: {t.get('type')} on {target}:{prop} is not a part's polygon or z_index")
            continue
        times = keys.get("times", Call("PackedFloat32Array", ())).array()
        if times.shape != (K,) or np.abs(times - scene.times).max() > 1e-6 or len(keys.get("transitions").args) != K:
            bad.append(f"track {i}: times {times}, expected {scene.times}")
            continue
        if prop == "polygon":
            seen.add(k)
            if (t.get("interp"), keys.get("update")) != ((0, 1) if step else (1, 0)):
                bad.append(f"track {i}: interp {t.get('interp')} update {keys.get('update')} for {scene.interpolation}")
            for key, v in enumerate(keys["values"]):
                err = np.abs(v.array(2) - scene.part_vertices(k, key)).max()
                if err > tol:
                    bad.append(f"track {i} ({scene.parts[k].name}) key {key}: polygon off by {err:.4g} px")
        else:
            if (t.get("interp"), keys.get("update")) != (0, 1):
                bad.append(f"track {i}: a z_index track that is not discrete")
            z[:, k] = keys["values"]
    if seen != set(range(P)):
        bad.append(f"parts without a polygon track: {sorted(set(range(P)) - seen)}")
    for key in range(K):
        order = sorted(range(P), key=lambda k: (z[key, k], k))  # z, then tree order
        if order != scene.draw_order[key].tolist():
            bad.append(f"key {key}: draw order {order} != {scene.draw_order[key].tolist()}")
    return bad


# ---------------------------------------------------------------------------------------------
# tests
# ---------------------------------------------------------------------------------------------
def test_files(scenes, tmp_path):
    scene = scenes["step"]
    paths = write_godot(scene, tmp_path / "out", name="hero")
    assert [p.name for p in paths] == ["hero.tscn", "hero.png"]
    assert np.array_equal(read_image(paths[1]), scene.atlas)
    g = read_godot(paths[0])
    (tex,) = g.ext_resources.values()
    assert tex.attrs["path"] == "hero.png"  # relative: resolved against the scene's folder
    assert g.nodes[0].attrs == {"name": "hero", "type": "Node2D"}
    player = g.node("AnimationPlayer")
    assert isinstance(player.props["autoplay"], StringName) and player.props["autoplay"] == "animation"
    assert not list((tmp_path / "out").glob(".*"))  # no temporaries left


@pytest.mark.parametrize("kind", ["step", "linear"])
def test_read_back_matches_scene(scenes, tmp_path, kind):
    scene = scenes[kind]
    (path, _) = write_godot(scene, tmp_path)
    g = read_godot(path)
    assert mismatches(scene, g) == []
    z_tracks = [t for t in _tracks(g.sub_resources["Animation_1"].props) if t["path"].args[0].endswith(":z_index")]
    if scene.order_changes:
        layers = np.array([[scene.layer(k, key) for k in range(len(scene.parts))] for key in range(scene.num_keys)])
        assert len(z_tracks) == int((layers != np.arange(len(scene.parts))).any(0).sum())  # only parts that move
    else:
        assert z_tracks == []


def test_check_catches_corruption(scenes, tmp_path):
    scene = scenes["step"]
    (path, _) = write_godot(scene, tmp_path)
    good = path.read_text()
    assert mismatches(scene, parse_tscn(good)) == []

    def nudge(m):
        return f"{m.group(1)}{float(m.group(2)) + 0.01!r}"

    edits = {
        "key vertex": lambda s: re.sub(r'("values": \[PackedVector2Array\()([-\d.e]+)', nudge, s, count=1),
        "rest vertex": lambda s: re.sub(r"(\npolygon = PackedVector2Array\()([-\d.e]+)", nudge, s, count=1),
        "interp": lambda s: s.replace("tracks/0/interp = 0", "tracks/0/interp = 1", 1),
        "z track": lambda s: s.replace(':z_index")', ':visible")', 1),
        "hull": lambda s: re.sub(r"internal_vertex_count = (\d+)", lambda m: f"internal_vertex_count = {int(m.group(1)) + 1}",
                                 s, count=1),
        "triangle": lambda s: s.replace("polygons = [PackedInt32Array(", "polygons = [PackedInt32Array(9999, ", 1),
        "uv": lambda s: re.sub(r"(\nuv = PackedVector2Array\()([-\d.e]+)", lambda m: f"{m.group(1)}1e6", s, count=1),
        "bone": lambda s: re.sub(r'(parent="Skeleton2D/root"\]\nposition = Vector2\()([-\d.e]+)', nudge, s, count=1),
        "time": lambda s: s.replace('"times": PackedFloat32Array(0, ', '"times": PackedFloat32Array(0.001, ', 1),
        "length": lambda s: re.sub(r"\nlength = [\d.e-]+", "\nlength = 1e3", s, count=1),
    }
    for what, edit in edits.items():
        text = edit(good)
        assert text != good, what
        assert mismatches(scene, parse_tscn(text)), f"{what} went unnoticed"


def test_reader_values():
    g = parse_tscn('[gd_scene load_steps=1 format=3]\n\n[node name="a \\"b\\"" type="Node2D"]\n'
                   'x = {\n"k": [1, -2.5, 3e-05, &"s", null, true, inf_neg],\n&"n": NodePath("p:q")\n}\n'
                   'y = Transform2D(1, 0, 0, 1, -3, 4)\nmetadata/z = PackedVector2Array()\n')
    n = g.nodes[0]
    assert n.attrs["name"] == 'a "b"'
    k = n.props["x"]["k"]
    assert k[:3] == [1, -2.5, 3e-05] and isinstance(k[3], StringName)
    assert k[4:6] == [None, True] and k[6] == float("-inf")
    assert n.props["x"]["n"] == Call("NodePath", ("p:q",))
    assert n.props["y"].array().tolist() == [1, 0, 0, 1, -3, 4]
    assert n.props["metadata/z"].array(2).shape == (0, 2)
    for text in ("[gd_scene format=3]\nx = $", "[gd_scene format=3]\nx = (1", "x = 1\n", "[node name=\"a\"]\n"):
        with pytest.raises(InputError):
            parse_tscn(text)


def test_names_are_godot_node_names(tmp_path):
    scene = small_scene(("arm.l", "arm:l"))
    (path, _) = write_godot(scene, tmp_path, name="my.hero")
    g = read_godot(path)
    assert [n.attrs["name"] for n in g.nodes if n.attrs["type"] == "Polygon2D"] == ["arm_l", "arm_l_2"]
    assert g.nodes[0].attrs["name"] == "my_hero"
    assert path.name == "my.hero.tscn"
    assert node_name('a/b"c%d@e') == "a_b_c_d_e"


def test_one_key(tmp_path):
    scene = small_scene(K=1)
    (path, _) = write_godot(scene, tmp_path)
    g = read_godot(path)
    assert mismatches(scene, g) == []
    assert g.sub_resources["Animation_1"].props["length"] == pytest.approx(1 / 8)


def test_too_many_parts(tmp_path):
    P = 4098  # z_index 0 .. 4097: one past Godot's CANVAS_ITEM_Z_MAX
    tri = np.array([[0, 1, 2]])
    parts = tuple(PartMesh(f"p{k}", np.arange(3 * k, 3 * k + 3), 3, tri, np.zeros((3, 2)), 0) for k in range(P))
    rest = np.zeros((3 * P, 2))
    scene = EngineScene(name="many", parts=parts, bones=(Bone("root", None, np.zeros(2), None),),
                        atlas=np.zeros((2, 2, 4), np.uint8), rest=rest, keys=rest[None], times=np.zeros(1),
                        draw_order=np.arange(P)[None], interpolation="step", key_names=("a",),
                        canvas_origin=np.zeros(2), canvas_extent=1.0, fps=1.0)
    with pytest.raises(InputError, match="at most 4097"):
        write_godot(scene, tmp_path)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("name", ["", "a/b", "..", "x\\y"])
def test_bad_name(tmp_path, name):
    with pytest.raises(InputError, match="plain file name"):
        write_godot(small_scene(), tmp_path, name=name)


def test_bad_folder(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        write_godot(small_scene(), tmp_path / "file")
    with pytest.raises(InputError, match="cannot create the output folder"):
        write_godot(small_scene(), tmp_path / "file" / "sub")
    with pytest.raises(InputError, match="file not found"):
        read_godot(tmp_path / "missing.tscn")
