"""A trained puppet driven by an unseen motion-capture clip, against a plain ARAP deformation
of the drawing by the same targets (issue 35, section 3).

The run: an AnimatedDrawings character moved by one clip (``synth --drawing``, default char1
by ``dab`` with ``fair1_ppf``, 48 frames), its puppet built from ``rest_000.png`` and its label
map, a short training (default 300 steps on the 64 px canvas, batch 8, no limb search, no pose
augmentation: minutes on a CPU). Then ``neuralpuppet animate`` moves it by another clip
(default ``jumping_jacks`` with ``cmu1_pfp``), warm-started and, for the jitter, cold-started,
and prints per method: the mean distance of the joints to their targets (frame pixels of the
synth's frames), the jitter (mean ||v_{t+1} - 2 v_t + v_{t-1}|| of the vertices, frame pixels;
the targets' own second difference beside it, the motion's share of it), and seconds per frame.
The side-by-side picture goes to ``docs/images/animate_<char>_<clip>.png``.

    .venv/bin/python benchmarks/animate.py [--chars char1,char2,char3,char4] [--run RUN] [--work DIR] [--frames 48]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "animated-drawings"
IMAGES = Path(__file__).resolve().parents[1] / "docs" / "images"


def build_run(work: Path, char: str, clip: str, retarget: str, frames: int, steps: int) -> Path:
    """synth --drawing, puppet build, train (each skipped when its output is there)."""
    from neuralpuppet.cli import main

    synth, puppet, run = work / f"{char}_synth", work / f"{char}_puppet", work / f"{char}_run"
    if not (synth / "ground_truth.json").is_file():
        assert main(["synth", "--drawing", str(DATASETS / "characters" / char), "--bvh", str(DATASETS / "bvh" / clip),
                     "--retarget", str(DATASETS / "config" / "retarget" / retarget), "--frames", str(frames),
                     "--out", str(synth), "--force"]) == 0
    if not (puppet / "puppet.json").is_file():
        gt = json.loads((synth / "ground_truth.json").read_text())
        order = ",".join(p["name"] for p in sorted(gt["parts"], key=lambda p: int(p["label"])))
        assert main(["puppet", "build", "--image", str(synth / "frames" / "rest_000.png"), "--parts",
                     str(synth / "masks" / "rest_000.png"), "--order", order, "--out", str(puppet), "--force"]) == 0
    if not (run / "checkpoint.pt").is_file():
        t0 = time.perf_counter()
        assert main(["train", "--puppet", str(puppet), "--frames", str(synth / "frames"), "--out", str(run), "--size", "64",
                     "--steps", str(steps), "--batch-size", "8", "--search-at", "none", "--pose-augment", "0",
                     "--preview-every", str(steps), "--checkpoint-every", str(steps), "--quiet"]) == 0
        print(f"trained {steps} steps in {time.perf_counter() - t0:.0f} s")
    return run


def animate_one(run: Path, char: str, a, cold: bool) -> dict:
    """``neuralpuppet animate`` warm-started (with the ARAP baseline) and, when ``cold``, cold-started."""
    from neuralpuppet.cli import main as cli

    base = ["animate", str(run), "--bvh", str(DATASETS / "bvh" / a.clip), "--retarget",
            str(DATASETS / "config" / "retarget" / a.retarget), "--drawing", str(DATASETS / "characters" / char),
            "--frames", str(a.frames), "--steps", str(a.steps), "--force"]
    stats = {}
    passes = [("warm", ["--format", "gif"])]
    if cold:
        passes.append(("cold", ["--format", "png", "--cold-start", "--no-baseline"]))
    for name, extra in passes:
        out = a.work / f"{char}_animate_{name}"
        assert cli([*base, *extra, "--out", str(out)]) == 0
        stats[name] = json.loads((out / "animate.json").read_text())["stats"]
    return stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=None, help="a trained run of the first of --chars (default: build one in --work)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/animate-bench"))
    ap.add_argument("--chars", default="char1", help="comma-separated characters; the picture is of the first, "
                    "and only the first is also cold-started")
    ap.add_argument("--train-clip", default="fair1/dab.bvh")
    ap.add_argument("--train-retarget", default="fair1_ppf.yaml")
    ap.add_argument("--train-frames", type=int, default=48)
    ap.add_argument("--train-steps", type=int, default=300)
    ap.add_argument("--clip", default="cmu1/jumping_jacks.bvh")
    ap.add_argument("--retarget", default="cmu1_pfp.yaml")
    ap.add_argument("--frames", type=int, default=48, help="frames of the animated clip, evenly over its range")
    ap.add_argument("--steps", type=int, default=20, help="Gauss-Newton iterations per frame")
    ap.add_argument("--no-picture", action="store_true", help="do not write docs/images")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-started pass")
    a = ap.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    chars = [c.strip() for c in a.chars.split(",") if c.strip()]
    clip = Path(a.clip).stem
    print(f"trained on {Path(a.train_clip).stem} ({a.train_steps} steps), animated by {clip} ({a.frames} frames); "
          "frame px = pixels of the synth's frames")
    rows = []
    for i, char in enumerate(chars):
        run = a.run if (i == 0 and a.run) else build_run(a.work, char, a.train_clip, a.train_retarget, a.train_frames,
                                                         a.train_steps)
        stats = animate_one(run, char, a, cold=i == 0 and not a.no_cold)
        w, r = stats["warm"]["ours"], stats["warm"]["arap"]
        rows.append(f"| {char} | ours, warm start | {w['mean_distance_frame_px']:.2f} | {w['jitter_frame_px']:.2f} | "
                    f"{w['seconds_per_frame']:.3f} |")
        if "cold" in stats:
            c = stats["cold"]["ours"]
            rows.append(f"| {char} | ours, cold start | {c['mean_distance_frame_px']:.2f} | {c['jitter_frame_px']:.2f} | "
                        f"{c['seconds_per_frame']:.3f} |")
        rows.append(f"| {char} | ARAP of the drawing | {r['mean_distance_frame_px']:.2f} | {r['jitter_frame_px']:.2f} | "
                    f"{r['seconds_per_frame']:.3f} |")
        rows.append(f"| {char} | (the targets themselves) | | {stats['warm']['targets']['jitter_frame_px']:.2f} | |")
        if i == 0 and not a.no_picture:
            IMAGES.mkdir(parents=True, exist_ok=True)
            picture = IMAGES / f"animate_{char}_{clip}.png"
            shutil.copy(a.work / f"{char}_animate_warm" / "compare.png", picture)
            print(f"wrote {picture}")
        print("\n".join(["| character | method | joints to targets (px) | jitter (px) | s / frame |",
                         "|---|---|---|---|---|", *rows]), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
