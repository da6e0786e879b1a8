"""The deterministic train/test split (the paper's 70%/30% protocol) and the run manifest.

The split is a pure function of ``(n, seed, train_fraction)``: frame i's rank is the SHA-256
of ``"{seed}:{i}"``, so it is the same on every machine and every numpy version. It is written
once to ``manifest.json`` in the run folder, and every later command reads it from there.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuralpuppet.data.frames import CanvasTransform, FrameSet
from neuralpuppet.errors import InputError
from neuralpuppet.utils.io import read_json, write_json

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "neuralpuppet.frames_manifest"
MANIFEST_VERSION = 1


def split_indices(n: int, seed: int = 0, train_fraction: float = 0.7) -> tuple[np.ndarray, np.ndarray]:
    """Split frames 0..n-1 into train and test.

    Returns:
        train, test: sorted int64 index arrays; ``round(train_fraction * n)`` training frames,
        clamped so both are non-empty for n >= 2 (n = 1 gives one training frame, no test).

    Raises:
        InputError: n < 1 or train_fraction outside (0, 1).
    """
    n = int(n)
    if n < 1:
        raise InputError(f"cannot split {n} frames: need at least one frame")
    if not 0.0 < train_fraction < 1.0:
        raise InputError(f"train fraction must lie strictly between 0 and 1, got {train_fraction}")
    n_train = int(np.floor(train_fraction * n + 0.5))
    n_train = n if n == 1 else min(max(n_train, 1), n - 1)
    keys = [hashlib.sha256(f"{int(seed)}:{i}".encode()).digest() for i in range(n)]
    order = sorted(range(n), key=lambda i: keys[i])
    train = np.sort(np.asarray(order[:n_train], dtype=np.int64))
    test = np.sort(np.asarray(order[n_train:], dtype=np.int64))
    return train, test


@dataclass(frozen=True)
class Manifest:
    """What ``manifest.json`` records about the frames of a run.

    Attributes:
        source: the frames' source path, as given.
        names: (N,) frame names, in frame-index order.
        source_sizes: (N,) ``(W, H)`` of each original frame.
        origins: (N,) top-left of each frame inside its source file.
        transform: the shared original -> canvas transform.
        train, test: int64 index arrays into ``names``.
        seed, train_fraction: how the split was drawn.
        load: the :func:`load_frames` settings (canvas_size, background, sheet_grid, margin...).
    """

    source: str
    names: tuple[str, ...]
    source_sizes: tuple[tuple[int, int], ...]
    origins: tuple[tuple[int, int], ...]
    transform: CanvasTransform
    train: np.ndarray
    test: np.ndarray
    seed: int | None
    train_fraction: float | None
    load: dict

    def load_frames(self) -> FrameSet:
        """Reload the frames with the recorded settings, checking they are the same frames."""
        from neuralpuppet.data.frames import load_frames

        fs = load_frames(self.source, **self.load)
        if fs.names != self.names:
            raise InputError(f"{self.source}: its frames changed since the manifest was written "
                             f"({len(fs.names)} frames now, {len(self.names)} recorded)")
        return fs


def write_manifest(run_dir, frameset: FrameSet, split, source, *, seed: int | None = None,
                   train_fraction: float | None = None, load: dict | None = None) -> Path:
    """Write ``run_dir/manifest.json`` (atomically) and return its path.

    Args:
        run_dir: the run folder (created if needed).
        frameset: the loaded frames.
        split: ``(train, test)`` index arrays, e.g. from :func:`split_indices`.
        source: the frames' source path.
        seed, train_fraction: how the split was drawn (recorded for the record).
        load: the :func:`load_frames` keyword arguments other than ``source``, so
            :meth:`Manifest.load_frames` reloads the same frames; defaults to the frame
            set's canvas size and background.
    """
    train, test = (np.asarray(s, dtype=np.int64).reshape(-1) for s in split)
    n = len(frameset)
    both = np.concatenate([train, test])
    if len(both) != n or len(np.unique(both)) != n or (n and (both.min() < 0 or both.max() >= n)):
        raise InputError(f"split of {len(train)} + {len(test)} indices is not a partition of the {n} frames")
    if load is None:
        load = {"canvas_size": frameset.canvas_size, "background": list(frameset.background)}
    doc = {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "source": str(source),
        "load": load,
        "frames": n,
        "names": list(frameset.names),
        "source_sizes": [list(s) for s in frameset.source_sizes],
        "origins": [list(o) for o in (frameset.origins or [(0, 0)] * n)],
        "mask_sources": list(frameset.mask_sources),
        "transform": frameset.transform.to_dict(),
        "split": {"seed": seed, "train_fraction": train_fraction,
                  "train": train.tolist(), "test": test.tolist()},
    }
    return write_json(Path(run_dir) / MANIFEST_NAME, doc)


def read_manifest(run_dir) -> Manifest:
    """Read ``run_dir/manifest.json``.

    Raises:
        InputError: missing, corrupt, or of another format or version.
    """
    path = Path(run_dir) / MANIFEST_NAME
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT:
        raise InputError(f"{path}: not a neuralpuppet frames manifest")
    if doc.get("version") != MANIFEST_VERSION:
        raise InputError(f"{path}: manifest version {doc.get('version')} is not supported "
                         f"(this neuralpuppet reads version {MANIFEST_VERSION})")
    try:
        sp = doc["split"]
        return Manifest(
            source=str(doc["source"]),
            names=tuple(doc["names"]),
            source_sizes=tuple((int(w), int(h)) for w, h in doc["source_sizes"]),
            origins=tuple((int(x), int(y)) for x, y in doc.get("origins", [])),
            transform=CanvasTransform.from_dict(doc["transform"]),
            train=np.asarray(sp["train"], dtype=np.int64),
            test=np.asarray(sp["test"], dtype=np.int64),
            seed=sp.get("seed"),
            train_fraction=sp.get("train_fraction"),
            load=dict(doc.get("load", {})),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: incomplete manifest ({exc.__class__.__name__}: {exc})") from None
