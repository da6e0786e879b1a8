"""The run folder: the one place that names its files and writes and reads its checkpoints.

A run of ``neuralpuppet train`` is a folder::

    RUN/config.json        the deformation stage's settings (model, train, loss, transform, puppet hash)
    RUN/manifest.json      the frames and the split (:mod:`neuralpuppet.data.split`)
    RUN/checkpoint.pt      the deformation stage's weights, optimiser, RNG states, history
    RUN/joints.json        the frames' review of the joints (:mod:`neuralpuppet.deform.joints`)
    RUN/progress.json      where a training stage is (step, steps, seconds, recent losses): for live views
    RUN/puppet/            a copy of the puppet
    RUN/refine/            the refinement stage: checkpoint.pt, config.json, losses.json, previews

Both stages' checkpoints are dicts of tensors and plain values, tagged
``{"format": "neuralpuppet.<stage>.checkpoint", "version": N}``, written atomically (a temporary
file renamed into place, so a kill leaves the previous one) and read with ``weights_only=True``
(:func:`~neuralpuppet.utils.io.load_tensors`), with one-line errors.
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
from pathlib import Path

import numpy as np
import torch

from neuralpuppet.errors import CheckpointError
from neuralpuppet.utils.io import atomic_path, load_tensors

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
MANIFEST = "manifest.json"
JOINTS = "joints.json"
PUPPET_DIR = "puppet"
REFINE_DIR = "refine"
LOSSES = "losses.json"
PROGRESS = "progress.json"
#: the most loss records :func:`write_progress` keeps (evenly thinned, the latest always in)
PROGRESS_POINTS = 400


def checkpoint_format(stage: str) -> str:
    """The format tag of a stage's checkpoint: ``neuralpuppet.deform.checkpoint``, ..."""
    return f"neuralpuppet.{stage}.checkpoint"


def rng_state(gen: torch.Generator) -> dict:
    """Every RNG a training step draws from (torch's global one, the sampler ``gen``, numpy's and
    Python's), as tensors and JSON strings: loadable with ``torch.load(weights_only=True)``."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "sampler": gen.get_state(),
        "numpy": json.dumps([name, keys.tolist(), int(pos), int(has_gauss), float(cached)]),
        "python": json.dumps(random.getstate(), default=list),
    }


def set_rng_state(state: dict, gen: torch.Generator) -> None:
    """Restore what :func:`rng_state` saved. Also reads the refinement checkpoints of the
    release before, which kept numpy's state as tensors and the sampler as ``data``."""
    torch.set_rng_state(state["torch"])
    gen.set_state(state["sampler"] if "sampler" in state else state["data"])
    if isinstance(state["numpy"], str):
        name, keys, pos, has_gauss, cached = json.loads(state["numpy"])
    else:  # the refinement stage's older encoding
        n = state["numpy"]
        name, keys, pos, has_gauss, cached = "MT19937", n["keys"].numpy(), n["pos"], n["has_gauss"], n["cached_gaussian"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    py = json.loads(state["python"]) if isinstance(state["python"], str) else state["python"]
    version, internal, gauss = py
    random.setstate((version, tuple(internal), gauss))


def write_progress(run_dir: Path, stage: str, state: str, step: int, steps: int, seconds: float,
                   history: list[dict], keys: tuple[str, ...] = ("total", "rec")) -> Path:
    """Write ``RUN/progress.json`` atomically: where a training stage is, for a live view.

    Args:
        state: "running", "done" or "stopped".
        step: optimisation steps done of ``steps``; seconds: training time so far.
        history: the stage's loss records (dicts with "step" and ``keys``); at most
            :data:`PROGRESS_POINTS` of them are written, evenly thinned.

    The estimate of the time left is the mean time per step of this run so far.
    """
    from neuralpuppet.utils.io import write_json

    n = len(history)
    keep = history if n <= PROGRESS_POINTS else [history[round(i * (n - 1) / (PROGRESS_POINTS - 1))]
                                                  for i in range(PROGRESS_POINTS)]
    per_step = seconds / step if step else None
    doc = {"stage": stage, "state": state, "step": int(step), "steps": int(steps), "seconds": round(float(seconds), 2),
           "eta_seconds": None if per_step is None else round(per_step * max(0, steps - step), 1),
           "keys": list(keys),
           "losses": [[int(r["step"])] + [round(float(r[k]), 6) if k in r else None for k in keys] for r in keep]}
    return write_json(Path(run_dir) / PROGRESS, doc)


def save_checkpoint(path: Path, stage: str, version: int, state: dict) -> Path:
    """Write ``state`` tagged with the stage's format and ``version`` to ``path``, atomically."""
    state = {"format": checkpoint_format(stage), "version": version, **state}
    with atomic_path(path) as tmp:
        try:
            torch.save(state, tmp)
        except RuntimeError as exc:
            # torch's zip writer reports a full disk as a RuntimeError of its own ("unexpected pos
            # ..."), without an errno: an OSError of the disk's, where the disk has not room for it
            if shutil.disk_usage(tmp.parent).free > _tensor_bytes(state) + 2 ** 20:
                raise
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp)) from exc
    return Path(path)


def _tensor_bytes(obj) -> int:
    """Bytes of the tensors in ``obj`` (dicts, lists and tuples of them walked)."""
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(_tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_tensor_bytes(v) for v in obj)
    return 0


def load_checkpoint(path: Path, stage: str, version: int, map_location="cpu", missing: str | None = None,
                    aliases: tuple[str, ...] = ()) -> dict:
    """A stage's checkpoint, checked: it exists, unpickles safely, has the stage's format tag
    (or one of ``aliases``, tags of earlier releases) and ``version``.

    Raises:
        CheckpointError: in one line naming the file (``missing``: the message when there is none).
    """
    path = Path(path)
    what = {"deform": "deformation", "refine": "refinement"}.get(stage, stage)
    if not path.exists():
        raise CheckpointError(f"{path}: {missing or f'no {what} checkpoint here'}")
    state = load_tensors(path, map_location)
    if not isinstance(state, dict) or state.get("format") not in (checkpoint_format(stage), *aliases):
        raise CheckpointError(f"{path}: not a neuralpuppet {what} checkpoint")
    if state.get("version") != version:
        raise CheckpointError(f"{path}: {what} checkpoint version {state.get('version')}, expected {version}")
    return state
