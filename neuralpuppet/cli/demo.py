"""`neuralpuppet demo`: the whole pipeline, end to end, on the character the project ships.

It runs the same commands a user would (build the puppet, show it, train both stages, fit
the test frames), so what the demo shows is what the commands do.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from neuralpuppet.cli.options import add_device_option


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="run the whole pipeline on the shipped demo character",
                       description="Build the shipped character's puppet, train the deformation and refinement "
                       "networks briefly, fit the test frames and in-between two of them; pictures go to --out.")
    p.add_argument("--out", type=Path, default=Path("demo-output"),
                   help="output folder, new, empty or an earlier demo's (replaced) (default demo-output)")
    p.add_argument("--steps", type=int, default=2000, help="deformation training steps (default 2000)")
    p.add_argument("--refine-steps", type=int, default=100, help="refinement training steps (default 100; 0 skips the stage)")
    p.add_argument("--size", type=int, default=128, help="training canvas (default 128)")
    add_device_option(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
    return p


def _step(title: str) -> None:
    print(f"\n== {title}", file=sys.stderr)


def run(args) -> int:
    from neuralpuppet.cli import main
    from neuralpuppet.data.assets import demo_character_dir
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.errors import NeuralPuppetError
    from neuralpuppet.utils.io import check_output_folder, write_output_marker

    char = demo_character_dir()
    out: Path = args.out
    if check_output_folder(out, "demo", force=True, inputs=[char]):  # an earlier demo's output is replaced
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    write_output_marker(out, "demo")
    t0 = time.perf_counter()
    quiet = ["--quiet"] if args.quiet else []

    def call(argv: list[str]) -> None:
        print("$ neuralpuppet " + " ".join(argv), file=sys.stderr)
        rc = main(argv)
        if rc != 0:
            raise NeuralPuppetError(f"demo step failed: neuralpuppet {' '.join(argv)} (exit {rc})")

    _step("1/7 build the layered puppet from the reference frame and its part masks (paper 3.1)")
    call(["puppet", "build", "--image", str(char / "reference.png"), "--parts", str(char / "parts"),
          "--out", str(out / "puppet")])
    call(["puppet", "show", str(out / "puppet"), "--out", str(out / "puppet_preview.png")])

    _step("2/7 train the deformation network through the differentiable renderer (paper 3.2)")
    stage = "all" if args.refine_steps > 0 else "deform"
    train = ["train", "--puppet", str(out / "puppet"), "--frames", str(char / "frames"), "--out", str(out / "run"),
             "--stage", stage, "--size", str(args.size), "--steps", str(args.steps),
             "--preview-every", str(max(1, args.steps // 4)), "--checkpoint-every", str(max(1, args.steps // 4)),
             "--device", args.device, *quiet]
    if args.refine_steps > 0:
        _step("   ... then the appearance refinement network on the frozen fits (paper 3.3)")
        train += ["--refine-steps", str(args.refine_steps)]
    call(train)

    _step("3/7 fit the held-out test frames")
    manifest = read_manifest(out / "run")
    test_files = [str(char / "frames" / manifest.names[i]) for i in manifest.test]
    call(["fit", str(out / "run"), *test_files, "--out", str(out / "fit"), "--device", args.device])

    _step("4/7 in-between two test frames by interpolating their latent codes (paper 4.1)")
    call(["inbetween", str(out / "run"), test_files[0], test_files[-1], "--steps", "8", "--out", str(out / "inbetween"),
          "--format", "png,gif,sheet", "--device", args.device])

    _step("5/7 drag a hand of a test frame to a new place: constrained deformation over z (paper 4.2)")
    src = _drag_point(out / "puppet", out / "fit" / "fit.json")
    dst = (src[0] + 12.0, src[1] - 10.0)
    call(["deform", str(out / "run"), test_files[0], "--drag", f"{src[0]:.1f},{src[1]:.1f}:{dst[0]:.1f},{dst[1]:.1f}",
          "--out", str(out / "deform")])

    _step("6/7 export the puppet with the in-between as glTF 2.0, Spine 4.2 and a Godot 4 scene")
    for fmt, dst in (("gltf", out / "export" / "demo.glb"), ("spine", out / "export" / "spine"),
                     ("godot", out / "export" / "godot")):
        call(["export", str(out / "run"), "--format", fmt, "--out", str(dst), "--name", "demo", "--poses",
              str(out / "inbetween" / "inbetween.json"), "--interpolation", "linear", "--device", args.device])

    _step("7/7 done")
    print(f"demo finished in {time.perf_counter() - t0:.0f} s. Look at:\n"
          f"  {out / 'puppet_preview.png'}   the puppet: parts, mesh, joints, atlas\n"
          f"  {out / 'run' / 'preview_latest.png'}   training preview: input | rendering | wireframe\n"
          f"  {out / 'run' / 'losses.png'}   loss curves\n"
          + (f"  {out / 'run' / 'refine' / 'preview.png'}   refinement: input | rendered | generated\n" if args.refine_steps > 0 else "")
          + f"  {out / 'fit' / 'sheet.png'}   fits of the test frames\n"
          f"  {out / 'inbetween' / 'inbetween.gif'}   an in-between animation (contact.png: with nearest training frames)\n"
          f"  {out / 'deform' / 'compare.png'}   a dragged hand: input | latent solve | vertex-space solve\n"
          f"  {out / 'export'}   the puppet and the in-between for engines: demo.glb, spine/, godot/",
          file=sys.stderr)
    return 0


def _drag_point(puppet_dir: Path, fit_json: Path) -> tuple[float, float]:
    """A point on the front hand (or the front-most part) of the first fitted frame, image pixels.

    The centroid of one of the part's triangles, from the fitted vertices: always on the drawing.
    """
    import json

    import numpy as np

    from neuralpuppet.puppet.model import load_puppet

    puppet = load_puppet(puppet_dir)
    v = np.asarray(json.loads(fit_json.read_text())["frames"][0]["vertices_image_px"])
    names = list(puppet.part_names)
    part = names.index("arm_r_lower") if "arm_r_lower" in names else len(names) - 1
    faces = puppet.faces[puppet.face_part == part]
    centres = v[faces].mean(1)
    far = centres[np.argmax(np.linalg.norm(centres - centres.mean(0), axis=1))]  # the hand end of the limb
    return float(far[0]), float(far[1])
