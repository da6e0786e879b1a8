"""Tables 1 and 2 end to end on a procedural character at 128 x 128 (issue 7).

Runs the commands a user would, in a work folder: ``neuralpuppet synth`` (``--frames``
frames, ground truth beside them), ``puppet build`` from its reference frame and part
masks, ``train`` (``--steps`` deformation steps; ``--refine-steps`` > 0 also trains the
refinement stage), then ``evaluate`` (the DAE gets the same number of steps and batch
size), and prints Table 1 and Table 2 (or the whole results.json with ``--json``).

    .venv/bin/python benchmarks/evaluate.py [--steps 1500] [--refine-steps 0] [--work DIR] [--json]

The default ``--steps`` is meant to take about 10 minutes of training on two shared CPU
cores; the report lands in ``WORK/report`` (a temporary folder unless ``--work``).
Everything runs on ``--threads`` torch / OpenCV threads (default 1).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=1500, help="deformation training steps (default 1500)")
    ap.add_argument("--refine-steps", type=int, default=0, help="refinement training steps (0: no refinement stage)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--frames", type=int, default=70)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--effects", default="", help="synth effects, e.g. shading,redraw")
    ap.add_argument("--dae-steps", type=int, default=None, help="default: --steps (the same budget)")
    ap.add_argument("--no-dae", action="store_true")
    ap.add_argument("--pair-limit", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--work", type=Path, default=None, help="keep everything here (default: a temporary folder)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import cv2
    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    from neuralpuppet.cli import main as cli

    work = args.work or Path(tempfile.mkdtemp(prefix="np-eval-"))
    if args.work is not None and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    quiet = ["--quiet"]

    def call(argv_):
        print("$ neuralpuppet " + " ".join(argv_), file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        if cli(argv_) != 0:
            raise SystemExit(f"failed: neuralpuppet {' '.join(argv_)}")
        return time.perf_counter() - t0

    times = {}
    synth = ["synth", "--out", str(work / "char"), "--frames", str(args.frames), "--size", str(args.size),
             "--seed", str(args.seed), "--random-phases"] + (["--effects", args.effects] if args.effects else [])
    times["synth"] = call(synth)
    times["puppet"] = call(["puppet", "build", "--image", str(work / "char" / "reference.png"),
                            "--parts", str(work / "char" / "parts"), "--out", str(work / "puppet")])
    stage = "all" if args.refine_steps > 0 else "deform"
    train = ["train", "--puppet", str(work / "puppet"), "--frames", str(work / "char" / "frames"),
             "--out", str(work / "run"), "--size", str(args.size), "--steps", str(args.steps),
             "--batch-size", str(args.batch_size), "--stage", stage, "--seed", str(args.seed),
             "--preview-every", str(max(1, args.steps // 4)), "--checkpoint-every", str(max(1, args.steps // 4)),
             "--device", args.device, *quiet]
    if args.refine_steps > 0:
        train += ["--refine-steps", str(args.refine_steps)]
    times["train"] = call(train)
    ev = ["evaluate", str(work / "run"), "--out", str(work / "report"), "--pair-limit", str(args.pair_limit),
          "--device", args.device, *quiet]
    ev += ["--no-dae"] if args.no_dae else ["--dae-steps", str(args.dae_steps or args.steps)]
    times["evaluate"] = call(ev)

    results = json.loads((work / "report" / "results.json").read_text())
    results["benchmark"] = {"steps": args.steps, "refine_steps": args.refine_steps, "batch_size": args.batch_size,
                            "frames": args.frames, "size": args.size, "seed": args.seed, "effects": args.effects,
                            "threads": args.threads, "wall_s": times, "work": str(work)}
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    from neuralpuppet.eval.report import markdown_tables

    print(markdown_tables(results))
    print("wall time (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items()))
    print(f"report: {work / 'report' / 'report.html'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
