"""Small I/O helpers shared by every layer: image reading with clear errors, atomic writes."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
from PIL import Image, UnidentifiedImageError

from neuralpuppet.errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".gif", ".tif", ".tiff")

#: the largest image read, in pixels (8192 x 8192). A PNG of 14000 x 14000 pixels can be a
#: 200 KB file that decodes to 600 MB; PIL's own guard only warns below 179 megapixels.
MAX_IMAGE_PIXELS = 8192 * 8192

#: what reading a damaged or hostile image file raises
UNREADABLE_IMAGE = (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError)


class ImageTooLarge(InputError):
    """An image over :data:`MAX_IMAGE_PIXELS` (or PIL's decompression-bomb limit)."""


def check_image_size(label: str, width: int, height: int) -> None:
    """Raise :class:`ImageTooLarge` for an image over :data:`MAX_IMAGE_PIXELS` (read from its header)."""
    if width * height > MAX_IMAGE_PIXELS:
        raise ImageTooLarge(f"{label}: image is {width} x {height} pixels ({width * height / 1e6:.0f} megapixels), "
                            f"more than the {MAX_IMAGE_PIXELS / 1e6:.0f} megapixels this tool reads; scale it down first")


@contextlib.contextmanager
def open_image(source: str | os.PathLike | Any, name: str | None = None) -> Iterator[Image.Image]:
    """``PIL.Image.open`` with the size checked from the header, before anything is decoded.

    Args:
        source: a path or a binary file object.
        name: what to call it in messages (default: the path).

    Raises:
        InputError: not an image, or more than :data:`MAX_IMAGE_PIXELS` pixels.
    """
    label = name if name is not None else str(source)
    try:
        with warnings.catch_warnings():  # our own cap below says it in one line
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(source)
    except Image.DecompressionBombError:
        raise ImageTooLarge(f"{label}: image too large to read (more than "
                         f"{2 * Image.MAX_IMAGE_PIXELS / 1e6:.0f} megapixels); scale it down first") from None
    except UNREADABLE_IMAGE as exc:
        raise InputError(f"{label}: not a readable image ({exc.__class__.__name__}: {exc})") from None
    with im:
        check_image_size(label, *im.size)
        yield im


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def read_image(path: str | os.PathLike, mode: str = "RGBA") -> np.ndarray:
    """Read an image file as a uint8 array.

    Args:
        path: image file (PNG, JPEG, WebP, ...).
        mode: PIL mode to convert to ("RGBA", "RGB", "L"), or "raw" to keep the file's own
            mode (used for label maps, where palette indices or 16-bit labels matter).

    Returns:
        (H, W, C) uint8 for RGBA/RGB, (H, W) for "L"; for "raw", whatever the file holds
        (palette images give their indices).

    Raises:
        InputError: the file is missing or is not a readable image.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: file not found")
    if p.is_dir():
        raise InputError(f"{p}: is a folder, expected an image file")
    try:
        with open_image(p) as im:
            im.load()
            if mode == "raw":
                return np.array(im)
            return np.array(im.convert(mode))
    except UNREADABLE_IMAGE as exc:
        raise InputError(f"{p}: not a readable image ({exc.__class__.__name__}: {exc})") from None


def load_tensors(path: str | os.PathLike, map_location: Any = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``, every failure as one line.

    A file that holds more than tensors and plain data (a pickled object, code) is refused,
    never unpickled; torch's own message for that advises turning ``weights_only`` off,
    which this tool never does, so it is not repeated.

    Raises:
        CheckpointError: missing, truncated, foreign or unsafe file.
    """
    import pickle

    import torch

    from neuralpuppet.errors import CheckpointError

    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"{p}: no checkpoint here")
    try:
        return torch.load(p, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        if "global" in str(exc).lower():  # a well-formed pickle naming classes or functions to import
            raise CheckpointError(f"{p}: refused: the file holds Python objects, not only tensors and plain data "
                                  "(not a neuralpuppet checkpoint, or a tampered one)") from None
        raise CheckpointError(f"{p}: cannot read checkpoint (not a checkpoint file, or damaged)") from None
    except Exception as exc:  # torch raises many types for truncated or foreign files
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(f"{p}: cannot read checkpoint ({exc.__class__.__name__}: {first})") from None


def named_error(exc: OSError, written: Path, shown: Path) -> OSError:
    """``exc`` as an OSError that names ``shown`` where it names the temporary ``written`` (or a
    file inside it), or no file at all (a write that fails on a full disk names none); else ``exc``."""
    name = exc.filename
    if exc.errno is None:
        return exc
    if name is None:
        where = str(shown)
    elif str(name) == str(written) or str(name).startswith(str(written) + os.sep):
        where = str(shown) + str(name)[len(str(written)):]
    else:
        return exc
    return OSError(exc.errno, exc.strerror or os.strerror(exc.errno), where)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    A crash or exception leaves any existing ``path`` untouched (no half-written files).
    The temporary name keeps the suffix so libraries that dispatch on it still work.
    """
    dst = Path(path)
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.stem}.", suffix=dst.suffix, dir=dst.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        try:
            yield tmp_path
        except OSError as exc:  # a full disk: name the file the user knows, not the temporary one
            named = named_error(exc, tmp_path, dst)
            if named is exc:
                raise
            raise named from exc
        # mkstemp creates 0600 files: give the result the permissions a plain open() would
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, dst)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def sweep_temporaries(folder: str | os.PathLike, names: tuple[str, ...]) -> list[Path]:
    """Remove the temporary files :func:`atomic_path` left in ``folder`` for ``names``
    (a process killed while writing ``checkpoint.pt`` leaves ``.checkpoint.XXXX.pt``).

    Call it only where no other process writes into ``folder`` (a run being resumed).
    Returns the files removed.
    """
    removed = []
    for name in names:
        dst = Path(name)
        for p in Path(folder).glob(f".{dst.stem}.*{dst.suffix}"):
            if p.is_file():
                p.unlink()
                removed.append(p)
    return removed


def write_image(path: str | os.PathLike, array: np.ndarray) -> Path:
    """Write a uint8 (H, W), (H, W, 3) or (H, W, 4) array as an image, atomically."""
    arr = np.asarray(array)
    if arr.dtype != np.uint8:
        raise TypeError(f"write_image expects uint8, got {arr.dtype}")
    with atomic_path(path) as tmp:
        Image.fromarray(arr).save(tmp)
    return Path(path)


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write JSON atomically (indent 1, keys in insertion order)."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1) + "\n")
    return Path(path)


def read_json(path: str | os.PathLike) -> Any:
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: file not found")
    try:
        return json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: not valid JSON ({exc})") from None


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, force: bool = False, kind: str | None = None) -> Iterator[Path]:
    """Build a folder in a temporary sibling and move it into place only on success.

    ``force`` replaces whatever is at ``path``: check it first (:func:`check_output_folder`).
    ``kind``: also mark the folder as an output of that kind (:func:`write_output_marker`).

    Raises:
        InputError: ``path`` exists and ``force`` is false.
    """
    dst = Path(path)
    if dst.exists() and not force:
        raise InputError(f"{dst}: output folder exists (use --force to overwrite)")
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", dir=dst.parent))
    try:
        try:
            yield tmp
        except OSError as exc:  # a file of the folder, named where it would have been
            named = named_error(exc, tmp, dst)
            if named is exc:
                raise
            raise named from exc
        if kind is not None:
            write_output_marker(tmp, kind)
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp creates 0700 folders
        if dst.exists():
            shutil.rmtree(dst)
        os.replace(tmp, dst)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# output folders: what --out may name and what --force may replace
# ---------------------------------------------------------------------------------------------
#: the file the project writes into every output folder: ``{"kind", "command", "version"}`` (JSON).
#: ``--force`` replaces a folder only when it holds an earlier output of the same kind.
OUTPUT_MARKER = ".neuralpuppet"
OUTPUT_MARKER_VERSION = 1


def _has(*names: str):
    return lambda d: all((d / n).exists() for n in names)


def _synth_character(d: Path) -> bool:
    try:
        with open(d / "ground_truth.json", "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    return b'"generator": "neuralpuppet synth"' in head and (d / "parts").is_dir()


def _render_output(d: Path) -> bool:
    import re

    entries = list(d.iterdir())
    return bool(entries) and all(p.is_file() and re.fullmatch(r"\d{4}_[A-Za-z0-9._-]*_\d+\.png", p.name)
                                 for p in entries)


@dataclasses.dataclass(frozen=True)
class OutputKind:
    """A kind of output folder: the command that writes it, what to call it, how to recognise
    one written before :data:`OUTPUT_MARKER` existed, and its marker file's name."""

    command: str
    noun: str
    signature: Callable[[Path], bool]
    marker: str = OUTPUT_MARKER


#: every kind of output folder, by the ``kind`` its marker records
OUTPUT_KINDS: dict[str, OutputKind] = {
    "run": OutputKind("train", "training run", _has("config.json", "manifest.json")),
    "puppet": OutputKind("puppet build", "puppet", _has("puppet.json", "atlas.png")),
    "character": OutputKind("synth", "synth character", _synth_character),
    "fit": OutputKind("fit", "fit output", _has("fit.json", "sheet.png")),
    "render": OutputKind("render", "render output", _render_output),
    "inbetween": OutputKind("inbetween", "in-between output", _has("inbetween.json", "contact.png")),
    "deform": OutputKind("deform", "deformation output", _has("deform.json", "compare.png")),
    "animate": OutputKind("animate", "animation output", _has("animate.json", "compare.png")),
    "correspond": OutputKind("correspond", "correspondence output", _has("correspond.json", "correspond.png")),
    "report": OutputKind("evaluate", "evaluation report", _has("results.json", "report.md")),
    "demo": OutputKind("demo", "demo output", _has("puppet_preview.png", "puppet", "run")),
    # exports keep the marker name they always had (engines' users have folders with it)
    "export": OutputKind("export", "export", _has(".neuralpuppet-export"), marker=".neuralpuppet-export"),
}


def _a(noun: str) -> str:
    return ("an " if noun[0] in "aeiou" else "a ") + noun


def write_output_marker(folder: str | os.PathLike, kind: str, **extra: Any) -> Path:
    """Mark ``folder`` as an output of ``kind`` (a key of :data:`OUTPUT_KINDS`)."""
    spec = OUTPUT_KINDS[kind]
    doc = {"kind": kind, "command": f"neuralpuppet {spec.command}", "version": OUTPUT_MARKER_VERSION, **extra}
    return write_json(Path(folder) / spec.marker, doc)


def output_kind(folder: str | os.PathLike) -> str | None:
    """The kind of output ``folder`` holds (its marker's, or for a folder written before markers
    existed, the kind whose files it holds), or None: not a folder this project wrote."""
    d = Path(folder)
    if not d.is_dir():
        return None
    try:
        kind = json.loads((d / OUTPUT_MARKER).read_text()).get("kind")
        if isinstance(kind, str):
            return kind
    except (OSError, ValueError, AttributeError):
        pass
    for kind, spec in OUTPUT_KINDS.items():
        if spec.marker != OUTPUT_MARKER and (d / spec.marker).is_file():
            return kind
    for kind, spec in OUTPUT_KINDS.items():
        try:
            if spec.signature(d):
                return kind
        except OSError:
            continue
    return None


def describe_folder(folder: str | os.PathLike, shown: int = 3) -> str:
    """What ``folder`` holds, in a few words: ``a.txt, frames/ and 46 more``."""
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in Path(folder).iterdir() if p.name != OUTPUT_MARKER)
    text = ", ".join(names[:shown])
    return text + (f" and {len(names) - shown} more" if len(names) > shown else "")


def what_is_in(folder: str | os.PathLike) -> str:
    """``a training run``, ``a puppet``, ... for an output of this project, else :func:`describe_folder`."""
    kind = output_kind(folder)
    return _a(OUTPUT_KINDS[kind].noun) if kind in OUTPUT_KINDS else describe_folder(folder)


def refuse_inputs(out: str | os.PathLike, inputs, what: str, flag: str = "--out") -> None:
    """Raise when ``out`` is one of ``inputs`` or a folder above one (an input's own folder
    included): writing there would replace what the command reads.

    Raises:
        InputError: naming the input.
    """
    o = Path(out).resolve()
    for p in inputs:
        if p is None:
            continue
        q = Path(p).resolve()
        if q == o or o in q.parents:
            raise InputError(f"{out}: would replace {p}, an input of this {what}; choose another {flag}")


def check_output_folder(out: str | os.PathLike, kind: str, force: bool, inputs=(), flag: str = "--out") -> bool:
    """The one rule for every ``--out`` folder, checked before any work.

    A folder that does not exist or is empty may be used. One that holds something is used
    only with ``force`` and only when it holds an earlier output of ``kind`` (see
    :func:`output_kind`), and never when it is, or lies above, one of ``inputs``.

    Returns:
        True when ``out`` holds an earlier output that the command replaces.

    Raises:
        InputError: in one line naming what is there.
    """
    out = Path(out)
    spec = OUTPUT_KINDS[kind]
    if not out.exists():
        return False
    if not out.is_dir():
        raise InputError(f"{out}: {flag} is a file, expected a folder")
    refuse_inputs(out, inputs, spec.command, flag)
    if not any(p.name not in (OUTPUT_MARKER, spec.marker) for p in out.iterdir()):
        return False
    if output_kind(out) == kind:
        if not force:
            raise InputError(f"{out}: output folder exists (use --force to replace this earlier {spec.noun})")
        return True
    raise InputError(f"{out}: exists and was not written by `neuralpuppet {spec.command}` (it holds {what_is_in(out)}); "
                     f"only an earlier {spec.noun} is replaced: choose another {flag}")
