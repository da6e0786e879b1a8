"""The puppet as a Godot 4 scene: a ``.tscn`` (text scene, format 3) and the atlas beside it.

:func:`write_godot` turns an :class:`~.scene.EngineScene` into ``<name>.tscn`` + ``<name>.png``;
:func:`read_godot` reads a text scene back (the subset of Godot's text resource grammar that
such scenes use) for the checks.

The scene (Godot 2D is y down, like the scene's export pixels, so nothing is flipped)::

    <name> (Node2D)
    ├── Skeleton2D
    │   └── root (Bone2D, at the origin)
    │       └── <part bone> (Bone2D, position and rest relative to its parent) ...
    ├── Parts (Node2D)
    │   └── <part> (Polygon2D) ...      one per part, in the rest draw order
    └── AnimationPlayer                 library "" -> Animation "animation"

Each ``Polygon2D`` holds its part's rest vertices (``polygon``, export pixels), ``uv`` in
**texture pixels** (what Polygon2D takes: uv x atlas size), ``polygons`` its triangles (one
``PackedInt32Array`` each), the atlas as ``texture``, ``internal_vertex_count`` = n - hull (Godot
takes the *last* vertices as internal, so the hull listed first is the outline) and ``z_index``
its rest layer (0 at the back). It is skinned to its part's bone with weight 1 on every vertex
(``skeleton`` + ``bones``): with the bones at rest (as written) that changes nothing, and a user
who rotates a bone in the editor moves the part, and the parts hung from it, with it.

The animation keeps the learned per-vertex deformation exactly: one ``value`` track per part
on ``Parts/<part>:polygon`` with a ``PackedVector2Array`` per key, ``interp`` 0 (nearest) and
``update`` 1 (discrete) for step interpolation, ``interp`` 1 (linear) and ``update`` 0
(continuous) otherwise; and where the draw order changes, a discrete ``z_index`` track for each
part whose layer changes. The animation lasts K / fps (every key lasts 1 / fps, as in the
footage and as the Spine writer's closing key) and loops; ``loop_wrap`` is off so the last key
holds to the end instead of blending back into the first, as in Spine.

The atlas is an ``ext_resource`` with a path relative to the scene (``"<name>.png"``): Godot
resolves a relative ``ext_resource`` path against the scene's own folder, so the pair works
wherever it is copied inside a project (the editor imports the PNG and adds the uids on its
first save). Node names are the parts' names with the characters Godot forbids in a node name
(``. : @ / " %``) replaced by ``_``.

Limit: ``z_index`` lies in [-4096, 4096] (``RenderingServer.CANVAS_ITEM_Z_MAX``); layers 0 .. P-1
fit up to 4097 parts.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neuralpuppet.apps.engines.scene import export_folder, export_stem, unique_name, unique_names
from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import atomic_path, write_image

#: the animation's name in the library ""
ANIMATION = "animation"
#: Godot's canvas item z range is [-Z_MAX, Z_MAX]
Z_MAX = 4096
#: decimals kept for positions (pixels); Godot holds float32
DECIMALS = 4
#: a bone's drawn length in the editor (it only shows the bone; nothing depends on it)
BONE_LENGTH = 16.0

_FORBIDDEN = re.compile(r'[.:@/"%\\\x00-\x1f]')


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def write_godot(scene, folder, *, name: str | None = None) -> list[Path]:
    """Write ``folder/<name>.tscn`` and ``folder/<name>.png`` (see the module doc).

    Args:
        scene: an :class:`~.scene.EngineScene`.
        folder: the output folder (created if missing).
        name: file stem and root node name (default ``scene.name``).

    Returns:
        the paths written: scene, PNG. Each is written atomically.

    Raises:
        InputError: more parts than ``z_index`` can layer, a name that is not a plain file
            name, or a folder that cannot be written.
    """
    stem = export_stem(scene.name if name is None else name)
    if len(scene.parts) > Z_MAX + 1:
        raise InputError(f"{len(scene.parts)} parts: a Godot scene layers at most {Z_MAX + 1} "
                         f"(z_index 0 .. {Z_MAX})")
    out = export_folder(folder)
    text = tscn_text(scene, texture=f"{stem}.png", root=node_name(stem))
    paths = (out / f"{stem}.tscn", out / f"{stem}.png")
    try:
        with atomic_path(paths[0]) as tmp:
            tmp.write_text(text, encoding="utf-8")
        write_image(paths[1], np.ascontiguousarray(scene.atlas, np.uint8))
    except OSError as exc:
        raise InputError(f"{out}: cannot write the Godot files ({exc.strerror or exc})") from None
    return list(paths)


def node_name(name: str) -> str:
    """``name`` as a Godot node name: forbidden characters (``. : @ / " %``, controls) -> ``_``."""
    out = _FORBIDDEN.sub("_", str(name)).strip()
    return out or "_"


def tscn_text(scene, texture: str, root: str = "puppet") -> str:
    """The Godot 4 text scene of ``scene`` (see the module doc).

    Args:
        scene: an :class:`~.scene.EngineScene`.
        texture: the atlas's path relative to the scene file.
        root: the root node's name.
    """
    H, W = scene.atlas.shape[:2]
    K, P = scene.num_keys, len(scene.parts)
    step = scene.interpolation == "step"
    part_nodes = unique_names([node_name(p.name) for p in scene.parts])

    # bones: node paths under Skeleton2D, names unique among siblings
    bone_path: list[str] = []
    children: dict[int | None, set[str]] = {}
    for b in scene.bones:
        taken = children.setdefault(b.parent, set())
        n = unique_name(node_name(b.name), taken)
        bone_path.append(n if b.parent is None else f"{bone_path[b.parent]}/{n}")

    lines = ["[gd_scene load_steps=4 format=3]", "",
             f'[ext_resource type="Texture2D" path={_str(texture)} id="1_atlas"]', ""]

    # the animation
    tracks = []
    times = "PackedFloat32Array(" + ", ".join(_seconds(t) for t in scene.times) + ")"
    ones = _packed("PackedFloat32Array", [1.0] * K)
    for k in range(P):
        values = ", ".join(_vec2s(scene.part_vertices(k, key)) for key in range(K))
        tracks.append((f"Parts/{part_nodes[k]}:polygon", 0 if step else 1, 1 if step else 0, f"[{values}]"))
    if scene.order_changes:
        layers = np.stack([[scene.layer(k, key) for k in range(P)] for key in range(K)])  # (K, P)
        for k in range(P):
            if (layers[:, k] != k).any():
                values = "[" + ", ".join(str(int(z)) for z in layers[:, k]) + "]"
                tracks.append((f"Parts/{part_nodes[k]}:z_index", 0, 1, values))
    lines += ['[sub_resource type="Animation" id="Animation_1"]', f"resource_name = {_str(ANIMATION)}",
              f"length = {_seconds(K / scene.fps, True)}", "loop_mode = 1", f"step = {_seconds(1.0 / scene.fps, True)}"]
    for i, (path, interp, update, values) in enumerate(tracks):
        lines += [f'tracks/{i}/type = "value"', f"tracks/{i}/imported = false", f"tracks/{i}/enabled = true",
                  f"tracks/{i}/path = NodePath({_str(path)})", f"tracks/{i}/interp = {interp}",
                  f"tracks/{i}/loop_wrap = false", f"tracks/{i}/keys = {{",
                  f'"times": {times},', f'"transitions": {ones},', f'"update": {update},', f'"values": {values}', "}"]
    lines += ["", '[sub_resource type="AnimationLibrary" id="AnimationLibrary_1"]', "_data = {",
              f'&{_str(ANIMATION)}: SubResource("Animation_1")', "}", ""]

    # nodes
    lines += [f'[node name={_str(root)} type="Node2D"]', "",
              '[node name="Skeleton2D" type="Skeleton2D" parent="."]', ""]
    for i, b in enumerate(scene.bones):
        parent = "Skeleton2D" if b.parent is None else f"Skeleton2D/{bone_path[b.parent]}"
        local = b.position - (scene.bones[b.parent].position if b.parent is not None else 0.0)
        x, y = (_float(c) for c in local)
        lines += [f'[node name={_str(bone_path[i].rsplit("/", 1)[-1])} type="Bone2D" parent={_str(parent)}]',
                  f"position = Vector2({x}, {y})", f"rest = Transform2D(1, 0, 0, 1, {x}, {y})",
                  "auto_calculate_length_and_angle = false", f"length = {_float(BONE_LENGTH)}", ""]
    lines += ['[node name="Parts" type="Node2D" parent="."]', ""]
    for k, part in enumerate(scene.parts):
        n = len(part.vertex_index)
        tris = ", ".join(_packed("PackedInt32Array", t) for t in np.asarray(part.triangles, np.int64).tolist())
        uv = np.asarray(part.uvs, np.float64) * [W, H]
        lines += [f'[node name={_str(part_nodes[k])} type="Polygon2D" parent="Parts"]', f"z_index = {k}",
                  'texture = ExtResource("1_atlas")', 'skeleton = NodePath("../../Skeleton2D")',
                  f"polygon = {_vec2s(scene.part_vertices(k))}", f"uv = {_vec2s(uv)}", f"polygons = [{tris}]",
                  f"bones = [NodePath({_str(bone_path[part.bone])}), {_packed('PackedFloat32Array', [1.0] * n)}]",
                  f"internal_vertex_count = {n - int(part.hull)}", ""]
    lines += ['[node name="AnimationPlayer" type="AnimationPlayer" parent="."]', "libraries = {",
              '&"": SubResource("AnimationLibrary_1")', "}", f"autoplay = &{_str(ANIMATION)}", ""]
    return "\n".join(lines)


def _float(x: float) -> str:
    """A number as Godot writes a float: ``1.0``, ``0.25``, ``-3.1416``."""
    v = round(float(x), DECIMALS) + 0.0
    return repr(float(int(v))) if v == int(v) and abs(v) < 1e15 else repr(v)


def _seconds(t: float, scalar: bool = False) -> str:
    """Seconds to 9 significant digits (float32 holds about 7; 4 decimals would move 1/12 s)."""
    v = float(f"{float(t):.9g}") + 0.0
    if v == int(v):
        return f"{int(v)}.0" if scalar else str(int(v))
    return repr(v)


def _num(x: float) -> str:
    """A number inside a packed array: ``3``, ``0.25``."""
    v = round(float(x), DECIMALS) + 0.0
    return str(int(v)) if v == int(v) and abs(v) < 1e15 else repr(v)


def _packed(kind: str, values) -> str:
    return f"{kind}(" + ", ".join(_num(v) for v in values) + ")"


def _vec2s(v: np.ndarray) -> str:
    return _packed("PackedVector2Array", np.asarray(v, np.float64).reshape(-1))


def _str(s: str) -> str:
    """A Godot string literal."""
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


# ---------------------------------------------------------------------------------------------
# reading (the checks)
# ---------------------------------------------------------------------------------------------
class StringName(str):
    """A ``&"..."`` literal (Godot's StringName), read as the str it names."""


@dataclass(frozen=True)
class Call:
    """A constructor literal: ``Vector2(1, 2)``, ``PackedVector2Array(...)``, ``NodePath("a:b")``,
    ``SubResource("id")``; ``args`` the values inside the parentheses."""

    name: str
    args: tuple

    def array(self, width: int = 1) -> np.ndarray:
        """The numbers as float64, (n,) or (n, width) (``array(2)`` for a PackedVector2Array)."""
        a = np.asarray(self.args, np.float64)
        return a if width == 1 else a.reshape(-1, width)


@dataclass
class Section:
    """One ``[tag key=value ...]`` section and the ``key = value`` properties under it."""

    tag: str
    attrs: dict
    props: dict = field(default_factory=dict)


@dataclass(frozen=True)
class GodotText:
    """A Godot text scene as read: ``header`` the ``gd_scene`` attributes, ``ext_resources``
    and ``sub_resources`` id -> :class:`Section`, ``nodes`` the node sections in file order."""

    header: dict
    ext_resources: dict
    sub_resources: dict
    nodes: list

    def node(self, path: str) -> Section:
        """The node at ``path`` from the root (``"."`` the root, ``"Parts/arm"``)."""
        for n in self.nodes:
            if node_path(n) == path:
                return n
        raise KeyError(path)


def node_path(node: Section) -> str:
    """A node's path from the scene's root: ``"."`` for the root, else ``parent/name``."""
    parent = node.attrs.get("parent")
    if parent is None:
        return "."
    return node.attrs["name"] if parent == "." else f"{parent}/{node.attrs['name']}"


_TOKEN = re.compile(r'''
    (?P<ws>\s+|;[^\n]*)
  | (?P<sname>&"(?:[^"\\]|\\.)*")
  | (?P<str>"(?:[^"\\]|\\.)*")
  | (?P<num>[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)
  | (?P<word>[A-Za-z_][A-Za-z0-9_/]*)
  | (?P<punct>[\[\](){},:=])
''', re.VERBOSE | re.DOTALL)

_KEYWORDS = {"true": True, "false": False, "null": None, "inf": float("inf"), "inf_neg": float("-inf"),
             "nan": float("nan")}


def _tokens(text: str, label: str) -> list[tuple[str, str]]:
    pos, out = 0, []
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:
            line = text.count("\n", 0, pos) + 1
            raise InputError(f"{label}:{line}: cannot read {text[pos:pos + 20]!r}")
        pos = m.end()
        if m.lastgroup != "ws":
            out.append((m.lastgroup, m.group()))
    return out


class _Parser:
    def __init__(self, tokens, label):
        self.t, self.i, self.label = tokens, 0, label

    def peek(self):
        return self.t[self.i] if self.i < len(self.t) else (None, None)

    def take(self, value=None):
        kind, text = self.peek()
        if kind is None or (value is not None and text != value):
            raise InputError(f"{self.label}: expected {value!r}, found {text!r}")
        self.i += 1
        return kind, text

    def value(self):
        kind, text = self.take()
        if kind == "str":
            return _unquote(text)
        if kind == "sname":
            return StringName(_unquote(text[1:]))
        if kind == "num":
            return float(text) if any(c in text for c in ".eE") else int(text)
        if kind == "word":
            if text in _KEYWORDS:
                return _KEYWORDS[text]
            self.take("(")
            args = []
            while self.peek()[1] != ")":
                args.append(self.value())
                if self.peek()[1] == ",":
                    self.take(",")
            self.take(")")
            return Call(text, tuple(args))
        if text == "[":
            items = []
            while self.peek()[1] != "]":
                items.append(self.value())
                if self.peek()[1] == ",":
                    self.take(",")
            self.take("]")
            return items
        if text == "{":
            d = {}
            while self.peek()[1] != "}":
                k = self.value()
                self.take(":")
                d[k] = self.value()
                if self.peek()[1] == ",":
                    self.take(",")
            self.take("}")
            return d
        raise InputError(f"{self.label}: unexpected {text!r}")


def _unquote(s: str) -> str:
    body = s[1:-1]
    return re.sub(r'\\(.)', lambda m: {"n": "\n", "t": "\t"}.get(m.group(1), m.group(1)), body)


def parse_tscn(text: str, label: str = "scene") -> GodotText:
    """Parse Godot text-resource ``text`` into its sections (see :func:`read_godot`)."""
    p = _Parser(_tokens(text, label), label)
    sections: list[Section] = []
    while p.peek()[0] is not None:
        kind, tok = p.peek()
        if tok == "[":
            p.take("[")
            _, tag = p.take()
            attrs = {}
            while p.peek()[1] != "]":
                _, key = p.take()
                p.take("=")
                attrs[key] = p.value()
            p.take("]")
            sections.append(Section(tag, attrs))
        elif kind in ("word", "str"):
            _, key = p.take()
            key = _unquote(key) if kind == "str" else key
            p.take("=")
            if not sections:
                raise InputError(f"{label}: a property before the first section")
            sections[-1].props[key] = p.value()
        else:
            raise InputError(f"{label}: unexpected {tok!r}")
    if not sections or sections[0].tag not in ("gd_scene", "gd_resource"):
        raise InputError(f"{label}: not a Godot text scene (no [gd_scene] header)")
    return GodotText(header=sections[0].attrs,
                     ext_resources={s.attrs.get("id"): s for s in sections if s.tag == "ext_resource"},
                     sub_resources={s.attrs.get("id"): s for s in sections if s.tag == "sub_resource"},
                     nodes=[s for s in sections if s.tag == "node"])


def read_godot(path) -> GodotText:
    """Read a Godot 4 text scene (``.tscn``): sections, properties and values.

    Values come back as Python values: numbers, str (:class:`StringName` for ``&"..."``),
    bool, None, lists, dicts and :class:`Call` for constructor literals (``Vector2``,
    ``Transform2D``, the packed arrays, ``NodePath``, ``ExtResource``, ``SubResource``).

    Raises:
        InputError: the file is missing or not in the text format.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{p}: file not found") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a text scene (not UTF-8)") from None
    return parse_tscn(text, str(p))
