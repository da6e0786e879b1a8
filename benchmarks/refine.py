"""Appearance refinement (issue 6, paper section 3.3): does G(x_rend) get closer to the frames?

For each character: build its puppet, train the deformation network on the 70/30 split at
128 x 128, freeze it, train the refinement cGAN (Eq. 5 and 6) on the renderings of the fitted
training frames, then on the *test* frames compare

- ``l2_rendered``: mean L2 (Euclidean distance over pixels and channels, 8-bit images in
  0..255; the same unit as ``neuralpuppet evaluate``'s Table 1) between the rendering of the fitted puppet
  and the frame;
- ``l2_generated``: the same for the refined frame G(x_rend);
- ``ratio`` = l2_generated / l2_rendered (the paper's Table 1: 695 / 776 = 0.90; target 0.85);
  these three use the fits of ``--fit`` (default ``search``: the network followed by the limb
  search, ``neuralpuppet fit --fit-mode search``); the same with the prefix ``network_`` use the
  network's prediction alone (``neuralpuppet fit``'s default). G is the same in both, trained
  on the renderings of the network's fits of the training frames;
- ``train_seconds``: wall-clock training of the refinement stage; ``deform_seconds`` that of
  the deformation stage before it.

Characters: procedural characters whose frames carry appearance effects a warp of one
texture cannot express (shading, outline width, a redrawn face, a squashed head). By default
the effects follow the pose, as an animator's do (``SynthConfig.effects_follow_pose``): G sees
only the rendering of the fitted pose, so effects drawn at random per frame cannot be
predicted from its input at all (``synth-random`` measures that case). cute-girl from
``../shared/datasets`` is not on this machine; a second procedural character (another seed,
shading and a redrawn face) stands in so that two different characters are measured.

A contact sheet (input | rendered | generated | |error| rendered | |error| generated) of test
frames is written per character into the output folder.

    .venv/bin/python benchmarks/refine.py [--json] [--characters synth-all,synth-face]
        [--deform-steps 3000] [--refine-steps 600] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from neuralpuppet.utils.images import contact_sheet
from neuralpuppet.data.frames import load_frames, to_tensor
from neuralpuppet.data.split import read_manifest
from neuralpuppet.data.synth import SynthConfig, parse_effects, synthesize, write_character
from neuralpuppet.deform.losses import LossWeights
from neuralpuppet.deform.fit_settings import FitSettings
from neuralpuppet.deform.model import DeformConfig
from neuralpuppet.utils.images import to_uint8
from neuralpuppet.deform.train import TrainConfig, train_deformation
from neuralpuppet.eval.tables import l2_metrics
from neuralpuppet.pipeline import render_fits, train_refine_stage
from neuralpuppet.puppet.build import BuildSettings
from neuralpuppet.refine.config import RefineConfig
from neuralpuppet.refine.stage import refine_images
from neuralpuppet.utils.io import write_image

# name -> (character seed, effects, effects follow the pose, description)
CHARACTERS = {
    "synth-all": (0, "shading,outline,redraw,squash", True, "procedural, all appearance effects, set by the pose"),
    "synth-face": (3, "shading,redraw", True, "procedural (second seed), shading and a redrawn face, set by the pose"),
    "synth-random": (0, "shading,outline,redraw,squash", False, "procedural, all effects drawn at random per frame"),
}


def run_character(name: str, args, out_root: Path) -> dict:
    seed, effects, follow, description = CHARACTERS[name]
    S = args.size
    char = synthesize(SynthConfig(frames=args.frames, size=S, seed=seed, effects=parse_effects(effects),
                                  effects_follow_pose=follow, random_phases=True))
    puppet = char.build_puppet(BuildSettings(target_edge_px=8.0))
    root = out_root / name
    char_dir = write_character(char, root / "character", force=True)
    frames = load_frames(char_dir / "frames", canvas_size=S)
    run_dir = root / "run"
    tc = TrainConfig(steps=args.deform_steps, preview_every=max(1, args.deform_steps // 4),
                     checkpoint_every=max(1, args.deform_steps // 4))
    deform = train_deformation(puppet, frames, run_dir, DeformConfig(canvas_size=S), tc, LossWeights(),
                               frames_source=str(char_dir / "frames"), frames_load={"canvas_size": S},
                               progress=not args.json)
    rc = RefineConfig(steps=args.refine_steps, preview_interval=max(1, args.refine_steps // 6),
                      checkpoint_interval=max(1, args.refine_steps // 6))
    t = time.perf_counter()
    refine = train_refine_stage(run_dir, rc, progress=not args.json)
    train_seconds = time.perf_counter() - t

    # the held-out frames: never seen by either network
    test = read_manifest(run_dir).test
    x, m = to_tensor(frames)
    x, m = x[test], m[test]
    truth = to_uint8(x)  # (N, S, S, 3) uint8, the unit of evaluate's Table 1
    figures = {}
    for prefix, how in (("network_", "network"), ("", args.fit)):
        rendered, _ = render_fits(deform.model, x, m, fit=FitSettings("none", 0) if how == "network"
                                  else FitSettings(how, args.search_steps))
        generated = refine_images(refine.generator, rendered)
        l2_r = l2_metrics(to_uint8(rendered), truth)
        l2_g = l2_metrics(to_uint8(generated), truth)
        figures.update({prefix + "l2_rendered": float(l2_r["l2"].mean()), prefix + "l2_generated": float(l2_g["l2"].mean()),
                        prefix + "ratio": float(l2_g["l2"].mean() / l2_r["l2"].mean()),
                        prefix + "mse_ratio": float(l2_g["mse"].mean() / l2_r["mse"].mean()),
                        prefix + "frames_improved": float((l2_r["l2"] > l2_g["l2"]).mean())})

    # contact sheet: the test frames with the largest gain first
    gain = l2_r["l2"] - l2_g["l2"]
    order = np.argsort(-gain)[: args.sheet_rows]
    tiles, labels = [], []
    for i in order:
        err_r = (rendered[i] - x[i]).abs().mul(3)
        err_g = (generated[i] - x[i]).abs().mul(3)
        tiles += list(to_uint8(torch.stack([x[i], rendered[i], generated[i], err_r, err_g])))
        labels += [f"input {test[i]}", f"rendered {l2_r['l2'][i]:.1f}", f"generated {l2_g['l2'][i]:.1f}",
                   "|err| x3", "|err| x3"]
    sheet = root / "refine_contact_sheet.png"
    write_image(sheet, contact_sheet(tiles, columns=5, labels=labels))
    return {
        "character": f"{name}: {description}; {args.frames} frames, {S} px, effects {effects}",
        "test_frames": int(len(test)),
        "fit": args.fit,
        **figures,
        "train_seconds": train_seconds,
        "deform_seconds": deform.train_seconds,
        "deform_steps": args.deform_steps,
        "refine_steps": args.refine_steps,
        "train_l1_rendered": refine.l1_rendered,
        "train_l1_generated": refine.l1_generated,
        "contact_sheet": str(sheet),
        "run_dir": str(run_dir),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--characters", default="synth-all,synth-face",
                    help=f"comma-separated, from {', '.join(CHARACTERS)}")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--deform-steps", type=int, default=3000)
    ap.add_argument("--refine-steps", type=int, default=600)
    ap.add_argument("--fit", choices=("search", "vertices", "z", "network"), default="search",
                    help="how the test frames are fitted for the headline figures (network figures are always added)")
    ap.add_argument("--search-steps", type=int, default=30, help="test-time fit steps of --fit")
    ap.add_argument("--sheet-rows", type=int, default=8)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="keep runs and sheets here (default: a temporary folder)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.characters.split(",") if n.strip()]
    unknown = [n for n in names if n not in CHARACTERS]
    if unknown:
        ap.error(f"unknown character(s) {', '.join(unknown)} (choose from {', '.join(CHARACTERS)})")
    shared = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "cute-girl"
    note = None if shared.is_dir() else f"cute-girl is not on this machine ({shared} missing): not measured"
    out_root = args.out or Path(tempfile.mkdtemp(prefix="refine_bench_"))
    results = {n: run_character(n, args, out_root) for n in names}
    if args.json:
        print(json.dumps({"characters": results, "note": note}))
        return 0
    print(f"{'character':<14}{'fit':<9}{'L2 rendered':>13}{'L2 generated':>14}{'ratio':>8}{'improved':>10}"
          f"{'refine s':>10}{'deform s':>10}")
    for n, r in results.items():
        for prefix, how in (("", r["fit"]), ("network_", "network")):
            print(f"{n:<14}{how:<9}{r[prefix + 'l2_rendered']:>13.1f}{r[prefix + 'l2_generated']:>14.1f}"
                  f"{r[prefix + 'ratio']:>8.3f}{r[prefix + 'frames_improved']:>10.0%}{r['train_seconds']:>10.0f}"
                  f"{r['deform_seconds']:>10.0f}")
    for n, r in results.items():
        print(f"{r['character']}; contact sheet {r['contact_sheet']}")
    if note:
        print(note)
    return 0


if __name__ == "__main__":
    sys.exit(main())
