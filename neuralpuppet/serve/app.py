"""The web application behind ``neuralpuppet serve``: a trained run, posed by hand.

State is small and in memory. A *session* is one image on the run's canvas (a run frame
or an upload) with its fit z_0 = E(x), v_0 = D(z_0), the user's pins and the current pose
(z, v). Every solve calls the applications: :func:`~neuralpuppet.apps.constrain.
constrained_deformation` (warm-started from the previous z, iterations capped while
dragging), :func:`~neuralpuppet.apps.constrain.vertex_space_deformation` for the side by
side comparison, :func:`~neuralpuppet.apps.inbetween.inbetween` /
:func:`~neuralpuppet.apps.inbetween.interpolate_latents`,
:func:`~neuralpuppet.apps.correspond.correspond_frames` and the writers of
:mod:`neuralpuppet.apps.export`.

Coordinates on the wire are canvas pixels (x right, y down, 0..S), images are PNGs
(base64 in JSON, or ``image/png`` bodies). Errors are JSON ``{"error": "..."}`` with a 4xx
status (5xx only for a bug, and 507 for a full disk). Downloads are named by
:func:`~neuralpuppet.serve.http.attachment` (RFC 5987 for names outside ASCII).

Safety: frames are addressed by index, sessions and sequences by server-made ids, never by
path; uploads are raw image bodies of at most :data:`MAX_UPLOAD_BYTES`, decoded by Pillow
only (PNG, JPEG, WebP, BMP, GIF; at most :data:`MAX_UPLOAD_PIXELS`), and re-encoded as PNG
under a server-made name in the server's temporary folder; exports are written there and
deleted once sent. The run's frames are read once, at start-up, from its manifest. The HTTP
plumbing this page shares with the start screen (:mod:`neuralpuppet.serve.studio`) is in
:mod:`neuralpuppet.serve.http`.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import threading
import time
import uuid
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from neuralpuppet.errors import InputError, NeuralPuppetError
from neuralpuppet.serve.http import (LOOPBACK_HOSTS, MAX_JSON_BYTES, MAX_UPLOAD_BYTES, MAX_UPLOAD_PIXELS,  # noqa: F401
                                     UPLOAD_FORMATS, attachment, b64 as _b64, decode_upload, error as _error,
                                     header_name,
                                     host_name, install_common, json_response as _json, png as _png, read_limited,
                                     safe_label as _safe_label)

STATIC_DIR = Path(__file__).with_name("static")
#: most iterations of the latent solve per drag update (Gauss-Newton, 3-5 ms each at 128 px on one core)
DRAG_STEPS = 10
#: iterations of the vertex-space solve per drag update (it restarts from the fit each time)
DRAG_VERTEX_STEPS = 20
MAX_SESSIONS, MAX_SEQUENCES, MAX_PINS, MAX_INBETWEEN_FRAMES = 64, 8, 32, 129
#: the most pixels (frames x width x height) one export may hold: 129 frames at 512 px fit,
#: 1024 px allows 38 (an 8-key, 17-step GIF at 1024 px took 68 s and 5.8 GB)
MAX_EXPORT_PIXELS = 40_000_000


# ---------------------------------------------------------------------------------------------
# request bodies
# ---------------------------------------------------------------------------------------------
class NewSession(BaseModel):
    frame: int = Field(ge=0, description="index of a run frame")


class NewPin(BaseModel):
    x: float
    y: float


class Drag(BaseModel):
    targets: dict[str, tuple[float, float]] = Field(default_factory=dict,
                                                    description="pin id -> target (canvas px); others keep theirs")
    steps: int = Field(DRAG_STEPS, ge=0, le=500)
    vertex_space: bool = False
    vertex_steps: int = Field(DRAG_VERTEX_STEPS, ge=1, le=500)
    image: str = Field("rendered", pattern="^(rendered|none)$")
    alpha_reg: float = Field(25.0, ge=0, le=1e4)
    alpha_joints: float = Field(50.0, ge=0, le=1e4)


class Inbetween(BaseModel):
    keys: list[str] = Field(min_length=2, max_length=8, description="session ids of the keyframes, in order")
    steps: int = Field(8, ge=0, le=64)
    pose: str = Field("fit", pattern="^(fit|current)$",
                      description="fit: z = E(x) of each keyframe image; current: each session's posed z")


class Correspond(BaseModel):
    a: str
    b: str
    points: list[tuple[float, float]] = Field(min_length=1, max_length=64, description="points of A, canvas px")


# ---------------------------------------------------------------------------------------------
# state
# ---------------------------------------------------------------------------------------------
@dataclass
class Pin:
    """A control point: face and barycentric coordinates on the mesh, and its target (canvas px)."""

    face: torch.Tensor  # (1,) int64
    bary: torch.Tensor  # (1, 3) float32
    target: tuple[float, float]


@dataclass
class Session:
    """One image on the canvas and its pose.

    image (1, 3, S, S), mask (1, 1, S, S); z0 (1, Z), v0 (1, V, 2) the fit; z, vertices the
    current (dragged) pose; vertex_space (1, V, 2) the latest vertex-space solve or None.
    """

    id: str
    name: str
    frame: int | None
    image: torch.Tensor
    mask: torch.Tensor
    z0: torch.Tensor
    v0: torch.Tensor
    z: torch.Tensor
    vertices: torch.Tensor
    vertex_space: torch.Tensor | None = None
    pins: OrderedDict = field(default_factory=OrderedDict)
    next_pin: int = 1
    #: how well the fit explains the image (:meth:`Explanation.record
    #: <neuralpuppet.deform.explained.Explanation.record>`)
    explained: dict | None = None


class _Store(OrderedDict):
    """Least recently used first; the oldest entry goes past ``limit``."""

    def __init__(self, limit: int, what: str):
        super().__init__()
        self.limit, self.what = limit, what

    def put(self, key, value):
        self[key] = value
        self.move_to_end(key)
        while len(self) > self.limit:
            self.popitem(last=False)

    def get_or_404(self, key):
        if key not in self:
            raise HTTPException(404, f"no {self.what} {key!r} (the server keeps the latest {self.limit}; "
                                     f"it may have restarted)")
        self.move_to_end(key)
        return self[key]


def _px(vertices: torch.Tensor, S: int) -> list:
    """(1, V, 2) or (V, 2) normalised -> nested list of canvas px, 2 decimals."""
    return np.round(vertices.detach().reshape(-1, 2).cpu().numpy().astype(np.float64) * S, 2).tolist()


class Server:
    """The run, its frames, the sessions and sequences, and one lock around the model."""

    def __init__(self, run_dir, tmp_dir: Path, device: str = "cpu"):
        from neuralpuppet.pipeline import Pipeline

        self.run_dir = Path(run_dir)
        self.pipe = Pipeline(self.run_dir, device=device)
        self.model = self.pipe.model
        self.S = self.model.canvas_size
        self.tmp = Path(tmp_dir)
        self.lock = threading.Lock()
        self.sessions = _Store(MAX_SESSIONS, "session")
        self.sequences = _Store(MAX_SEQUENCES, "in-between sequence")
        self._frame_png: dict[int, bytes] = {}
        self.frames = None
        self.frames_error = None
        self.train = np.zeros(0, np.int64)
        self._flag_limit: float | None = None
        try:
            own = self.pipe.run_frames()
            self.frames, self.images, self.masks, self.train = own.frameset, own.images, own.masks, own.train
        except NeuralPuppetError as exc:  # uploads still work; the page says why there are no frames
            self.frames_error = str(exc)

    # -- model work (call with the lock held) ---------------------------------------------------
    def flag_limit(self) -> float:
        """The run's limit for frames its puppet cannot explain, from the frames already loaded
        (:func:`~neuralpuppet.deform.explained.training_limit`; the absolute limit without them)."""
        from neuralpuppet.deform.explained import flag_limit, training_limit

        if self._flag_limit is None:
            self._flag_limit = (flag_limit(None) if self.frames is None
                                else training_limit(self.model, self.images, self.masks, self.train))
        return self._flag_limit

    def warm_up(self) -> None:
        """Compile the renderer's kernels, run each solve once, so the first drag is not slow (~1.5 s), and
        find the run's flag limit, so the first fit is not slower than the next."""
        from neuralpuppet.apps.constrain import constrained_deformation, locate_controls, vertex_space_deformation

        m = self.model
        with self.lock:
            z = torch.zeros(1, m.model_config.latent_dim, device=m.device)
            with torch.no_grad():
                v = m.network.decode(z)
                self.rendered(v)
            self.flag_limit()
            faces = np.asarray(m.puppet.faces)
            top = int(np.argmax(np.asarray(m.puppet.face_part)))  # a face of the front-most part
            p = v[0, faces[top]].mean(0).cpu().numpy() * self.S
            try:
                c = locate_controls(m, v[0], p[None])
            except InputError:  # the centroid of a sliver can miss: no warm solve then
                return
            t = torch.as_tensor(p[None] / self.S, dtype=torch.float32, device=m.device)
            constrained_deformation(m, z, c, t, steps=2)
            vertex_space_deformation(m, v, c, t, steps=2)

    def rendered(self, vertices: torch.Tensor) -> np.ndarray:
        """(1, V, 2) -> (S, S, 3) uint8 over the run's background."""
        from neuralpuppet.utils.images import to_uint8

        with torch.no_grad():
            return to_uint8(self.model.render(vertices).rgb)[0]

    def generated(self, vertices: torch.Tensor) -> np.ndarray | None:
        from neuralpuppet.utils.images import to_uint8

        if self.pipe.generator is None:
            return None
        return to_uint8(self.pipe.from_vertices(vertices).generated)[0]

    def new_session(self, name: str, frame: int | None, image: torch.Tensor, mask: torch.Tensor) -> Session:
        from neuralpuppet.deform.explained import explain_fits

        fit = self.pipe.fit(image, mask)
        explained = explain_fits(self.model, fit.vertices, image, mask, self.flag_limit()).record(0)
        sid = uuid.uuid4().hex[:12]
        s = Session(sid, name, frame, image, mask, fit.z, fit.vertices, fit.z.clone(), fit.vertices.clone(),
                    explained=explained)
        self.sessions.put(sid, s)
        return s

    def session_doc(self, s: Session, images: bool = True) -> dict:
        from neuralpuppet.utils.images import to_uint8

        doc = {"id": s.id, "name": s.name, "frame": s.frame, "fit_vertices": _px(s.v0, self.S),
               "vertices": _px(s.vertices, self.S), "pins": self.pins_doc(s),
               "vertex_space": None if s.vertex_space is None else _px(s.vertex_space, self.S),
               "explained": s.explained}
        if images:
            doc["input"] = _b64(to_uint8(s.image)[0])
            doc["rendered"] = _b64(self.rendered(s.vertices))
        return doc

    def pins_doc(self, s: Session) -> list[dict]:
        from neuralpuppet.apps.constrain import Controls, control_positions

        out = []
        for pid, p in s.pins.items():
            c = Controls(p.face, p.bary)
            at = control_positions(self.model.renderer.faces, c, s.vertices)[0, 0] * self.S
            out.append({"id": pid, "target": [round(p.target[0], 2), round(p.target[1], 2)],
                        "at": [round(float(at[0]), 2), round(float(at[1]), 2)]})
        return out


# ---------------------------------------------------------------------------------------------
# the application
# ---------------------------------------------------------------------------------------------
def create_app(run_dir, device: str = "cpu", tmp_dir=None, warm_up: bool = True,
               max_upload_bytes: int = MAX_UPLOAD_BYTES,
               allowed_hosts: tuple[str, ...] | None = LOOPBACK_HOSTS, title: str | None = None) -> FastAPI:
    """The FastAPI application serving ``run_dir``.

    Args:
        run_dir: a trained run (``neuralpuppet train``).
        tmp_dir: folder for uploads and exports; default a fresh temporary folder, removed
            when the application shuts down.
        warm_up: render once at start-up (compiles the renderer's kernels).
        max_upload_bytes: upload size limit.
        allowed_hosts: the host names a request's ``Host`` header may name (any port);
            default the loopback names, so that a web page the user visits cannot reach the
            server through DNS rebinding (its requests carry the attacker's host name).
            None: any host (``serve --host`` on a public address).
        title: the name the page shows (default the run folder's name).
    """
    own_tmp = tmp_dir is None
    tmp = Path(tempfile.mkdtemp(prefix="neuralpuppet-serve-")) if own_tmp else Path(tmp_dir)
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        srv = Server(run_dir, tmp, device)
        if warm_up:
            srv.warm_up()
    except BaseException:  # a run that does not load leaves no empty folder behind
        if own_tmp:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    from contextlib import asynccontextmanager

    @asynccontextmanager
    async def lifespan(_app):
        yield
        if own_tmp:
            shutil.rmtree(tmp, ignore_errors=True)

    app = FastAPI(title="neuralpuppet", docs_url=None, redoc_url=None, openapi_url=None, lifespan=lifespan)
    app.state.server = srv

    install_common(app, allowed_hosts, lambda path: max_upload_bytes if path.endswith("/upload") else MAX_JSON_BYTES)

    # -- page ---------------------------------------------------------------------------------
    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    _run_routes(app, srv, max_upload_bytes, title)
    _session_routes(app, srv, max_upload_bytes)
    _pin_routes(app, srv)
    _drag_routes(app, srv)
    _session_image_routes(app, srv)
    _inbetween_routes(app, srv)
    _correspond_routes(app, srv)
    return app


def own_size(srv: Server) -> int | None:
    """The canvas's side in the pixels of the run's own frames (S / the frames' fitting scale,
    within the export sizes): pictures out at the character's own size. None without frames."""
    from neuralpuppet.apps.highres import MAX_SIZE, MIN_SIZE

    scale = getattr(getattr(srv.frames, "transform", None), "scale", None)
    if not scale:
        return None
    return int(min(MAX_SIZE, max(MIN_SIZE, round(srv.S / float(scale)))))


def _run_routes(app: FastAPI, srv: Server, max_upload_bytes: int, title: str | None) -> None:
    """GET /api/info (the run, its mesh, frames and limits) and the run's frames as PNGs."""
    S, model = srv.S, srv.model

    # -- run ----------------------------------------------------------------------------------
    @app.get("/api/info")
    def info():
        from neuralpuppet.apps.export import ffmpeg_available
        from neuralpuppet.serve.jobs import undertrained
        from neuralpuppet.utils.images import part_colours

        pz = model.puppet
        frames = []
        if srv.frames is not None:
            train = set(srv.train.tolist())
            frames = [{"index": i, "name": n, "split": "train" if i in train else "test"}
                      for i, n in enumerate(srv.frames.names)]
        return {"run": title or srv.run_dir.name, "canvas_size": S, "num_vertices": int(pz.num_vertices),
                "faces": np.asarray(pz.faces).tolist(), "vertex_part": np.asarray(pz.vertex_part).tolist(),
                "part_names": list(pz.part_names), "part_colours": part_colours(len(pz.part_names)).tolist(),
                "joints": np.asarray(pz.joints).tolist(), "has_generator": srv.pipe.generator is not None,
                "frames": frames, "frames_error": srv.frames_error, "max_upload_bytes": max_upload_bytes,
                "upload_formats": list(UPLOAD_FORMATS), "ffmpeg": ffmpeg_available(),
                "undertrained": undertrained(srv.run_dir), "own_size": own_size(srv),
                "defaults": {"drag_steps": DRAG_STEPS, "settle_steps": 50, "vertex_steps": DRAG_VERTEX_STEPS,
                             "alpha_reg": 25.0, "alpha_joints": 50.0}}

    @app.get("/api/frames/{index}.png")
    def frame_png(index: int):
        if srv.frames is None:
            raise HTTPException(404, f"the run's frames are not available: {srv.frames_error}")
        if not 0 <= index < len(srv.frames):
            raise HTTPException(404, f"no frame {index}: the run has frames 0..{len(srv.frames) - 1}")
        if index not in srv._frame_png:
            srv._frame_png[index] = _png(srv.frames.images[index])
        return Response(srv._frame_png[index], media_type="image/png")


def _session_routes(app: FastAPI, srv: Server, max_upload_bytes: int) -> None:
    """Sessions: from a frame of the run or an uploaded image, fitted; read, reset, deleted."""
    model = srv.model

    @app.post("/api/sessions")
    def new_session(body: NewSession):
        if srv.frames is None:
            raise HTTPException(409, f"the run's frames are not available ({srv.frames_error}); upload an image")
        if body.frame >= len(srv.frames):
            raise HTTPException(404, f"no frame {body.frame}: the run has frames 0..{len(srv.frames) - 1}")
        i = body.frame
        with srv.lock:
            s = srv.new_session(srv.frames.names[i], i, srv.images[i:i + 1], srv.masks[i:i + 1])
            return srv.session_doc(s)

    @app.post("/api/sessions/upload")
    async def upload(request: Request):
        from starlette.concurrency import run_in_threadpool

        data = await read_limited(request, max_upload_bytes)
        pixels = decode_upload(data)
        name = _safe_label(header_name(request.headers.get("x-filename")))

        def work():
            from neuralpuppet.apps.images import load_run_image
            from neuralpuppet.utils.io import write_image

            folder = srv.tmp / "uploads"
            folder.mkdir(exist_ok=True)
            path = write_image(folder / f"{uuid.uuid4().hex}.png", pixels)
            try:
                with srv.lock:
                    img = load_run_image(model, path)
                    s = srv.new_session(name, None, img.image, img.mask)
                    doc = srv.session_doc(s)
            finally:
                path.unlink(missing_ok=True)
            doc["same_footage"] = img.same_footage
            return doc

        return await run_in_threadpool(work)

    @app.get("/api/sessions/{sid}")
    def get_session(sid: str):
        with srv.lock:
            return srv.session_doc(srv.sessions.get_or_404(sid))

    @app.delete("/api/sessions/{sid}")
    def delete_session(sid: str):
        with srv.lock:
            srv.sessions.get_or_404(sid)
            del srv.sessions[sid]
        return {"deleted": sid}

    @app.post("/api/sessions/{sid}/reset")
    def reset(sid: str):
        with srv.lock:
            s = srv.sessions.get_or_404(sid)
            s.pins.clear()
            s.z, s.vertices, s.vertex_space = s.z0.clone(), s.v0.clone(), None
            return srv.session_doc(s, images=False) | {"rendered": _b64(srv.rendered(s.vertices))}


def _pin_routes(app: FastAPI, srv: Server) -> None:
    """A session's pins, added and removed."""
    S, model = srv.S, srv.model

    @app.post("/api/sessions/{sid}/pins")
    def add_pin(sid: str, body: NewPin):
        from neuralpuppet.apps.constrain import locate_controls

        with srv.lock:
            s = srv.sessions.get_or_404(sid)
            if len(s.pins) >= MAX_PINS:
                raise HTTPException(409, f"at most {MAX_PINS} pins: remove one first")
            if not (0 <= body.x <= S and 0 <= body.y <= S):
                raise HTTPException(422, f"point ({body.x:g}, {body.y:g}) is outside the {S} x {S} canvas")
            # on the pose shown: the pin keeps its place on the mesh from now on
            c = locate_controls(model, s.vertices[0], [[body.x, body.y]], [f"at ({body.x:.1f}, {body.y:.1f})"])
            pid = str(s.next_pin)
            s.next_pin += 1
            s.pins[pid] = Pin(c.face, c.bary, (float(body.x), float(body.y)))
            return {"id": pid, "pins": srv.pins_doc(s)}

    @app.delete("/api/sessions/{sid}/pins/{pid}")
    def remove_pin(sid: str, pid: str):
        with srv.lock:
            s = srv.sessions.get_or_404(sid)
            if pid not in s.pins:
                raise HTTPException(404, f"no pin {pid!r} in this session")
            del s.pins[pid]
            return {"pins": srv.pins_doc(s)}


def _drag_routes(app: FastAPI, srv: Server) -> None:
    """A drag: the pins' targets moved, the pose solved again."""
    S, model = srv.S, srv.model

    @app.post("/api/sessions/{sid}/drag")
    def drag(sid: str, body: Drag):
        from neuralpuppet.apps.constrain import (TARGET_REACH, Controls, constrained_deformation,
                                                 vertex_space_deformation)

        t0 = time.perf_counter()
        with srv.lock:
            s = srv.sessions.get_or_404(sid)
            reach = TARGET_REACH * S  # a target off the canvas by more than this is a bad request, not a drag
            for pid, (x, y) in body.targets.items():  # every target checked before any pin moves
                if pid not in s.pins:
                    raise HTTPException(404, f"no pin {pid!r} in this session (add it first)")
                if not (math.isfinite(x) and math.isfinite(y)):
                    raise HTTPException(422, f"pin {pid}: target must be finite")
                if not (-reach <= x <= S + reach and -reach <= y <= S + reach):
                    raise HTTPException(422, f"pin {pid}: target ({x:g}, {y:g}) is more than {TARGET_REACH:g} canvas "
                                             f"sizes off the {S} x {S} canvas")
            for pid, (x, y) in body.targets.items():
                s.pins[pid].target = (float(x), float(y))
            out = {"iterations": 0, "solve_ms": 0.0, "vertex_space": None}
            if s.pins:
                pins = list(s.pins.values())
                controls = Controls(torch.cat([p.face for p in pins]), torch.cat([p.bary for p in pins]))
                targets = torch.tensor([p.target for p in pins], dtype=torch.float32, device=model.device) / S
                # warm start: the previous pose's z; the energy (ARAP against the rest pose) does not
                # depend on where the solve starts, only how long it takes
                r = constrained_deformation(model, s.z, controls, targets, body.alpha_reg, body.alpha_joints,
                                            steps=body.steps)
                s.z, s.vertices = r.z, r.vertices
                out.update(iterations=r.iterations, solve_ms=round(1000 * r.seconds, 2),
                           distance_px=np.round(r.distance_px.cpu().numpy(), 2).tolist())
                if body.vertex_space:
                    f = vertex_space_deformation(model, s.v0, controls, targets, body.alpha_reg, body.alpha_joints,
                                                 steps=body.vertex_steps)
                    s.vertex_space = f.vertices
                    out["vertex_space"] = {"vertices": _px(f.vertices, S), "iterations": f.iterations,
                                           "solve_ms": round(1000 * f.seconds, 2),
                                           "at": np.round(f.positions.cpu().numpy() * S, 2).tolist(),
                                           "distance_px": np.round(f.distance_px.cpu().numpy(), 2).tolist()}
            out["vertices"] = _px(s.vertices, S)
            out["pins"] = srv.pins_doc(s)
            if body.image == "rendered":
                out["rendered"] = _b64(srv.rendered(s.vertices))
                if out["vertex_space"] is not None:
                    out["vertex_space"]["rendered"] = _b64(srv.rendered(s.vertex_space))
        out["server_ms"] = round(1000 * (time.perf_counter() - t0), 2)
        return _json(out)


def _pose(s: Session, which: str) -> torch.Tensor:
    """The vertices of a session's pose ``which``: current, fit or vertex (the vertex-space solve)."""
    if which == "current":
        return s.vertices
    if which == "fit":
        return s.v0
    if which == "vertex":
        if s.vertex_space is None:
            raise HTTPException(409, "no vertex-space solve yet: drag with the comparison on")
        return s.vertex_space
    raise HTTPException(422, f"which must be current, fit or vertex, got {which!r}")


def _session_image_routes(app: FastAPI, srv: Server) -> None:
    """A session's pose as an image, an export (PNG, game engine) or JSON."""
    S, model = srv.S, srv.model

    @app.get("/api/sessions/{sid}/image.png")
    def session_image(sid: str, which: str = "current", kind: str = "rendered"):
        """The pose rendered or generated (refinement stage), over the run's background."""
        with srv.lock:
            s = srv.sessions.get_or_404(sid)
            v = _pose(s, which)
            if kind == "rendered":
                return Response(_png(srv.rendered(v)), media_type="image/png")
            if kind == "generated":
                g = srv.generated(v)
                if g is None:
                    raise HTTPException(409, "this run has no refinement stage: no generated frames "
                                             "(train with --stage refine)")
                return Response(_png(g), media_type="image/png")
            raise HTTPException(422, f"kind must be rendered or generated, got {kind!r}")

    @app.get("/api/sessions/{sid}/export.png")
    def session_export(sid: str, which: str = "current", kind: str = "rendered", size: int = 0):
        """PNG with alpha (straight) at ``size`` (default the canvas) of the pose on screen."""
        from neuralpuppet.apps.highres import MAX_SIZE, MIN_SIZE, render_high_res
        from neuralpuppet.apps.inbetween import InbetweenResult, sequence_rgba

        if kind not in ("rendered", "generated"):
            raise HTTPException(422, f"kind must be rendered or generated, got {kind!r}")
        if size and not MIN_SIZE <= size <= MAX_SIZE:
            raise HTTPException(422, f"size must lie in {MIN_SIZE}..{MAX_SIZE}, got {size}")
        with srv.lock:
            s = srv.sessions.get_or_404(sid)
            v = _pose(s, which)
            if kind == "rendered":
                rgba = render_high_res(model, v, size or S)[0]
            else:
                if srv.pipe.generator is None:
                    raise HTTPException(409, "this run has no refinement stage: no generated frames "
                                             "(train with --stage refine)")
                out = srv.pipe.from_vertices(v)
                one = InbetweenResult(s.z, v, out.rendered, out.generated, torch.zeros(1, dtype=torch.long), None, None)
                rgba = sequence_rgba(model, one, size or None, generated=True)[0]
        name = f"{_safe_label(s.name).rsplit('.', 1)[0].replace(' ', '_')}_{which}_{kind}.png"
        return Response(_png(rgba), media_type="image/png", headers=attachment(name))

    @app.get("/api/sessions/{sid}/engine")
    def session_engine(sid: str, format: str = "gltf", which: str = "current"):
        """The pose on screen as a one-key glTF (.glb), Spine or Godot export (zip)."""
        with srv.lock:
            s = srv.sessions.get_or_404(sid)
            v = _pose(s, which).detach().cpu().double().numpy().reshape(1, -1, 2)
        label = _safe_label(s.name).rsplit(".", 1)[0].replace(" ", "_")
        return _engine_response(srv, v, [f"{label}_{which}"], format, "step", 12.0)

    @app.get("/api/sessions/{sid}/pose.json")
    def session_pose(sid: str, which: str = "current"):
        """The pose on screen as JSON (``neuralpuppet export --poses`` reads it)."""
        with srv.lock:
            s = srv.sessions.get_or_404(sid)
            v = _pose(s, which)
        label = _safe_label(s.name).rsplit(".", 1)[0].replace(" ", "_")
        doc = {"format": "neuralpuppet.pose", "name": f"{label}_{which}", "canvas_size": S,
               "vertices_canvas_px": np.round(v.detach().reshape(-1, 2).cpu().numpy().astype(np.float64) * S,
                                              4).tolist()}
        return Response(json.dumps(doc), media_type="application/json", headers=attachment(f"{label}_{which}_pose.json"))

ENGINE_FORMATS = ("gltf", "spine", "godot")


def _engine_response(srv: Server, poses: np.ndarray, names: list[str], fmt: str, interpolation: str,
                     fps: float) -> Response:
    """Poses (K, V, 2) normalised as a download of ``neuralpuppet export``'s files: a ``.glb``, or
    a zip of the Spine or Godot folder (:func:`~neuralpuppet.apps.engines.animation.export_archive`)."""
    import re

    from neuralpuppet.apps.engines.animation import export_archive
    from neuralpuppet.apps.engines.scene import scene_from_model

    if fmt not in ENGINE_FORMATS:
        raise HTTPException(422, f"format must be gltf, spine or godot, got {fmt!r}")
    if not (0 < fps <= 120):
        raise HTTPException(422, f"fps must lie in (0, 120], got {fps:g}")
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", srv.run_dir.resolve().name).strip("_")[:64] or "puppet"
    work = Path(tempfile.mkdtemp(prefix="engine-", dir=srv.tmp))
    try:
        with srv.lock:
            scene = scene_from_model(srv.model, poses, fps=fps, interpolation=interpolation, key_names=names, name=name)
        data, media, filename = export_archive(scene, fmt, name, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return Response(data, media_type=media, headers=attachment(filename))


def _inbetween_routes(app: FastAPI, srv: Server) -> None:
    """In-betweens of keyframe sessions (4.1) and their exports."""
    S, model = srv.S, srv.model

    # -- in-betweening ------------------------------------------------------------------------
    @app.post("/api/inbetween")
    def make_inbetween(body: Inbetween):
        from neuralpuppet.apps.inbetween import (InbetweenResult, interpolate_latents, interpolate_vertices,
                                                 nearest_frames)
        from neuralpuppet.utils.images import to_uint8

        if (len(body.keys) - 1) * (body.steps + 1) + 1 > MAX_INBETWEEN_FRAMES:
            raise HTTPException(422, f"at most {MAX_INBETWEEN_FRAMES} frames: fewer keyframes or steps")
        with srv.lock:
            keys = [srv.sessions.get_or_404(k) for k in body.keys]
            train_x = train_idx = None
            if srv.frames is not None and len(srv.train):
                train_idx = torch.as_tensor(srv.train, dtype=torch.long)
                train_x = srv.images[train_idx]
            # the sessions' fits (or their posed latents), through the interpolation and nearest-frame search
            if body.pose == "fit":
                zk, fits = torch.cat([k.z0 for k in keys]), torch.cat([k.v0 for k in keys])
            else:
                zk, fits = torch.cat([k.z for k in keys]), None
            z = interpolate_latents(zk, body.steps)
            verts = interpolate_vertices(zk, model.network.decode, fits, body.steps)
            o = srv.pipe.from_vertices(verts)
            key = torch.full((len(z),), -1, dtype=torch.long)
            key[torch.arange(0, len(z), body.steps + 1)] = torch.arange(len(keys))
            nn_i = nn_d = None
            if train_x is not None:
                nn_i, nn_d = nearest_frames(o.generated if o.generated is not None else o.rendered, train_x, train_idx)
            res = InbetweenResult(z, verts, o.rendered, o.generated, key, nn_i, nn_d)
        qid = uuid.uuid4().hex[:12]
        srv.sequences.put(qid, res)
        rendered = to_uint8(res.rendered)
        generated = to_uint8(res.generated) if res.generated is not None else None
        frames = []
        for t in range(len(rendered)):
            rec = {"index": t, "keyframe": int(res.key_index[t]) if int(res.key_index[t]) >= 0 else None,
                   "rendered": _b64(rendered[t]), "generated": None if generated is None else _b64(generated[t]),
                   "vertices": _px(res.vertices[t], S), "nearest": None}
            if res.nearest_train_index is not None:
                i = int(res.nearest_train_index[t])
                rec["nearest"] = {"index": i, "name": srv.frames.names[i],
                                  "distance": round(float(res.nearest_distance[t]), 3)}
            frames.append(rec)
        return _json({"id": qid, "count": len(frames), "steps": body.steps, "pose": body.pose, "frames": frames})

    @app.get("/api/inbetween/{qid}/export")
    def export_inbetween(qid: str, format: str = "gif", fps: float = 12.0, loop: str = "pingpong", size: int = 0,
                         frames: str = "auto", index: int = -1):
        """The sequence as gif, mp4, sheet (zip: sprites.png + sprites.json) or png (one frame, alpha)."""
        from neuralpuppet.apps import export
        from neuralpuppet.apps.inbetween import sequence_rgba

        if format not in ("gif", "mp4", "sheet", "png"):
            raise HTTPException(422, f"format must be gif, mp4, sheet or png, got {format!r}")
        if frames not in ("auto", "rendered", "generated"):
            raise HTTPException(422, f"frames must be auto, rendered or generated, got {frames!r}")
        if not (0 < fps <= 60):
            raise HTTPException(422, f"fps must lie in (0, 60], got {fps:g}")
        if size and not 32 <= size <= 1024:
            raise HTTPException(422, f"size must lie in 32..1024, got {size}")
        with srv.lock:
            res = srv.sequences.get_or_404(qid)
            side = size or srv.S
            n_frames = 1 if format == "png" else len(res.vertices)
            if format != "png" and loop == "pingpong":
                n_frames = max(1, 2 * n_frames - 2)
            if n_frames * side * side > MAX_EXPORT_PIXELS:
                raise HTTPException(422, f"this export would be {n_frames} frames of {side} x {side} pixels "
                                         f"({n_frames * side * side / 1e6:.0f} megapixels), over the limit of "
                                         f"{MAX_EXPORT_PIXELS / 1e6:.0f}: choose a smaller size or fewer frames")
            want = {"auto": None, "rendered": False, "generated": True}[frames]
            seq = sequence_rgba(model, res, size or None, want)  # (T, H, W, 4)
        bg = tuple(int(round(c * 255)) for c in model.background)
        if format == "png":
            if not 0 <= index < len(seq):
                raise HTTPException(422, f"index must lie in 0..{len(seq) - 1}, got {index}")
            return Response(_png(seq[index]), media_type="image/png", headers=attachment(f"inbetween_{index:03d}.png"))
        work = Path(tempfile.mkdtemp(prefix="export-", dir=srv.tmp))
        try:
            if format == "gif":
                path, media = export.write_gif(work / "inbetween.gif", seq, fps, loop, bg), "image/gif"
            elif format == "mp4":
                path, media = export.write_mp4(work / "inbetween.mp4", seq, fps, loop, background=bg), "video/mp4"
            else:
                png, js = export.write_sprite_sheet(work / "sprites.png", seq, fps=fps, loop=loop)
                path, media = work / "sprites.zip", "application/zip"
                with zipfile.ZipFile(path, "w") as zf:
                    zf.write(png, png.name)
                    zf.write(js, js.name)
            data = path.read_bytes()
        finally:
            shutil.rmtree(work, ignore_errors=True)
        return Response(data, media_type=media, headers=attachment(path.name))

    @app.get("/api/inbetween/{qid}/engine")
    def inbetween_engine(qid: str, format: str = "gltf", fps: float = 12.0):
        """The in-between sequence as a glTF (.glb), Spine or Godot export (zip), one key per
        frame, linear between keys."""
        with srv.lock:
            res = srv.sequences.get_or_404(qid)
            v = res.vertices.detach().cpu().double().numpy()
        return _engine_response(srv, v, [f"inbetween_{t:04d}" for t in range(len(v))], format, "linear", fps)


def _correspond_routes(app: FastAPI, srv: Server) -> None:
    """Points of one session carried to another through the puppet (4.3)."""
    model = srv.model

    # -- correspondence -----------------------------------------------------------------------
    @app.post("/api/correspond")
    def correspond(body: Correspond):
        from neuralpuppet.geometry.locate import correspond as carry

        with srv.lock:  # through the two fits on the page (the sessions' fits, as shown)
            a, b = srv.sessions.get_or_404(body.a), srv.sessions.get_or_404(body.b)
            S = model.canvas_size
            va = a.v0[0].detach().cpu().numpy().astype(np.float64) * S
            vb = b.v0[0].detach().cpu().numpy().astype(np.float64) * S
            pb = carry(va, vb, model.puppet.faces, model.puppet.face_part, np.asarray(body.points, np.float64))
            inside = ~np.isnan(pb[:, 0])
        return {"points": [[round(float(x), 2), round(float(y), 2)] if ok else None
                           for (x, y), ok in zip(pb, inside)], "inside": [bool(v) for v in inside]}
