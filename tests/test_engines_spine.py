"""The Spine 4.2 writer (neuralpuppet.apps.engines.spine): files, a read-back that rebuilds every
key's world vertices as a runtime does, and the official runtime when the user has it.

The official runtime (@esotericsoftware/spine-core 4.2.x) is never a dependency of this project:
its licence binds whoever uses it to a Spine licence. ``test_official_runtime`` runs
tests/js/spine_world.mjs against an install the user made themselves and skips otherwise.
"""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from neuralpuppet.apps.engines.scene import Bone, EngineScene, PartMesh, unique_names
from neuralpuppet.apps.engines.spine import (
    _apply_offsets,
    draw_order_keys,
    read_atlas,
    read_spine,
    write_spine,
)
from engine_scenes import run_model, scenes  # noqa: F401 (fixtures)
from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import read_image

SPINE_JS = Path(__file__).parent / "js" / "spine_world.mjs"
FLIP = np.array([1.0, -1.0])


# ---------------------------------------------------------------------------------------------
# scenes
# ---------------------------------------------------------------------------------------------
def small_scene(part_names=("body", "arm"), K: int = 2, order=None) -> EngineScene:
    """A hand-made scene: one quad (4 hull vertices + a centre) per part, bones chained."""
    parts, bones, rest = [], [Bone("root", None, np.zeros(2), None)], []
    quad = np.array([[0, 0], [0, 4], [4, 4], [4, 0], [2, 2]], np.float64)  # hull CCW in y-down pixels
    tris = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    for k, n in enumerate(part_names):
        v = quad + [10 + 5 * k, 20]
        parts.append(PartMesh(n, np.arange(5 * k, 5 * k + 5), 4, tris, (quad + [4 * k, 0]) / 16.0, k + 1))
        bones.append(Bone(n, k if k else 0, v[4].copy(), k))
        rest.append(v)
    rest = np.concatenate(rest)
    keys = np.stack([rest + 0.5 * k for k in range(K)])
    P = len(part_names)
    order = np.tile(np.arange(P), (K, 1)) if order is None else np.asarray(order)
    return EngineScene(name="small", parts=tuple(parts), bones=tuple(bones), atlas=np.zeros((16, 16, 4), np.uint8),
                       rest=rest, keys=keys, times=np.arange(K) / 8.0, draw_order=order, interpolation="step",
                       key_names=tuple(f"k{k}" for k in range(K)), canvas_origin=np.zeros(2), canvas_extent=64.0,
                       fps=8.0)


# ---------------------------------------------------------------------------------------------
# the check: what the files hold against the scene, field by field
# ---------------------------------------------------------------------------------------------
def mismatches(scene, sk, tol: float = 1e-3) -> list[str]:
    """Every way the read-back :class:`SpineSkeleton` ``sk`` differs from ``scene`` (empty: none)."""
    bad = []
    K = scene.num_keys
    names = [p.name for p in scene.parts]
    if list(sk.slots) != names:
        bad.append(f"slots {list(sk.slots)} != parts {names}")
        return bad
    if not sk.version.startswith("4.2."):
        bad.append(f"version {sk.version}")
    for b, (bone, A) in zip(scene.bones, sk.bones.items()):
        if np.abs(A[:, 2] - b.position * FLIP).max() > tol:
            bad.append(f"bone {bone} at {A[:, 2]}, expected {b.position * FLIP}")
    closing = np.append(scene.times, K / scene.fps)
    for p, part in enumerate(scene.parts):
        m = sk.meshes.get(part.name)
        if m is None:
            bad.append(f"{part.name}: no mesh")
            continue
        n = len(part.vertex_index)
        if m.hull != part.hull:
            bad.append(f"{part.name}: hull {m.hull} != {part.hull}")
        if m.uvs.shape != (n, 2) or m.uvs.min() < 0 or m.uvs.max() > 1 or np.abs(m.uvs - part.uvs).max() > 1e-6:
            bad.append(f"{part.name}: uvs differ or leave [0, 1]")
        if m.triangles.min() < 0 or m.triangles.max() >= n or not np.array_equal(m.triangles, part.triangles):
            bad.append(f"{part.name}: triangles differ or index past {n} vertices")
        if np.abs(m.setup * FLIP - scene.part_vertices(p)).max() > tol:
            bad.append(f"{part.name}: setup vertices differ from the rest pose")
        d = sk.deform.get(part.name)
        if d is None or len(d.times) != K + 1 or np.abs(d.times - closing).max() > 1e-6:
            bad.append(f"{part.name}: deform keys at {None if d is None else d.times}, expected {closing}")
            continue
        for k in range(K):
            err = np.abs(d.world[k] * FLIP - scene.part_vertices(p, k)).max()
            if err > tol:
                bad.append(f"{part.name} key {k}: world vertices off by {err:.4g} px")
        if np.abs(d.world[K] - d.world[K - 1]).max() > 1e-9:
            bad.append(f"{part.name}: the closing key does not repeat the last")
        want = "stepped" if scene.interpolation == "step" else "linear"
        if set(d.curves[:K]) != {want}:
            bad.append(f"{part.name}: curves {set(d.curves[:K])}, expected {want}")
    for k in range(K):
        got = sk.order_at(float(scene.times[k]))
        if list(got) != scene.draw_order[k].tolist():
            bad.append(f"key {k}: draw order {list(got)} != {scene.draw_order[k].tolist()}")
    return bad


# ---------------------------------------------------------------------------------------------
# tests
# ---------------------------------------------------------------------------------------------
def test_files(scenes, tmp_path):
    scene = scenes["step"]
    paths = write_spine(scene, tmp_path / "out", name="hero")
    assert [p.name for p in paths] == ["hero.json", "hero.atlas", "hero.png"]
    assert np.array_equal(read_image(paths[2]), scene.atlas)
    (page, size, pma, filters), regions = read_atlas(paths[1])
    H, W = scene.atlas.shape[:2]
    assert (page, size, pma, filters) == ("hero.png", (W, H), False, ("Linear", "Linear"))
    assert regions == {"hero": (0, 0, W, H)}
    data = json.loads(paths[0].read_text())
    head = data["skeleton"]
    assert head["spine"].startswith("4.2.") and head["images"] == "./" and len(head["hash"]) == 11
    # the skeleton's bounds are the setup pose's, y up
    pts = scene.rest[np.concatenate([p.vertex_index for p in scene.parts])] * FLIP
    assert np.allclose([head["x"], head["y"]], pts.min(0), atol=1e-3)
    assert np.allclose([head["width"], head["height"]], pts.max(0) - pts.min(0), atol=1e-3)
    mesh = data["skins"][0]["attachments"][scene.parts[0].name][scene.parts[0].name]
    assert mesh["type"] == "mesh" and mesh["path"] == "hero" and mesh["hull"] == scene.parts[0].hull
    assert {"time"} & set(data["animations"]["animation"]["attachments"]["default"][scene.parts[0].name]
                          [scene.parts[0].name]["deform"][0]) == set()  # Spine leaves time 0 out
    assert not list((tmp_path / "out").glob(".*"))  # no temporaries left


@pytest.mark.parametrize("kind", ["step", "linear"])
def test_read_back_matches_scene(scenes, tmp_path, kind):
    scene = scenes[kind]
    write_spine(scene, tmp_path)
    sk = read_spine(tmp_path)
    assert mismatches(scene, sk) == []
    # the on-screen winding is the puppet's: every triangle of every mesh has one orientation
    for m in sk.meshes.values():
        t = m.setup[m.triangles]
        a, b = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        assert (cross < 0).all() or (cross > 0).all()


def test_draw_order_only_where_it_changes(scenes, tmp_path):
    write_spine(scenes["step"], tmp_path / "a")
    anim = json.loads((tmp_path / "a" / "puppet.json").read_text())["animations"]["animation"]
    times = [k.get("time", 0) for k in anim["drawOrder"]]
    t = scenes["step"].times
    assert times == pytest.approx([0, t[1], t[2], t[4]])  # key 3 repeats key 2's order
    assert "offsets" not in anim["drawOrder"][0] and "offsets" not in anim["drawOrder"][-1]
    write_spine(scenes["linear"], tmp_path / "b")
    anim = json.loads((tmp_path / "b" / "puppet.json").read_text())["animations"]["animation"]
    assert "drawOrder" not in anim
    assert "curve" not in json.dumps(anim)


def test_draw_order_offsets_decode_to_the_order():
    rng = np.random.default_rng(0)
    names = [f"s{i}" for i in range(7)]
    orders_ = [rng.permutation(7) for _ in range(50)] + [np.arange(7), np.arange(7)[::-1]]
    keys = draw_order_keys(np.stack(orders_), np.arange(len(orders_), dtype=float), names)
    assert len(keys) == len(orders_)
    for key, order in zip(keys, orders_):
        assert _apply_offsets(key.get("offsets"), tuple(names)) == tuple(order.tolist())


def test_check_catches_corruption(scenes, tmp_path):
    scene = scenes["step"]
    write_spine(scene, tmp_path)
    path = tmp_path / "puppet.json"
    good = path.read_text()
    part = scene.parts[1].name

    def corrupt(edit):
        data = json.loads(good)
        edit(data)
        path.write_text(json.dumps(data))
        return mismatches(scene, read_spine(tmp_path))

    def nudge_vertex(d):
        d["skins"][0]["attachments"][part][part]["vertices"][0] += 0.01

    def nudge_deform(d):
        key = d["animations"]["animation"]["attachments"]["default"][part][part]["deform"][2]
        key["vertices"] = [v + 0.01 for v in key["vertices"]]

    def move_bone(d):
        d["bones"][1]["y"] = d["bones"][1].get("y", 0) + 0.5

    def hull(d):
        d["skins"][0]["attachments"][part][part]["hull"] += 1

    def order(d):
        d["animations"]["animation"]["drawOrder"][1]["offsets"][0]["offset"] += 1

    def curve(d):
        for key in d["animations"]["animation"]["attachments"]["default"][part][part]["deform"]:
            key.pop("curve", None)

    def drop_key(d):
        d["animations"]["animation"]["attachments"]["default"][part][part]["deform"].pop(1)

    for edit in (nudge_vertex, nudge_deform, move_bone, hull, order, curve, drop_key):
        try:
            found = corrupt(edit)
        except InputError as exc:  # an order past the slots is refused outright
            found = [str(exc)]
        assert found, f"{edit.__name__} went unnoticed"
    path.write_text(good)
    assert mismatches(scene, read_spine(tmp_path)) == []


def test_part_named_root_gets_its_own_bone(tmp_path):
    scene = small_scene(("root", "arm"))
    write_spine(scene, tmp_path)
    data = json.loads((tmp_path / "small.json").read_text())
    assert [b["name"] for b in data["bones"]] == ["root", "root_2", "arm"]
    assert data["slots"][0] == {"name": "root", "bone": "root_2", "attachment": "root"}
    assert mismatches(scene, read_spine(tmp_path)) == []
    assert unique_names(["a", "a", "a_2"]) == ["a", "a_2", "a_2_2"]


def test_one_key(tmp_path):
    scene = small_scene(K=1)
    write_spine(scene, tmp_path)
    sk = read_spine(tmp_path)
    assert mismatches(scene, sk) == []
    assert sk.deform["body"].times.tolist() == [0.0, 1 / 8]


@pytest.mark.parametrize("name", ["", "a/b", "..", "x\\y"])
def test_bad_name(tmp_path, name):
    with pytest.raises(InputError, match="plain file name"):
        write_spine(small_scene(), tmp_path, name=name)


def test_bad_folder(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        write_spine(small_scene(), tmp_path / "file")
    with pytest.raises(InputError, match="cannot create the output folder"):
        write_spine(small_scene(), tmp_path / "file" / "sub")
    with pytest.raises(InputError, match="file not found"):
        read_spine(tmp_path, name="missing")


# ---------------------------------------------------------------------------------------------
# the official runtime (only where the user installed it)
# ---------------------------------------------------------------------------------------------
HOW_TO = ("install it yourself outside the repository (npm install --prefix /some/folder "
          "@esotericsoftware/spine-core@4.2) and set NEURALPUPPET_SPINE_CORE=/some/folder; it is not bundled "
          "because its licence binds whoever uses it to a Spine licence")


def spine_core() -> Path | None:
    """The folder of an installed @esotericsoftware/spine-core (NEURALPUPPET_SPINE_CORE: the package
    folder or an npm prefix holding it; else tests/js/node_modules or NODE_PATH), or None."""
    candidates = []
    env = os.environ.get("NEURALPUPPET_SPINE_CORE")
    if env:
        candidates += [Path(env), Path(env) / "node_modules" / "@esotericsoftware" / "spine-core"]
    candidates.append(Path(__file__).parent / "js" / "node_modules" / "@esotericsoftware" / "spine-core")
    for entry in filter(None, os.environ.get("NODE_PATH", "").split(os.pathsep)):
        candidates.append(Path(entry) / "@esotericsoftware" / "spine-core")
    for c in candidates:
        try:
            if json.loads((c / "package.json").read_text()).get("name") == "@esotericsoftware/spine-core":
                return c
        except (OSError, ValueError):
            continue
    return None


@pytest.mark.parametrize("kind", ["step", "linear"])
def test_official_runtime(scenes, tmp_path, kind):
    core = spine_core()
    if core is None:
        pytest.skip("the official Spine runtime (@esotericsoftware/spine-core 4.2) is not installed: " + HOW_TO)
    version = json.loads((core / "package.json").read_text())["version"]
    if not version.startswith("4.2."):
        pytest.skip(f"{core}: spine-core {version}, this check needs 4.2.x: " + HOW_TO)
    if shutil.which("node") is None:
        pytest.skip("node is not on PATH")
    scene = scenes[kind]
    write_spine(scene, tmp_path)
    K = scene.num_keys
    mids = (scene.times[:-1] + scene.times[1:]) / 2
    times = np.concatenate([scene.times, mids])
    out = subprocess.run(["node", str(SPINE_JS), str(core), str(tmp_path), "puppet", *map(repr, times.tolist())],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout)
    assert res["version"] == version and res["duration"] == pytest.approx(K / scene.fps, abs=1e-6)
    frames = res["frames"]
    names = [p.name for p in scene.parts]
    worst = 0.0
    for i, f in enumerate(frames):
        k = i if i < K else i - K
        if i < K:
            want = lambda p: scene.part_vertices(p, k)  # noqa: E731
        elif kind == "step":  # held until the next key
            want = lambda p: scene.part_vertices(p, k)  # noqa: E731
        else:  # half-way
            want = lambda p: (scene.part_vertices(p, k) + scene.part_vertices(p, k + 1)) / 2  # noqa: E731
        for p, n in enumerate(names):
            err = np.abs(np.asarray(f["slots"][n]).reshape(-1, 2) * FLIP - want(p)).max()
            worst = max(worst, err)
        assert f["drawOrder"] == [names[j] for j in scene.draw_order[k]], f"time {f['time']}"
    print(f"spine-core {version}: max world vertex error {worst:.3g} px over {len(frames)} times")
    assert worst < 0.01
