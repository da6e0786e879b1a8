"""Why the worst test frames of the real characters fail (issue 16): look-alike parts fitted the
wrong way round, drawn from runs that ``benchmarks/real.py --work DIR`` trained.

For each character, a few test frames with the default test-time fit: the frame (4x), and for
two parts that look alike (gbot's legs, brawler's gloved hands) the template points of each
part where the fit carries them (dots) and where the rig puts them (rings of the same colour).
The picture goes to ``--images`` (default ``docs/images``) as ``<character>_twins.png``, and
the mean error of each part's points is printed per frame.

    .venv/bin/python benchmarks/real_twins.py --work DIR [--characters gbot,brawler]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
#: per character: the two look-alike parts and the test frames shown
CHOICES = {
    "gbot": (("LeftLeg", "RightLeg"), ("walk_027.png", "run_006.png", "land_hard_004.png")),
    "brawler": (("Brawler_flats_fronthand", "Brawler_flats_backhand"),
                ("attack_013.png", "attackUp_011.png", "run_007.png")),
}
COLOURS = ((230, 40, 40), (30, 110, 230))
ZOOM = 4


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--characters", default="gbot,brawler")
    ap.add_argument("--datasets", type=Path, default=DATASETS)
    ap.add_argument("--images", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "images")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)

    import cv2
    import torch

    torch.set_num_threads(args.threads)
    from neuralpuppet.data.frames import to_tensor
    from neuralpuppet.data.split import read_manifest
    from neuralpuppet.data.truth import load_truth, rig_tracks
    from neuralpuppet.eval.evaluate import locate_template
    from neuralpuppet.geometry.locate import carry_points
    from neuralpuppet.pipeline import Pipeline
    from neuralpuppet.utils.images import contact_sheet, to_uint8
    from neuralpuppet.utils.io import write_image

    args.images.mkdir(parents=True, exist_ok=True)
    for name in [c.strip() for c in args.characters.split(",") if c.strip()]:
        (part_a, part_b), frames = CHOICES[name]
        run = args.work / name / "run"
        pipe = Pipeline(run)
        model, puppet = pipe.model, pipe.model.puppet
        man = read_manifest(run)
        test_names = {man.names[i] for i in man.test}
        frames = [f for f in frames if f in test_names]
        if not frames:
            raise SystemExit(f"{name}: none of {CHOICES[name][1]} is a test frame of this run")
        fs = man.load_frames()
        idx = [fs.names.index(f) for f in frames]
        x, m = to_tensor(fs)
        fit = pipe.fit(x[idx], m[idx]).vertices.detach().cpu().numpy() * model.canvas_size  # (n, V, 2) canvas px
        rig = load_truth(args.datasets / name).rig
        tracks = rig_tracks(rig, count=300)
        parts = np.asarray([puppet.part_names.index(p) for p in tracks.parts])
        ref = rig.index(Path(rig.reference_frame or "rest_000.png").name)
        template = man.transform.to_canvas(tracks.xy[ref])
        S = model.canvas_size
        rest_px = model.rest_pose(1)[0].detach().cpu().numpy().astype(np.float64) * S
        face, bary = locate_template(rest_px, puppet.faces, puppet.face_part, template, parts)
        tiles, labels = [], []
        for j, f in enumerate(frames):
            n = rig.index(f)
            pic = cv2.resize(to_uint8(x[idx[j]]), (S * ZOOM, S * ZOOM), interpolation=cv2.INTER_NEAREST)
            line = [f]
            for colour, part in zip(COLOURS, (part_a, part_b)):
                k = puppet.part_names.index(part)
                sel = np.nonzero((parts == k) & tracks.visible[n] & (face >= 0))[0]
                ours = carry_points(face[sel], bary[sel], puppet.faces, fit[j])
                truth = man.transform.to_canvas(tracks.xy[n, sel])
                err = np.linalg.norm(ours - truth, axis=1)
                line.append(f"{part}: {err.mean():.1f} px")
                for p, q in zip(ours, truth):
                    cv2.circle(pic, tuple(int(round(c * ZOOM - 0.5)) for c in q), 5, colour, 1, cv2.LINE_AA)
                    cv2.circle(pic, tuple(int(round(c * ZOOM - 0.5)) for c in p), 2, colour, -1, cv2.LINE_AA)
            print(f"{name} " + "; ".join(line), file=sys.stderr)
            tiles.append(pic)
            labels.append(f"{f}  red {part_a.replace('Brawler_flats_', '')}, blue {part_b.replace('Brawler_flats_', '')}")
        write_image(args.images / f"{name}_twins.png", contact_sheet(tiles, columns=len(tiles), labels=labels))
        print(f"{name}: {args.images / (name + '_twins.png')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
