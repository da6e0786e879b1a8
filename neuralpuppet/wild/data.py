"""From raw footage to the training frames of a run in the wild, and back.

A run in the wild keeps, beside the usual files::

    RUN/wild/crops/       the crops, S x S RGB PNGs: the manifest's frames source, so every
                          later command (fit, evaluate, inbetween, refine) reads them as frames
    RUN/wild/crops.json   the per-frame boxes and original -> canvas transforms (WildCrops)

and ``config.json`` records ``"wild"`` (how the crops were made) and the masked losses.
"""

from __future__ import annotations

import json
import re
import shutil
import tempfile
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from neuralpuppet.data.frames import FrameSet, FrameWarning, load_frames
from neuralpuppet.errors import InputError
from neuralpuppet.utils import run_folder
from neuralpuppet.utils.io import atomic_dir, write_image, write_json
from neuralpuppet.wild.crops import WildCrops, check_boxes, crop_frame, crop_transforms, read_boxes, track_boxes

WILD_DIR = "wild"
CROPS_DIR = "crops"
CROPS_JSON = "crops.json"
#: crops are composited over black, which Eq. 10 compares the rendering over
CROP_BACKGROUND = (0, 0, 0)


def read_raw_frames(source: str | Path, max_frames: int | None = None) -> list[tuple[str, np.ndarray]]:
    """The original frames of a folder, video or GIF, unscaled: [(name, (H, W, 3) uint8 RGB)].

    Frames with transparency are composited over black.
    """
    from neuralpuppet.data.frames import iter_source_frames  # the loader's own reader (folder, video, GIF)

    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FrameWarning)
        for i, (name, frame, _) in enumerate(iter_source_frames(source)):
            if max_frames is not None and i >= max_frames:
                break
            if frame.ndim == 2:
                frame = np.repeat(frame[..., None], 3, axis=2)
            if frame.shape[2] == 4:
                a = frame[..., 3:].astype(np.float32) / 255.0
                frame = np.rint(frame[..., :3] * a).astype(np.uint8)
            out.append((name, np.ascontiguousarray(frame[..., :3])))
    if not out:
        raise InputError(f"{source}: no frames")
    return out


def make_crops(raw: list[tuple[str, np.ndarray]], canvas_size: int, boxes: str | Path | None = None,
               track: str | None = None, on_lost: str = "stop", tracker: str = "csrt", margin: float = 0.05,
               same_scale: bool = True) -> WildCrops:
    """Boxes from a file or a tracker, and the crop transform of every frame.

    Raises:
        InputError: neither or both of ``boxes`` / ``track``; bad boxes (see ``check_boxes``);
            a lost track with ``on_lost="stop"`` (:class:`~neuralpuppet.wild.crops.TrackingLostError`).
    """
    if (boxes is None) == (track is None):
        raise InputError("--in-the-wild needs exactly one of --boxes FILE or --track X,Y,W,H")
    names = [n for n, _ in raw]
    sizes = [(int(f.shape[1]), int(f.shape[0])) for _, f in raw]
    lost: tuple[int, ...] = ()
    if boxes is not None:
        b = check_boxes(read_boxes(boxes), sizes, names, source=str(boxes))
        method, settings = "boxes", {"boxes_file": str(boxes)}
    else:
        res = track_boxes([f for _, f in raw], track, tracker=tracker, on_lost=on_lost, names=names)
        b, lost = res.boxes, res.lost
        method, settings = "track", {"track": str(track), "tracker": tracker, "on_lost": on_lost}
    settings.update({"margin": margin, "same_scale": same_scale, "canvas_size": int(canvas_size)})
    transforms = crop_transforms(b, canvas_size, margin, same_scale)
    return WildCrops(tuple(names), tuple(sizes), b, tuple(transforms), method, lost, settings)


def _crop_name(i: int, name: str) -> str:
    return f"{i:05d}_" + re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).stem)[:60] + ".png"


def crops_load_settings(canvas_size: int) -> dict:
    """``load_frames`` settings that read RUN/wild/crops back exactly (identity canvas transform)."""
    return {"canvas_size": int(canvas_size), "background": list(CROP_BACKGROUND), "fit": "frame", "margin": 0.0}


def prepare_wild_frames(raw: list[tuple[str, np.ndarray]], crops: WildCrops) -> tuple[FrameSet, Callable[[Path], None]]:
    """Crop the frames, and a function that stores the crops in a run folder.

    Returns:
        frames: the crops as a :class:`FrameSet` exactly as ``RUN/wild/crops`` will read back
            (identity transform; their masks are estimated against black and not used by the
            masked losses).
        store: ``store(run_dir)`` writes RUN/wild/crops/ and RUN/wild/crops.json (pass it to
            ``train_deformation(on_created=...)``).
    """
    S = int(crops.settings["canvas_size"])
    tmp = Path(tempfile.mkdtemp(prefix="np_crops_"))
    for i, ((name, frame), t) in enumerate(zip(raw, crops.transforms)):
        write_image(tmp / _crop_name(i, name), crop_frame(frame, t, CROP_BACKGROUND))
    frames = load_frames(tmp, **crops_load_settings(S))

    def store(run_dir: Path) -> None:
        wild = Path(run_dir) / WILD_DIR
        wild.mkdir(parents=True, exist_ok=True)
        with atomic_dir(wild / CROPS_DIR) as d:
            for p in sorted(tmp.iterdir()):
                shutil.copy2(p, Path(d) / p.name)
        write_json(wild / CROPS_JSON, crops.to_dict())
        shutil.rmtree(tmp, ignore_errors=True)

    return frames, store


def puppet_for_crops(puppet, crops: WildCrops):
    """The puppet in crop coordinates.

    A puppet drawn on an original frame (its ``image_size`` is that of the footage) is carried
    into the canvas by the FIRST frame's crop transform (draw the puppet on frame 0); a puppet
    of another size is taken as drawn on a crop already and returned unchanged.
    """
    if tuple(puppet.image_size) != tuple(crops.source_sizes[0]):
        return puppet
    t = crops.transforms[0]
    S = t.canvas_size
    v = (t.to_canvas(puppet.vertices.astype(np.float64))).astype(puppet.vertices.dtype)
    ref = t.apply_image(puppet.reference)
    meta = {**puppet.meta, "wild_reference": {"from_frame": crops.names[0], "transform": t.to_dict()}}
    return replace(puppet, vertices=v, reference=ref, image_size=(S, S), meta=meta)


def load_run_crops(run_dir: str | Path) -> WildCrops | None:
    """RUN/wild/crops.json, or None for a run that is not in the wild."""
    path = Path(run_dir) / WILD_DIR / CROPS_JSON
    if not path.exists():
        return None
    try:
        return WildCrops.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, InputError) as exc:
        raise InputError(f"{path}: cannot read the crops record ({exc})") from None


def is_wild_run(run_dir: str | Path) -> bool:
    cfg = Path(run_dir) / run_folder.CONFIG
    try:
        return "wild" in json.loads(cfg.read_text())
    except (OSError, json.JSONDecodeError):
        return False


def crops_as_images(crops: np.ndarray, device="cpu"):
    """(N, S, S, 3) uint8 crops -> (N, 3, S, S) float32 images in [0, 1] on ``device``, the network's input."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(crops)).permute(0, 3, 1, 2).float().div(255.0).to(device)


def crops_for_images(run_dir: str | Path, paths: list[Path], boxes=None, track=None, on_lost: str = "stop",
                     tracker: str = "csrt", margin: float | None = None):
    """Original frames and their crop transforms for fitting a run in the wild to new images.

    The boxes come from ``boxes`` (a file, one box per image) or ``track`` (tracked from the
    first image); with neither, each image must be one of the run's training frames (by
    name) and its recorded crop is used.

    Returns:
        frames: [(H, W, 3) uint8], transforms: [CanvasTransform], crops: (N, S, S, 3) uint8.

    Raises:
        InputError: an image that is not a training frame when no boxes are given, bad boxes,
            a lost track.
    """
    rec = load_run_crops(run_dir)
    if rec is None:
        raise InputError(f"{run_dir}: not a run in the wild (no {WILD_DIR}/{CROPS_JSON})")
    S = rec.transforms[0].canvas_size
    raw = [read_raw_frames(p, max_frames=1)[0] for p in paths]
    raw = [(str(p), f) for p, (_, f) in zip(paths, raw)]
    if boxes is None and track is None:
        index = {n: i for i, n in enumerate(rec.names)}
        ts = []
        for p in paths:
            i = index.get(Path(p).name)
            if i is None:
                raise InputError(f"{p}: not one of the run's training frames; give its box with --boxes FILE "
                                 f"or --track X,Y,W,H")
            ts.append(rec.transforms[i])
    else:
        m = rec.settings.get("margin", 0.05) if margin is None else margin
        ts = list(make_crops(raw, S, boxes=boxes, track=track, on_lost=on_lost, tracker=tracker, margin=m).transforms)
    frames = [f for _, f in raw]
    crops = np.stack([crop_frame(f, t, CROP_BACKGROUND) for f, t in zip(frames, ts)])
    return frames, ts, crops
