"""Data shipped with the package."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from neuralpuppet.errors import InputError


def demo_character_dir() -> Path:
    """Folder of the shipped demo character (written by ``neuralpuppet synth``, see its README).

    It holds ``reference.png``, ``parts/``, ``frames/``, ``masks/``, ``ground_truth.json`` and
    ``order.txt`` (the layout of :func:`neuralpuppet.data.synth.write_character`).
    """
    path = Path(str(resources.files("neuralpuppet").joinpath("assets", "demo")))
    if not (path / "ground_truth.json").is_file():
        raise InputError(f"{path}: the demo character is missing from this installation")
    return path
