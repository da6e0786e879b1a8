"""Pictures of the applications on the real characters (issue 16, item 5), from runs that
``benchmarks/real.py --work DIR`` trained.

For each character, with the commands a user would run on its run folder:

* ``inbetween`` between two test frames of different animations (``--steps 6``): the contact
  sheet (rendered, generated, nearest training frame);
* ``deform``: a hand of a test frame dragged (the latent solve beside the vertex-space one);
* ``correspond``: points of one test frame carried to a test frame of another animation,
  drawn with the ground truth's positions of the same points for comparison;
* ``twins``: why the worst test frames fail: for two parts that look alike (gbot's legs,
  brawler's gloved hands), on a few test frames with the default test-time fit, each part's
  template points where the fit carries them (dots) and where the rig puts them (rings of
  the same colour); each part's mean error per frame is printed.

The pictures go to ``--images`` (default ``docs/images``) as ``<character>_inbetween.png``,
``<character>_drag.png``, ``<character>_correspond.png`` and ``<character>_twins.png``.

    .venv/bin/python benchmarks/real_pictures.py --work DIR [--characters gbot,brawler] [--pictures twins]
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
#: per character: the two look-alike parts and the test frames of the twins picture
TWINS = {
    "gbot": (("LeftLeg", "RightLeg"), ("walk_027.png", "run_006.png", "land_hard_004.png")),
    "brawler": (("Brawler_flats_fronthand", "Brawler_flats_backhand"),
                ("attack_013.png", "attackUp_011.png", "run_007.png")),
}
PICTURES = ("inbetween", "drag", "correspond", "twins")
TWIN_COLOURS = ((230, 40, 40), (30, 110, 230))
ZOOM = 4  # the twins picture's upscale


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
    ap.add_argument("--pictures", default=",".join(PICTURES), help="comma-separated subset of " + ",".join(PICTURES))
    args = ap.parse_args(argv)
    wanted = {p.strip() for p in args.pictures.split(",") if p.strip()}
    if wanted - set(PICTURES):
        raise SystemExit(f"--pictures: unknown {sorted(wanted - set(PICTURES))}, expected a subset of {PICTURES}")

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
        if "inbetween" in wanted:  # in-between two test frames of different animations
            _call(cli, ["inbetween", str(run), str(frames / fa), str(frames / fb), "--steps", "6", "--out",
                        str(out / "inbetween"), "--format", "png,gif"])
            shutil.copy(out / "inbetween" / "contact.png", args.images / f"{name}_inbetween.png")
        if "drag" in wanted:  # drag a hand of frame A: the fitted hand's far end, 12 canvas px up and out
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
        if "correspond" in wanted:  # correspondences A -> B, with the truth of the same points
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
        if "twins" in wanted:
            _twins(name, run, args.datasets, args.images)
        print(f"{name}: pictures in {args.images}", file=sys.stderr)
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


def _twins(name: str, run: Path, datasets: Path, images: Path) -> None:
    """The twins picture (module doc): look-alike parts on a few test frames, ours and the rig's."""
    import cv2

    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.data.truth import load_truth, rig_tracks
    from neuralpuppet.eval.evaluate import excluded_test_frames, locate_template, reference_on_canvas
    from neuralpuppet.geometry.locate import carry_points
    from neuralpuppet.pipeline import Pipeline, render_fits
    from neuralpuppet.utils.images import contact_sheet, to_uint8
    from neuralpuppet.utils.io import write_image

    (part_a, part_b), frames = TWINS[name]
    pipe = Pipeline(run)
    model, puppet = pipe.model, pipe.model.puppet
    man = read_manifest(run)
    test_names = {man.names[i] for i in man.test}
    frames = [f for f in frames if f in test_names]
    if not frames:
        raise SystemExit(f"{name}: none of {TWINS[name][1]} is a test frame of this run")
    fs = man.load_frames()
    x, m = to_tensor(fs)
    S = model.canvas_size
    # the honest test frames fitted in evaluate's batches, as evaluate fits them (a fit's
    # near-ties can fall the other way in another batch), then the picture's frames picked
    bg = tuple(int(c) for c in fs.background)
    excluded = excluded_test_frames(man, fs, reference_on_canvas(puppet, model.transform, model.source_size, bg))
    every = [int(t) for t in man.test if int(t) not in excluded]
    fit_all = render_fits(model, x[every], m[every])[1].detach().cpu().numpy() * S  # (T, V, 2) canvas px
    idx = [fs.names.index(f) for f in frames]
    if any(i not in every for i in idx):
        raise SystemExit(f"{name}: a frame of {frames} copies another and is not scored")
    fit = fit_all[[every.index(i) for i in idx]]
    rig = load_truth(datasets / name).rig
    tracks = rig_tracks(rig, count=300)
    parts = np.asarray([puppet.part_names.index(p) for p in tracks.parts])
    template = man.transform.to_canvas(tracks.xy[rig.index(Path(rig.reference_frame or "rest_000.png").name)])
    rest_px = model.rest_pose(1)[0].detach().cpu().numpy().astype(np.float64) * S
    face, bary = locate_template(rest_px, puppet.faces, puppet.face_part, template, parts)
    tiles, labels = [], []
    for j, f in enumerate(frames):
        n = rig.index(f)
        pic = cv2.resize(to_uint8(x[idx[j]]), (S * ZOOM, S * ZOOM), interpolation=cv2.INTER_NEAREST)
        line = [f]
        for colour, part in zip(TWIN_COLOURS, (part_a, part_b)):
            sel = np.nonzero((parts == puppet.part_names.index(part)) & tracks.visible[n] & (face >= 0))[0]
            ours = carry_points(face[sel], bary[sel], puppet.faces, fit[j])
            truth = man.transform.to_canvas(tracks.xy[n, sel])
            line.append(f"{part}: {np.linalg.norm(ours - truth, axis=1).mean():.1f} px")
            for p, q in zip(ours, truth):
                cv2.circle(pic, tuple(int(round(c * ZOOM - 0.5)) for c in q), 5, colour, 1, cv2.LINE_AA)
                cv2.circle(pic, tuple(int(round(c * ZOOM - 0.5)) for c in p), 2, colour, -1, cv2.LINE_AA)
        print(f"{name} " + "; ".join(line), file=sys.stderr)
        tiles.append(pic)
        short = [p.replace("Brawler_flats_", "") for p in (part_a, part_b)]
        labels.append(f"{f}  red {short[0]}, blue {short[1]}")
    write_image(images / f"{name}_twins.png", contact_sheet(tiles, columns=len(tiles), labels=labels))


if __name__ == "__main__":
    raise SystemExit(main())
