"""The documentation holds together: every relative link and image in README.md, CHANGELOG.md
and docs/*.md names a file that exists, and the README stays a short user's guide."""

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 360

# [text](target) and ![alt](target); the target may carry a "title" after a space
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~)")
INLINE_CODE = re.compile(r"`[^`]*`")


def doc_files():
    files = [ROOT / "README.md", ROOT / "CHANGELOG.md"]
    files += sorted((ROOT / "docs").glob("*.md"))
    return [f for f in files if f.exists()]


def relative_links(text):
    """(line number, target) of every link or image outside code blocks and inline code."""
    out, fenced = [], False
    for n, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line.strip()):
            fenced = not fenced
            continue
        if fenced:
            continue
        for m in LINK.finditer(INLINE_CODE.sub("", line)):
            target = m.group(1)
            if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
                continue  # http(s), mailto, ...; anchors inside the same page
            out.append((n, target))
    return out


def test_there_are_documents():
    names = {f.name for f in doc_files()}
    assert {"README.md", "CHANGELOG.md"} <= names
    assert {"method.md", "results.md", "cli.md"} <= names


@pytest.mark.parametrize("doc", doc_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_and_images_exist(doc):
    missing = []
    for n, target in relative_links(doc.read_text(encoding="utf-8")):
        path = unquote(target.split("#", 1)[0])
        if not (doc.parent / path).exists():
            missing.append(f"{doc.relative_to(ROOT)}:{n}: {target}")
    assert not missing, "links to missing files:\n" + "\n".join(missing)


def test_every_picture_in_docs_images_is_shown():
    shown = set()
    for doc in doc_files():
        for _, target in relative_links(doc.read_text(encoding="utf-8")):
            shown.add((doc.parent / unquote(target.split("#", 1)[0])).resolve())
    unused = [p.name for p in sorted((ROOT / "docs" / "images").glob("*.png")) if p.resolve() not in shown]
    assert not unused, f"pictures no document shows: {unused}"


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"


def test_link_parser():
    text = ("see [a](docs/a.md#x) and ![p](images/p.png) and [w](https://x.org) and [s](#top)\n"
            "`[not](code.md)`\n```\n[no](fenced.md)\n```\n")
    assert relative_links(text) == [(1, "docs/a.md#x"), (1, "images/p.png")]


def test_one_version_everywhere(tiny_run):
    """The package's version: pyproject.toml, ``neuralpuppet --version``, each run's config.json
    and the changelog's first heading."""
    import json
    import re
    import subprocess
    import sys

    import neuralpuppet

    root = Path(__file__).resolve().parents[1]
    toml = re.search(r'^version = "([^"]+)"', (root / "pyproject.toml").read_text(), re.M).group(1)
    assert neuralpuppet.__version__ == toml
    out = subprocess.run([sys.executable, "-m", "neuralpuppet", "--version"], capture_output=True, text=True)
    assert out.stdout.strip() == f"neuralpuppet {toml}"
    assert json.loads((tiny_run["dir"] / "config.json").read_text())["neuralpuppet"] == toml
    first = next(line for line in (root / "CHANGELOG.md").read_text().splitlines() if line.startswith("## "))
    assert first.startswith(f"## {toml}"), first
