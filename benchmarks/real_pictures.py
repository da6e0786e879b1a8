"""Pictures of the applications on the real characters (issue 16, item 5), from runs that
``benchmarks/real.py --work DIR`` trained.

For each character, with the commands a user would run on its run folder:

* ``inbetween`` between two test frames of different animations (``--steps 6``): the contact
  sheet (rendered, generated, nearest training frame);
* ``deform``: a hand of a test frame dragged (the latent solve beside the vertex-space one);
* ``correspond``: points of one test frame carried to a test frame of another animation,
  drawn with the ground truth's positions of the same points for comparison.

The pictures go to ``--images`` (default ``docs/images``) as ``<character>_inbetween.png``,
``<character>_drag.png`` and ``<character>_correspond.png``.

    .venv/bin/python benchmarks/real_pictures.py --work DIR [--characters gbot,brawler]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
#: per character: the two test animations to in-between and correspond, and the part to drag
CHOICES = {"gbot": ("walk", "jump", "LeftArm"), "brawler": ("idle", "attack", "Brawler_flats_fronthand")}


def _call(cli, argv) -> None:
    print("$ neuralpuppet " + " ".join(argv), file=sys.stderr, flush=True)
    if cli(argv) != 0:
        raise SystemExit(f"failed: neuralpuppet {' '.join(argv)}")


def _test_frame(names, test, animation: str) -> str:
    pick = [names[i] for i in test if names[i].startswith(animation + "_")]
    if not pick:
        raise SystemExit(f"no test frame of the {animation} animation")
    return pick[len(pick) // 2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--characters", default="gbot,brawler")
    ap.add_argument("--datasets", type=Path, default=DATASETS)
    ap.add_argument("--images", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "images")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from neuralpuppet.cli import main as cli
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.data.truth import load_truth, rig_tracks
    from neuralpuppet.puppet.model import load_puppet
    from neuralpuppet.utils.io import read_image, write_image

    args.images.mkdir(parents=True, exist_ok=True)
    for name in [c.strip() for c in args.characters.split(",") if c.strip()]:
        run = args.work / name / "run"
        frames = args.datasets / name / "frames"
        out = args.work / name / "apps"
        if out.exists():
            shutil.rmtree(out)
        man = read_manifest(run)
        anim_a, anim_b, drag_part = CHOICES[name]
        fa, fb = _test_frame(man.names, man.test, anim_a), _test_frame(man.names, man.test, anim_b)
        # in-between two test frames of different animations
        _call(cli, ["inbetween", str(run), str(frames / fa), str(frames / fb), "--steps", "6", "--out",
                    str(out / "inbetween"), "--format", "png,gif"])
        shutil.copy(out / "inbetween" / "contact.png", args.images / f"{name}_inbetween.png")
        # drag a hand of frame A: the fitted hand's far end, 12 canvas px up and out
        _call(cli, ["fit", str(run), str(frames / fa), "--out", str(out / "fit")])
        fit = json.loads((out / "fit" / "fit.json").read_text())["frames"][0]
        puppet = load_puppet(run / "puppet")
        v = np.asarray(fit["vertices_image_px"])
        k = puppet.part_names.index(drag_part)
        centres = v[puppet.faces[puppet.face_part == k]].mean(1)
        src = centres[np.argmax(np.linalg.norm(centres - v.mean(0), axis=1))]
        step = 12.0 / fit["transform"]["scale"]  # 12 canvas pixels in the frame's pixels
        dst = src + step * np.array([0.7, -0.7])
        _call(cli, ["deform", str(run), str(frames / fa), "--drag", f"{src[0]:.1f},{src[1]:.1f}:{dst[0]:.1f},{dst[1]:.1f}",
                    "--out", str(out / "drag")])
        shutil.copy(out / "drag" / "compare.png", args.images / f"{name}_drag.png")
        # correspondences A -> B, with the truth of the same points
        truth = load_truth(args.datasets / name)
        tracks = rig_tracks(truth.rig, count=60)
        ia, ib = truth.rig.index(fa), truth.rig.index(fb)
        vis = np.nonzero(tracks.visible[ia] & tracks.visible[ib])[0][::3][:16]
        pts = [f"{x:.1f},{y:.1f}" for x, y in tracks.xy[ia, vis]]
        _call(cli, ["correspond", str(run), str(frames / fa), str(frames / fb), "--points", *pts,
                    "--out", str(out / "correspond"), "--json"])
        pic = read_image(out / "correspond" / "correspond.png", "RGB").copy()
        doc = json.loads((out / "correspond" / "correspond.json").read_text())
        _mark_truth(pic, doc, tracks.xy[ib, vis], man.transform, pic.shape[1])
        write_image(args.images / f"{name}_correspond.png", pic)
        print(f"{name}: {fa} -> {fb}; pictures in {args.images}", file=sys.stderr)
    return 0


def _mark_truth(pic: np.ndarray, doc: dict, truth_b_px: np.ndarray, transform, width: int) -> None:
    """Small black rings where the ground truth puts each point in B (right panel)."""
    import cv2

    S = doc["canvas_size"]
    gap = 8  # as `neuralpuppet correspond` lays out A | B
    panel = (width - gap) // 2
    k = panel / S
    for p in truth_b_px:
        c = transform.to_canvas(np.asarray(p, float)[None])[0] * k
        cv2.circle(pic, (int(round(c[0] - 0.5)) + panel + gap, int(round(c[1] - 0.5))), max(3, int(k * 1.5)),
                   (0, 0, 0), 1, lineType=cv2.LINE_AA)


if __name__ == "__main__":
    raise SystemExit(main())
