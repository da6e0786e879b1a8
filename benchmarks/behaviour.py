"""A fingerprint of the pipeline's behaviour, to check that a refactor changes nothing.

Through the command line, on cpu with one thread: a tiny synth character (12 frames, 64 px),
its puppet, a short deformation run that goes through the limb search, the pose augmentation
and the joints' review, a short refinement stage, a fit of three frames with the default
test-time fit (the search), and an evaluation (flow baselines, no DAE). Writes to OUT:

    deform_history.json   the deformation stage's loss history (from RUN/checkpoint.pt)
    refine_history.json   the refinement stage's (RUN/refine/checkpoint.pt)
    fit.json              the fit's vertices
    results.json          the evaluation's figures

(every wall-clock time left out). The limb search runs once in training (at step 102),
the joints are reviewed at step 36, and the fit and the evaluation use the search.

Run it before and after a change and compare the folders byte for byte::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/behaviour.py /tmp/before
    ... change ...
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/behaviour.py /tmp/after
    cmp /tmp/before/deform_history.json /tmp/after/deform_history.json   (and the others)

About three minutes on one core.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch


def _np(*args: str) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "neuralpuppet", *args], check=True, env=env,
                   stdout=subprocess.DEVNULL)


def _history(checkpoint: Path) -> list:
    """The stage's loss history, its wall-clock times left out."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=True)
    history = ck["history"]
    return _strip_times(json.loads(history) if isinstance(history, str) else history)


def _strip_times(doc):
    if isinstance(doc, dict):
        return {k: _strip_times(v) for k, v in doc.items()
                if not (k.endswith("_s") or k.endswith("seconds") or k in ("timing", "created", "date", "version"))}
    if isinstance(doc, list):
        return [_strip_times(v) for v in doc]
    return doc


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    out = Path(argv[0])
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        _np("synth", "--out", str(t / "ch"), "--frames", "12", "--size", "64", "--seed", "0")
        _np("puppet", "build", "--image", str(t / "ch/reference.png"), "--parts", str(t / "ch/parts"),
            "--out", str(t / "pup"), "--canvas-size", "64")
        _np("train", "--puppet", str(t / "pup"), "--frames", str(t / "ch/frames"), "--out", str(t / "run"),
            "--stage", "all", "--size", "64", "--steps", "120", "--refine-steps", "4", "--batch-size", "4",
            "--search-at", "0.85", "--pose-augment", "2", "--preview-every", "1000", "--checkpoint-every", "1000",
            "--seed", "0", "--quiet")
        frames = sorted((t / "ch/frames").glob("*.png"))[:3]
        _np("fit", str(t / "run"), *map(str, frames), "--out", str(t / "fit"), "--fit-steps", "3")
        _np("evaluate", str(t / "run"), "--out", str(t / "eval"), "--no-dae", "--fit-steps", "3", "--pair-limit", "6",
            "--quiet")
        docs = {"deform_history.json": _history(t / "run/checkpoint.pt"),
                "refine_history.json": _history(t / "run/refine/checkpoint.pt"),
                "fit.json": json.loads((t / "fit/fit.json").read_text()),
                "results.json": _strip_times(json.loads((t / "eval/results.json").read_text()))}
        for name, doc in docs.items():  # the temporary folder's name left out too
            (out / name).write_text(json.dumps(doc, indent=1, sort_keys=True).replace(str(t), "TMP"))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
