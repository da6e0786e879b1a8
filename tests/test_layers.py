"""The package's layer map (``neuralpuppet/__init__.py``) holds: imports point downwards only, and
no module of a layer is in an import cycle with another (issues 17 and 33). Every import counts,
the ones inside functions too; for the direction of the layers those under ``if TYPE_CHECKING:``
(annotations) are left out, for the cycles they count as well: a circle closed by an import
inside a function or by an annotation is still a circle."""

from __future__ import annotations

import ast
from pathlib import Path

import neuralpuppet

ROOT = Path(neuralpuppet.__file__).parent
LAYERS = ["errors", "utils", "geometry", "puppet", "render", "data", "refine", "deform", "wild", "pipeline", "apps",
          "eval", "serve", "cli", "__main__"]


def _runtime_imports(tree: ast.AST, annotations: bool = False):
    """Module names imported from neuralpuppet (at module level or in a function), leaving out
    ``if TYPE_CHECKING:`` blocks unless ``annotations``."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test) and not annotations:
            skip.update(id(n) for n in ast.walk(node))
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("neuralpuppet"):
            yield node.module
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("neuralpuppet"))


def _module_name(path: Path) -> str:
    parts = ("neuralpuppet", *path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _graph(annotations: bool = False) -> dict[str, set[str]]:
    return {_module_name(f): set(_runtime_imports(ast.parse(f.read_text()), annotations)) for f in ROOT.rglob("*.py")}


def test_every_package_is_on_the_layer_map():
    packages = {p.name for p in ROOT.iterdir() if (p.is_dir() and (p / "__init__.py").exists())}
    packages |= {p.stem for p in ROOT.glob("*.py") if p.stem != "__init__"}
    assert packages <= set(LAYERS), sorted(packages - set(LAYERS))
    doc = neuralpuppet.__doc__
    for name in LAYERS[:-1]:  # the map in the package's docstring names each layer
        assert f"``{name}``" in doc, name


def test_imports_point_downwards():
    rank = {name: i for i, name in enumerate(LAYERS)}
    upward = []
    for mod, imports in _graph().items():
        if mod == "neuralpuppet":
            continue
        a = mod.split(".")[1]
        for imp in imports:
            b = imp.split(".")[1] if imp.count(".") else None
            if b is not None and b != a and rank[b] > rank[a]:
                upward.append(f"{mod} -> {imp}")
    assert not upward, upward


def test_no_import_cycles_between_modules():
    graph = _graph(annotations=True)
    names = set(graph)

    def resolve(imp: str) -> str | None:
        while imp and imp not in names:
            imp = imp.rpartition(".")[0]
        return imp or None

    edges = {m: {r for i in imps if (r := resolve(i)) and r != m and not m.startswith(r + ".")
                 and r != "neuralpuppet"} for m, imps in graph.items()}
    # iterative depth-first search for a back edge
    state: dict[str, int] = {}
    cycles = []

    def visit(start: str) -> None:
        stack = [(start, iter(sorted(edges[start])))]
        path = [start]
        state[start] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                state[node] = 2
                stack.pop()
                path.pop()
            elif state.get(nxt) == 1:
                cycles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                state[nxt] = 1
                stack.append((nxt, iter(sorted(edges[nxt]))))
                path.append(nxt)

    for m in sorted(edges):
        if m not in state:
            visit(m)
    assert not cycles, cycles[:3]


def test_using_a_trained_model_does_not_import_the_training_loop():
    graph = _graph()
    for user in ("neuralpuppet.pipeline", "neuralpuppet.apps.constrain", "neuralpuppet.apps.inbetween",
                 "neuralpuppet.apps.correspond", "neuralpuppet.cli.render", "neuralpuppet.cli.correspond",
                 "neuralpuppet.deform.fit", "neuralpuppet.deform.search", "neuralpuppet.eval.evaluate"):
        assert "neuralpuppet.deform.train" not in graph[user], user


def test_loading_and_using_a_trained_run_loads_no_trainer():
    """At run time too: the modules that use a trained run (and what they import when loaded)
    leave both training loops unloaded; only training itself loads them."""
    import subprocess
    import sys

    users = ["neuralpuppet.pipeline", "neuralpuppet.apps.constrain", "neuralpuppet.apps.inbetween",
             "neuralpuppet.apps.correspond", "neuralpuppet.apps.highres", "neuralpuppet.eval.evaluate",
             "neuralpuppet.serve.app", "neuralpuppet.refine.stage", "neuralpuppet.deform.stage"]
    code = ("import sys\n" + "".join(f"import {u}\n" for u in users)
            + "print(sorted(m for m in sys.modules if m in ('neuralpuppet.deform.train', 'neuralpuppet.refine.train')))\n"
            + "from neuralpuppet.refine import train_refinement\n"
            + "print('neuralpuppet.refine.train' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == "[]", out[0]
    assert out[1] == "True"  # the package still gives the trainer when asked for it
