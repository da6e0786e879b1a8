"""Interactive page speed (issue 10): one drag update end to end against a running server.

Starts ``neuralpuppet serve`` in a subprocess on a free loopback port (against ``--run RUN``,
or a run trained briefly here on the shipped demo character at 128 x 128: latency depends on
the network's size, not on how well it is trained), opens a session on a frame, pins a point
of the front-most part and times ``--requests`` drag requests that move the pin round a
circle, each one the page's: request, latent solve (``DRAG_STEPS`` iterations, warm-started
from the previous z), render, PNG, JSON response, read and decoded here. Also timed: the same
with the vertex-space solve beside it, and the release ("settle", 50 iterations).

    .venv/bin/python benchmarks/serve.py [--run RUN] [--requests 60] [--threads 1] [--json]

The key the issue asks for is ``drag_roundtrip_ms`` (median; ``drag_roundtrip_p90_ms``
beside it). On a shared machine the numbers move with the load of other processes: the
load average is reported with them.
"""

from __future__ import annotations

import argparse
import http.client
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def train_demo_run(out: Path, steps: int, size: int) -> Path:
    """A briefly trained run of the shipped demo character (the deformation stage only)."""
    import contextlib

    from neuralpuppet.cli import main
    from neuralpuppet.data.assets import demo_character_dir

    char = demo_character_dir()
    for argv in (["puppet", "build", "--image", str(char / "reference.png"), "--parts", str(char / "parts"),
                  "--out", str(out / "puppet")],
                 ["train", "--puppet", str(out / "puppet"), "--frames", str(char / "frames"), "--out", str(out / "run"),
                  "--size", str(size), "--steps", str(steps), "--preview-every", str(steps),
                  "--checkpoint-every", str(steps), "--quiet"]):
        with contextlib.redirect_stdout(sys.stderr):  # stdout is for the JSON
            rc = main(argv)
        if rc != 0:
            raise SystemExit(f"benchmark setup failed: neuralpuppet {' '.join(argv)}")
    return out / "run"


class Client:
    """Keep-alive JSON over http.client (what a browser's fetch does on one connection)."""

    def __init__(self, port: int):
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)

    def call(self, method: str, path: str, body=None):
        data = None if body is None else json.dumps(body).encode()
        headers = {"Content-Type": "application/json"} if data is not None else {}
        self.conn.request(method, path, body=data, headers=headers)
        r = self.conn.getresponse()
        payload = r.read()
        if r.status != 200:
            raise SystemExit(f"{method} {path}: {r.status} {payload[:300]!r}")
        return json.loads(payload), len(payload)


def start_server(run: Path, threads: int) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, "-m", "neuralpuppet", "serve", str(run), "--port", "0", "--threads", str(threads)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    port, lines = None, []
    deadline = time.time() + 300
    while time.time() < deadline:
        line = proc.stderr.readline()
        if not line:
            if proc.poll() is not None:
                raise SystemExit("the server exited:\n" + "".join(lines))
            continue
        lines.append(line)
        if "open http://" in line:
            port = int(line.split("open http://", 1)[1].split("/", 1)[0].rsplit(":", 1)[1])
            break
    if port is None:
        proc.kill()
        raise SystemExit("the server did not print its URL:\n" + "".join(lines))
    # keep draining its stderr so it never blocks on a full pipe
    threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
    return proc, port


def _stats(ts: list[float]) -> dict:
    a = np.asarray(ts) * 1000.0
    return {"median": round(float(np.median(a)), 2), "p90": round(float(np.percentile(a, 90)), 2),
            "mean": round(float(a.mean()), 2), "max": round(float(a.max()), 2)}


def drag_series(cl: Client, sid: str, pid: str, centre, n: int, radius: float, **extra) -> tuple[list, list, list]:
    """n drag requests round a circle; returns (roundtrip s, server ms, solve ms)."""
    import base64

    rt, srv, solve = [], [], []
    for i in range(n):
        a = 2 * math.pi * i / max(n, 1)
        target = [centre[0] + radius * math.cos(a), centre[1] + radius * math.sin(a)]
        t = time.perf_counter()
        j, _ = cl.call("POST", f"/api/sessions/{sid}/drag", {"targets": {pid: target}, **extra})
        base64.b64decode(j["rendered"].split(",", 1)[1])  # what the page does before drawing
        rt.append(time.perf_counter() - t)
        srv.append(j["server_ms"])
        solve.append(j["solve_ms"])
    return rt, srv, solve


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, default=None, help="a trained run (default: train one briefly here)")
    ap.add_argument("--train-steps", type=int, default=10, help="steps of the brief training (default 10)")
    ap.add_argument("--size", type=int, default=128, help="canvas of the brief training (default 128)")
    ap.add_argument("--requests", type=int, default=60, help="timed drag requests (default 60)")
    ap.add_argument("--radius", type=float, default=6.0, help="radius of the dragged circle, canvas px")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the server (default 1)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="np-bench-serve-") as tmp:
        t0 = time.perf_counter()
        run = args.run or train_demo_run(Path(tmp), args.train_steps, args.size)
        train_s = time.perf_counter() - t0 if args.run is None else None
        proc, port = start_server(run, args.threads)
        try:
            cl = Client(port)
            info, _ = cl.call("GET", "/api/info")
            S = info["canvas_size"]
            frame = info["frames"][0]["index"]
            doc, _ = cl.call("POST", "/api/sessions", {"frame": frame})
            sid = doc["id"]
            faces, vp = np.asarray(info["faces"]), np.asarray(info["vertex_part"])
            fpart = vp[faces[:, 0]]
            v = np.asarray(doc["vertices"])
            centre = None
            for f in np.nonzero(fpart == fpart.max())[0]:  # a face of the front-most part to pin
                c = v[faces[f]].mean(0)
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
                conn.request("POST", f"/api/sessions/{sid}/pins", body=json.dumps({"x": c[0], "y": c[1]}),
                             headers={"Content-Type": "application/json"})
                r = conn.getresponse()
                body = json.loads(r.read())
                conn.close()
                if r.status == 200:
                    centre, pid = c, body["id"]
                    break
            if centre is None:
                raise SystemExit("could not pin a point of the front-most part")
            drag_series(cl, sid, pid, centre, 5, args.radius)  # warm-up (allocations, caches)
            rt, srv_ms, solve = drag_series(cl, sid, pid, centre, args.requests, args.radius)
            n_cmp = max(10, args.requests // 3)
            rt_cmp, srv_cmp, _ = drag_series(cl, sid, pid, centre, n_cmp, args.radius, vertex_space=True)
            rt_settle, _, _ = drag_series(cl, sid, pid, centre, 5, args.radius, steps=info["defaults"]["settle_steps"])
            _, size = cl.call("POST", f"/api/sessions/{sid}/drag", {"targets": {pid: list(centre)}})
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()

    d, c, s = _stats(rt), _stats(rt_cmp), _stats(rt_settle)
    out = {
        "drag_roundtrip_ms": d["median"], "drag_roundtrip_p90_ms": d["p90"], "drag_roundtrip_max_ms": d["max"],
        "drag_server_ms": round(float(np.median(srv_ms)), 2), "drag_solve_ms": round(float(np.median(solve)), 2),
        "drag_steps": info["defaults"]["drag_steps"], "drag_response_bytes": size,
        "compare_roundtrip_ms": c["median"], "compare_roundtrip_p90_ms": c["p90"],
        "compare_server_ms": round(float(np.median(srv_cmp)), 2),
        "settle_roundtrip_ms": s["median"], "settle_steps": info["defaults"]["settle_steps"],
        "requests": args.requests, "canvas_size": S, "num_vertices": info["num_vertices"],
        "run": str(args.run) if args.run else f"demo character, trained {args.train_steps} steps here",
        "train_seconds": None if train_s is None else round(train_s, 1), "server_threads": args.threads,
        "cpu_count": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2),
    }
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"drag update at {S} x {S} ({out['drag_steps']} latent iterations): median {d['median']:.1f} ms, "
              f"p90 {d['p90']:.1f} ms, max {d['max']:.1f} ms over {args.requests} requests "
              f"(server {out['drag_server_ms']:.1f} ms, of which solve {out['drag_solve_ms']:.1f} ms)")
        print(f"with the vertex-space solve beside: median {c['median']:.1f} ms, p90 {c['p90']:.1f} ms")
        print(f"release (settle, {out['settle_steps']} iterations): median {s['median']:.1f} ms")
        print(f"load average {out['load_average_1min']} on {out['cpu_count']} cores; server threads {args.threads}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
