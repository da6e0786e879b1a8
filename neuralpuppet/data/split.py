"""The deterministic train/test split (the paper's 70%/30% protocol) and the run manifest.

The split is a pure function of ``(n, seed, train_fraction)``: frame i's rank is the SHA-256
of ``"{seed}:{i}"``, so it is the same on every machine and every numpy version. It is written
once to ``manifest.json`` in the run folder, and every later command reads it from there.

An honest split (:func:`split_frames`, what ``train`` uses):

* frames that are identical or nearly identical at the training canvas (RMS difference at
  most :data:`DUPLICATE_RMS` in 0..255 units: cycles that repeat, holds, animations that start
  from the same pose) form one group, and a group goes to the training or the test side as a
  whole, so no test frame copies a training frame; of a group in the test split only its first
  frame counts, the others are listed as duplicates;
* the frames that show the reference the puppet was built from (the same test) are always
  training frames;
* or the test frames are chosen (``--test-frames``: names or patterns, e.g. whole
  animations), and test frames that copy a training frame are listed as duplicates.
"""

from __future__ import annotations

import fnmatch
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuralpuppet.data.frames import CanvasTransform, FrameSet
from neuralpuppet.errors import InputError
from neuralpuppet.utils.run_folder import MANIFEST
from neuralpuppet.utils.io import read_json, write_json

MANIFEST_NAME = MANIFEST  # RUN/manifest.json (utils.run_folder names the run's files)
#: RMS difference (0..255, at the training canvas) up to which two frames are the same drawing
DUPLICATE_RMS = 1.0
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


#: elements of the largest temporary array the duplicate check builds at once (2 MB of float64)
_CHUNK_ELEMENTS = 2 ** 18


def _sq_distances(images: np.ndarray, rows, image: np.ndarray) -> np.ndarray:
    """(M,) int64 exact sums of squared differences between ``image`` and ``images[rows]``,
    computed in chunks (never more than :data:`_CHUNK_ELEMENTS` values at once)."""
    D = int(np.asarray(image).size)
    a = np.asarray(image, np.int32).reshape(-1)
    rows = np.arange(len(images)) if rows is None else np.asarray(rows, np.int64)
    out = np.empty(len(rows), np.int64)
    step = max(1, _CHUNK_ELEMENTS // max(1, D))
    for k in range(0, len(rows), step):
        diff = np.asarray(images[rows[k:k + step]], np.int32).reshape(-1, D) - a
        out[k:k + step] = np.einsum("md,md->m", diff, diff, dtype=np.int64)
    return out


def _within(d2: np.ndarray, D: int, threshold: float) -> np.ndarray:
    """RMS <= threshold, the test the pairwise matrix made (the integer d2 is exact in float64)."""
    return np.sqrt(np.maximum(d2, 0) / D) <= threshold


def _signatures(images: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, float]:
    """(M, K) float64 block sums of the frames ``images[rows]``, and the pixels per block, b * b.

    Blocks are b x b pixels of one channel, b = S // 8. For two frames, the squared distance
    of their block sums divided by b * b never exceeds the squared distance of the frames
    (Cauchy-Schwarz in each block; pixels outside the whole blocks only add to the frames'
    distance), so it is a lower bound that screens out pairs that cannot be duplicates.
    """
    H, W = images.shape[1:3]
    C = int(np.prod(images.shape[3:], dtype=np.int64))
    b = max(1, min(H, W) // 8)
    h, w = H // b * b, W // b * b
    out = np.empty((len(rows), (h // b) * (w // b) * C), np.float64)
    step = max(1, _CHUNK_ELEMENTS // max(1, H * W * C))
    for k in range(0, len(rows), step):
        part = np.asarray(images[rows[k:k + step]][:, :h, :w], np.int64).reshape(-1, h // b, b, w // b, b, C)
        out[k:k + step] = part.sum((2, 4)).reshape(len(part), -1)
    return out, float(b * b)


def duplicate_groups(images: np.ndarray, threshold: float = DUPLICATE_RMS) -> np.ndarray:
    """Groups of (nearly) identical frames.

    Two frames are linked when their RMS difference is at most ``threshold``; a group is a
    connected set of links. Memory is linear in N, never an N x N matrix: identical frames are
    bucketed by hash, the other pairs are screened, a chunk of rows at a time, by a lower bound
    of their distance (:func:`_signatures`), and the pairs it lets through are compared pixel
    by pixel, exactly (the groups are those of the full pairwise comparison).

    Args:
        images: (N, S, S, C) uint8 frames on the canvas.

    Returns:
        (N,) int64: each frame's group, the index of the group's first frame.
    """
    images = np.asarray(images)
    n = len(images)
    if n == 0:
        return np.zeros(0, np.int64)
    D = int(images[0].size)
    label = np.arange(n, dtype=np.int64)  # each frame's group so far: its smallest index
    # identical frames: one representative per content (a frame is at distance 0 from its copy)
    reps: list[int] = []
    by_hash: dict[bytes, list[int]] = {}
    for i in range(n):
        frame = np.ascontiguousarray(images[i])
        bucket = by_hash.setdefault(hashlib.blake2b(frame.tobytes(), digest_size=16).digest(), [])
        same = next((r for r in bucket if np.array_equal(images[r], frame)), None)
        if same is not None and threshold >= 0:
            label[i] = same
        else:
            bucket.append(i)
            reps.append(i)
    rep = np.asarray(reps, np.int64)
    U = len(rep)
    if U > 1 and threshold >= 0:
        sig, block = _signatures(images, rep)
        sq = (sig * sig).sum(1)
        limit = block * D * float(threshold) ** 2 * (1 + 1e-9) + 1e-6  # slack: a screen, never a verdict
        step = max(1, _CHUNK_ELEMENTS // U)
        for r0 in range(0, U, step):
            r1 = min(U, r0 + step)
            bound = sig[r0:r1] @ sig.T  # (rows, U), in place: block * (lower bound of the squared distance)
            bound *= -2.0
            bound += sq[r0:r1, None]
            bound += sq[None, :]
            for r in range(r0, r1):
                cand = rep[r + 1 + np.nonzero(bound[r - r0, r + 1:] <= limit)[0]]
                i = int(rep[r])
                cand = cand[label[cand] != label[i]]  # already in i's group: nothing to learn
                if not len(cand):
                    continue
                hit = cand[_within(_sq_distances(images, cand, images[i]), D, threshold)]
                if len(hit):
                    merged = np.unique(np.concatenate([label[hit], label[i:i + 1]]))
                    label[np.isin(label, merged)] = merged[0]
    return label[label]  # copies of a representative follow its final group


def refuse_one_drawing(images: np.ndarray, source) -> None:
    """Frames that all show one drawing (copies, at the training canvas) leave no frame to train
    on with the random split: identical frames go to one side as a group, and the test side
    needs one. ``train`` asks before it loads anything else (chosen test frames need no check).

    The test of :func:`split_frames` (one group of duplicates), made cheaply where it can:
    distances to the first frame beyond what a chain of links spans prove two groups, and all
    within one link prove one; only between does it group them all.

    Args:
        images: (N, S, S, C) uint8 frames on the canvas.
        source: the frames' source, for the message.

    Raises:
        InputError: in one line naming the frames.
    """
    n = len(images)
    if n < 2:  # one frame: the split says so
        return
    rms = np.sqrt(_sq_distances(images, None, images[0]) / images[0].size)
    if rms.max() > (n - 1) * DUPLICATE_RMS:
        return
    if rms.max() > DUPLICATE_RMS and len(np.unique(duplicate_groups(images, DUPLICATE_RMS))) > 1:
        return
    raise InputError(f"{source}: all {n} frames show the same drawing (copies of one frame): identical frames stay "
                     "on one side of the train/test split, so it leaves no frame to train on; give frames of more "
                     "than one pose, or choose the test frames with --test-frames")


def matching_frames(images: np.ndarray, image: np.ndarray, threshold: float = DUPLICATE_RMS) -> np.ndarray:
    """Indices of the frames (N, S, S, C) that show ``image`` (S, S, C), RMS <= threshold."""
    images = np.asarray(images)
    if len(images) == 0:
        return np.zeros(0, np.int64)
    image = np.asarray(image)
    if image.size != images[0].size:
        raise InputError(f"matching_frames: the image has {image.size} values, each frame {images[0].size}")
    d2 = _sq_distances(images, None, image)
    return np.nonzero(_within(d2, image.size, threshold))[0].astype(np.int64)


@dataclass(frozen=True)
class Split:
    """A train/test split and what the honest protocol found.

    Attributes:
        train, test: sorted int64 frame indices.
        duplicates: test frame -> the frame it copies (a training frame, or an earlier test
            frame of the same group); these do not count in the headline figures.
        reference_frames: the frames that show the puppet's reference (all in ``train``).
        method: "random" (the 70/30 protocol over groups of identical frames) or "chosen".
    """

    train: np.ndarray
    test: np.ndarray
    duplicates: dict[int, int]
    reference_frames: tuple[int, ...] = ()
    method: str = "random"

    @property
    def distinct_test(self) -> np.ndarray:
        """The test frames that count: no copy of a training frame or of another test frame."""
        return np.asarray([t for t in self.test if int(t) not in self.duplicates], np.int64)


def split_frames(images: np.ndarray, seed: int = 0, train_fraction: float = 0.7, reference: np.ndarray | None = None,
                 test: np.ndarray | None = None, threshold: float = DUPLICATE_RMS) -> Split:
    """The honest train/test split of a character's frames (see the module docstring).

    Args:
        images: (N, S, S, C) uint8 frames on the training canvas.
        seed, train_fraction: as :func:`split_indices` (with no duplicates and no reference
            among the frames, the split is exactly :func:`split_indices`'s).
        reference: (S, S, C) uint8 the puppet's reference frame on the canvas, or None.
        test: chosen test frame indices (``--test-frames``), or None for the random split.

    Raises:
        InputError: fewer than 2 frames, or a chosen test set that leaves no training frame.
    """
    n = len(images)
    groups = duplicate_groups(images, threshold)
    ref = set()
    if reference is not None:
        for i in matching_frames(images, reference, threshold):
            ref.update(np.nonzero(groups == groups[i])[0].tolist())
    if test is not None:
        chosen = sorted(set(int(t) for t in np.asarray(test).reshape(-1)) - ref)
        if not chosen:
            raise InputError("--test-frames: every chosen frame shows the puppet's reference frame, "
                             "which is always a training frame")
        train = np.asarray(sorted(set(range(n)) - set(chosen)), np.int64)
        if len(train) == 0:
            raise InputError("--test-frames: the chosen test frames leave no training frame")
        test_idx = np.asarray(chosen, np.int64)
        method = "chosen"
    else:
        if n < 2:
            raise InputError(f"need at least 2 frames to split into train and test, got {n}")
        if not 0.0 < train_fraction < 1.0:
            raise InputError(f"train fraction must lie strictly between 0 and 1, got {train_fraction}")
        n_train = min(max(int(np.floor(train_fraction * n + 0.5)), 1), n - 1)
        ref_groups = {int(groups[i]) for i in ref}
        reps = [r for r in sorted(set(groups.tolist())) if r not in ref_groups]
        if not reps:
            raise InputError(f"all {n} frames show the puppet's reference frame: nothing is left to test on")
        reps.sort(key=lambda r: hashlib.sha256(f"{int(seed)}:{r}".encode()).digest())
        train_set = set(ref)
        added = []
        for r in reps:
            if len(train_set) >= n_train:
                break
            added.append(r)
            train_set.update(np.nonzero(groups == r)[0].tolist())
        if len(train_set) == n:  # the last group taken would leave no test frame: it is tested
            train_set -= set(np.nonzero(groups == added[-1])[0].tolist())
        train = np.asarray(sorted(train_set), np.int64)
        test_idx = np.asarray(sorted(set(range(n)) - train_set), np.int64)
        method = "random"
    return Split(train, test_idx, copies_in_test(groups, train, test_idx), tuple(sorted(ref)), method)


def copies_in_test(groups: np.ndarray, train, test) -> dict[int, int]:
    """The test frames that do not count: test frame -> the frame it copies.

    A test frame copies the first training frame of its group of identical frames
    (:func:`duplicate_groups`), or else the first test frame of its group; the first test frame
    of a group with no training frame counts.

    Args:
        groups: (N,) int64 each frame's group, from :func:`duplicate_groups`.
        train, test: int frame indices.
    """
    train_of: dict[int, int] = {}
    for i in train:
        train_of.setdefault(int(groups[i]), int(i))
    duplicates: dict[int, int] = {}
    first_test: dict[int, int] = {}
    for t in test:
        g = int(groups[t])
        if g in train_of:
            duplicates[int(t)] = train_of[g]
        elif g in first_test:
            duplicates[int(t)] = first_test[g]
        else:
            first_test[g] = int(t)
    return duplicates


def select_frames(names, patterns: str) -> np.ndarray:
    """Indices of the frames whose names match any of comma-separated names or glob patterns.

    ``"run_*,jump_*"`` or ``"walk_003.png,walk_004.png"`` (``train --test-frames``); a pattern
    without an extension also matches the names with one (``run_*`` matches ``run_000.png``).

    Raises:
        InputError: a pattern matches no frame.
    """
    pats = [p.strip() for p in str(patterns).split(",") if p.strip()]
    if not pats:
        raise InputError("--test-frames: give frame names or patterns, comma-separated")
    out = set()
    for pat in pats:
        hit = [i for i, n in enumerate(names) if fnmatch.fnmatchcase(n, pat) or fnmatch.fnmatchcase(Path(n).stem, pat)]
        if not hit:
            raise InputError(f"--test-frames: {pat!r} matches none of the {len(names)} frames "
                             f"(e.g. {', '.join(list(names)[:3])})")
        out.update(hit)
    return np.asarray(sorted(out), np.int64)


def run_split(frames: FrameSet, reference: np.ndarray | None = None, *, seed: int = 0,
              test_frames: str | None = None) -> Split:
    """The split of a run's frames: the one rule ``train`` writes to ``manifest.json`` and the
    studio labels its frames by (``evaluate`` reads the manifest and checks its test frames with
    :func:`copies_in_test`).

    Args:
        frames: the frames on the training canvas.
        reference: (S, S, 3) uint8 the puppet's reference frame on that canvas
            (:func:`~neuralpuppet.data.canvas.reference_on_canvas`), or None.
        seed: ``TrainConfig.seed``.
        test_frames: ``TrainConfig.test_frames`` (``--test-frames``: names or patterns), or None
            for the random 70/30 split over groups of identical frames.

    Raises:
        InputError: as :func:`split_frames` and :func:`select_frames`.
    """
    chosen = select_frames(frames.names, test_frames) if test_frames else None
    return split_frames(frames.images, seed=seed, reference=reference, test=chosen)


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
        duplicates: test frame -> the frame it copies (see :class:`Split`); empty in
            manifests written before the honest split (evaluation checks again).
        reference_frames: the frames that show the puppet's reference.
        split_method: "random" or "chosen".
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
    duplicates: dict = None
    reference_frames: tuple = ()
    split_method: str = "random"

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
    extra = {}
    if isinstance(split, Split):
        extra = {"method": split.method,
                 "duplicates": {frameset.names[t]: frameset.names[o] for t, o in split.duplicates.items()},
                 "reference_frames": [frameset.names[i] for i in split.reference_frames]}
        split = (split.train, split.test)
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
                  "train": train.tolist(), "test": test.tolist(), **extra},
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
        names = list(doc["names"])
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
            duplicates={int(names.index(t)): int(names.index(o)) for t, o in sp.get("duplicates", {}).items()},
            reference_frames=tuple(names.index(f) for f in sp.get("reference_frames", [])),
            split_method=str(sp.get("method", "random")),
        )
    except (KeyError, TypeError, ValueError) as exc:  # ValueError: a listed name not among the frames
        raise InputError(f"{path}: incomplete manifest ({exc.__class__.__name__}: {exc})") from None
