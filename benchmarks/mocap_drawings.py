"""Contact sheets of the AnimatedDrawings characters moved by motion capture (issue 35).

Every character of ``animated-drawings/characters`` with every clip, each clip with the
retarget config AnimatedDrawings' own examples pair it with (the fair1 clips with
``fair1_ppf``, ``jumping_jacks`` with ``cmu1_pfp``, ``jesse_dance`` with ``mixamo_fff``),
generated as ``neuralpuppet synth --drawing`` does, one sheet per clip: a row per character,
three frames across (a quarter, half and three quarters of the clip), each cut to the figure
and over a light grey.
Prints the time of each generation and of 100 frames of char1 with ``dab`` at full size.

    .venv/bin/python benchmarks/mocap_drawings.py [--out docs/images] [--datasets DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
#: clip -> (BVH under bvh/, retarget config under config/retarget/), as AnimatedDrawings' examples pair them
CLIPS = {"dab": ("fair1/dab.bvh", "fair1_ppf.yaml"), "jumping": ("fair1/jumping.bvh", "fair1_ppf.yaml"),
         "wave_hello": ("fair1/wave_hello.bvh", "fair1_ppf.yaml"), "zombie": ("fair1/zombie.bvh", "fair1_ppf.yaml"),
         "jumping_jacks": ("cmu1/jumping_jacks.bvh", "cmu1_pfp.yaml"),
         "jesse_dance": ("rokoko/jesse_dance.bvh", "mixamo_fff.yaml")}
CELL = 150  # thumbnail side in pixels


def thumbnail(rgba: np.ndarray, side: int = CELL) -> np.ndarray:
    """(side, side, 3) uint8: the figure (the frame cut to its box and a margin: a clip that
    walks, like zombie, spans a canvas several figures wide) over light grey, in the square."""
    ys, xs = np.nonzero(rgba[..., 3] > 0)
    pad = int(0.08 * max(np.ptp(ys), np.ptp(xs))) + 2
    rgba = rgba[max(ys.min() - pad, 0):ys.max() + pad + 1, max(xs.min() - pad, 0):xs.max() + pad + 1]
    a = rgba.astype(np.float32) / 255.0
    rgb = a[..., :3] * a[..., 3:] + 0.92 * (1.0 - a[..., 3:])
    img = Image.fromarray(np.uint8(np.rint(rgb * 255)))
    img.thumbnail((side, side), Image.LANCZOS)
    out = Image.new("RGB", (side, side), (235, 235, 235))
    out.paste(img, ((side - img.width) // 2, (side - img.height) // 2))
    return np.asarray(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--datasets", type=Path, default=DATASETS)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "images")
    ap.add_argument("--no-timing", action="store_true", help="skip the 100-frame timing")
    args = ap.parse_args(argv)
    from neuralpuppet.data.mocap import ClipSpec, MocapSettings, synthesize_mocap

    ad = args.datasets / "animated-drawings"
    chars = sorted(p for p in (ad / "characters").iterdir() if (p / "char_cfg.yaml").is_file())
    args.out.mkdir(parents=True, exist_ok=True)
    for clip, (bvh, retarget) in CLIPS.items():
        rows = []
        for char in chars:
            t0 = time.perf_counter()
            mc = synthesize_mocap(char, [ClipSpec(str(ad / "bvh" / bvh), str(ad / "config" / "retarget" / retarget))],
                                  MocapSettings(frames=5, max_size=640))
            dt = time.perf_counter() - t0
            print(f"{clip:14s} {char.name}: {len(mc.mesh.faces)} triangles, canvas {mc.canvas.size}, "
                  f"planes {mc.clips[0]['planes']}, {dt:.2f} s", file=sys.stderr)
            rows.append(np.concatenate([thumbnail(mc.rgba[i]) for i in (2, 3, 4)], 1))  # frame 0 is the rest frame
        sheet = Image.fromarray(np.concatenate(rows, 0)).quantize(colors=96, method=Image.Quantize.MEDIANCUT)
        path = args.out / f"mocap_{clip}.png"
        sheet.save(path, optimize=True)
        print(f"wrote {path} ({path.stat().st_size // 1024} KB)", file=sys.stderr)
    if not args.no_timing:
        spec = ClipSpec(str(ad / "bvh" / CLIPS["dab"][0]), str(ad / "config" / "retarget" / CLIPS["dab"][1]))
        synthesize_mocap(ad / "characters" / "char1", [spec], MocapSettings(frames=2))  # warm the kernels
        t0 = time.perf_counter()
        mc = synthesize_mocap(ad / "characters" / "char1", [spec], MocapSettings(frames=100))
        print(f"char1 dab: 100 frames at {mc.canvas.size[0]}x{mc.canvas.size[1]} generated in "
              f"{time.perf_counter() - t0:.2f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
