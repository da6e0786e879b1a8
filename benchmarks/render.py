"""Renderer speed (issue 3): forward + backward, batch 16, at 128 and 256; one 1024 forward.

The puppet is the synthetic six-part cartoon of ``neuralpuppet.data.cartoon`` subdivided
to about 800 triangles (the gbot data set is not on this machine), posed in the frames of
``FRAMES``. In the same run a plain pure-torch SoftRas-style soft rasteriser (every pixel
against every triangle, ``neuralpuppet.render.reference.soft_render_reference``) is timed
at 128 x 128 as the reference, one image at a time (its (P x F) intermediates for a batch
of 16 would not fit in memory) on ``--reference-images`` images, scaled to the batch, and
the ratio printed.

    .venv/bin/python benchmarks/render.py [--json] [--repeat 10]

Timings are medians of ``--repeat`` runs after warm-up, float32, all threads torch and numba
are given; on a shared machine they vary with the load of other processes.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from neuralpuppet.render import PuppetRenderer
from neuralpuppet.data.cartoon import FRAMES, make_cartoon_puppet, pose_vertices
from neuralpuppet.render.reference import soft_render_reference


def _median_ms(fn, repeat: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1000.0 * float(np.median(ts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--reference-images", type=int, default=2,
                    help="images of the batch the slow reference renders; its time is scaled to the batch")
    ap.add_argument("--cell", type=float, default=3.2, help="triangle edge in pixels (3.2: ~820 faces)")
    ap.add_argument("--threads", type=int, default=0, help="torch and numba threads (0: all cores)")
    args = ap.parse_args(argv)
    if args.threads:
        import numba

        numba.set_num_threads(args.threads)
        torch.set_num_threads(args.threads)

    p = make_cartoon_puppet(args.cell)
    r = PuppetRenderer(p)
    poses = [pose_vertices(p, *FRAMES[k]) for k in FRAMES]
    B = args.batch
    v0 = torch.tensor(np.stack([poses[i % len(poses)] for i in range(B)]) / 128.0, dtype=torch.float32)
    target = torch.rand(B, 3, 1, 1)

    def fwd_bwd(size):
        v = v0.clone().requires_grad_()
        out = r(v, size)
        loss = ((out.rgb - target) ** 2).mean() + out.mask.mean()
        loss.backward()

    def fwd(size, b):
        with torch.no_grad():
            r(v0[:b], size)

    n_ref = min(B, args.reference_images)

    def reference_fwd_bwd():
        for b in range(n_ref):
            v = v0[b:b + 1].clone().requires_grad_()
            rgb, mask = soft_render_reference(v, r.faces, r.uvs, r.face_layer, r.atlas, 128)
            (((rgb - target[b:b + 1]) ** 2).mean() + mask.mean()).backward()

    res = {
        "faces": int(p.num_faces),
        "vertices": int(p.num_vertices),
        "batch": B,
        "threads_torch": torch.get_num_threads(),
        "threads_numba": __import__("numba").get_num_threads(),
        "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "fwd_bwd_ms_128": _median_ms(lambda: fwd_bwd(128), args.repeat),
        "fwd_bwd_ms_256": _median_ms(lambda: fwd_bwd(256), args.repeat),
        "fwd_ms_128": _median_ms(lambda: fwd(128, B), args.repeat),
        "fwd_ms_1024": _median_ms(lambda: fwd(1024, 1), args.repeat),
        # per-image cost times the batch (each image is independent work for it)
        "reference_fwd_bwd_ms_128": _median_ms(reference_fwd_bwd, 1, warmup=0) * B / n_ref,
        "reference_images_timed": n_ref,
    }
    res["speedup_128"] = res["reference_fwd_bwd_ms_128"] / res["fwd_bwd_ms_128"]
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:26s} {v:.2f}" if isinstance(v, float) else f"{k:26s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
